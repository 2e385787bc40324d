"""The MARL baselines of docs/results/baselines.md: TorchRL MAPPO, BenchMARL MAPPO and IPPO on
the default ``arena_rl_v0`` task (5 agents, 200-step episodes), without and with the PCCA shield.

One run at a time (each is one example script with ``--log``; heavy, run it in the background)::

    python scripts/baselines.py run benchmarl_ippo-none --frames 300000 --max-minutes 10
    python scripts/baselines.py plot

``run NAME`` runs the example of NAME (``{torchrl_mappo, benchmarl_mappo, benchmarl_ippo}-{none,
pcca}``) and writes its per-batch curve (the examples' ``Curve``: frames, success, episode cost,
return of the training episodes that ended in each batch and ``eval_*`` of the deterministic
evaluation on fixed seeds) to ``docs/results/baselines/NAME.jsonl`` with the exact
command, the commit, the wall time and the load in ``NAME.json`` (``--max-minutes`` stops a
run at that wall time, keeping the batches logged so far, and says so there). ``plot`` draws
every logged run (success, cost, return against frames, as VMAS and BenchMARL publish them: the
evaluation's when the run has one, else the training episodes') into
``docs/results/baselines.png`` and writes the table between the ``baselines`` markers of
``docs/results/baselines.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from _docs import fmt, replace_section

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "results" / "baselines"
ALGOS = ("torchrl_mappo", "benchmarl_mappo", "benchmarl_ippo")
SHIELDS = ("none", "pcca")
NAMES = tuple(f"{a}-{s}" for a in ALGOS for s in SHIELDS)
#: the libraries' passes over each batch (TorchRL tutorial's epochs, BenchMARL's minibatch iters)
DEFAULT_PASSES = {"torchrl_mappo": 30, "benchmarl_mappo": 45, "benchmarl_ippo": 45}
#: arenas per batch and episode length (both examples' defaults): a batch is 30 x 200 frames
N_ENVS, MAX_CYCLES = 30, 200


def command(
    name: str, frames: int, seed: int, passes: int | None = None, out: Path = OUT
) -> list[str]:
    """The example's command line of run ``name`` (relative paths, as documented); ``passes``
    overrides the library's passes over each batch (TorchRL ``--epochs``, BenchMARL
    ``--minibatch-iters``)."""
    algo, shield = name.split("-")
    log = str((out / f"{name}.jsonl").relative_to(ROOT))
    if algo == "torchrl_mappo":
        batches = max(1, frames // (N_ENVS * MAX_CYCLES))
        cmd = ["python", "examples/torchrl_ppo.py", "--batches", str(batches)]
        cmd += [] if passes is None else ["--epochs", str(passes)]
    else:
        cmd = ["python", "examples/benchmarl_mappo.py", "--algorithm", algo.split("_")[1],
               "--frames", str(frames)]  # fmt: skip
        cmd += [] if passes is None else ["--minibatch-iters", str(passes)]
    return [*cmd, "--shield", shield, "--seed", str(seed), "--log", log]


def run(
    name: str,
    frames: int,
    seed: int,
    max_minutes: float | None = None,
    passes: int | None = None,
    out: Path = OUT,
) -> Path:
    if name not in NAMES:
        raise SystemExit(f"run name must be one of {', '.join(NAMES)}; got {name!r}")
    out.mkdir(parents=True, exist_ok=True)
    log = out / f"{name}.jsonl"
    log.unlink(missing_ok=True)
    cmd = command(name, frames, seed, passes, out)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT,
                            capture_output=True, text=True).stdout.strip()  # fmt: skip
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, *cmd[1:]], cwd=ROOT)
    try:  # the wall-clock budget: stop after max_minutes, keeping the batches logged so far
        proc.wait(timeout=None if max_minutes is None else 60.0 * max_minutes)
        stopped = False
    except subprocess.TimeoutExpired:
        proc.terminate()
        proc.wait()
        stopped = True
    if not stopped and proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed with exit code {proc.returncode}")
    meta = {"name": name, "command": " ".join(cmd), "commit": commit, "frames": frames,
            "passes": passes,
            "seed": seed, "wall_s": round(time.perf_counter() - t0, 1),
            "stopped_at_max_minutes": max_minutes if stopped else None,
            "load_start": round(load0, 1), "load_end": round(os.getloadavg()[0], 1)}  # fmt: skip
    (out / f"{name}.json").write_text(json.dumps(meta, indent=1) + "\n")
    return log


def load(name: str, out: Path = OUT) -> tuple[dict, list[dict]] | None:
    log, meta = out / f"{name}.jsonl", out / f"{name}.json"
    if not (log.is_file() and meta.is_file()):
        return None
    rows = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    return json.loads(meta.read_text()), rows


def _finite(x: object) -> bool:
    return isinstance(x, (int, float)) and x == x


def tail_mean(rows: list[dict], key: str, k: int = 3) -> float | None:
    """The mean of ``key`` over the last ``k`` batches (NaN and missing left out)."""
    vals = [r[key] for r in rows[-k:] if _finite(r.get(key))]
    return sum(vals) / len(vals) if vals else None


def last_eval(rows: list[dict]) -> dict:
    """The last batch's point that has a deterministic evaluation (``eval_*``), or {}."""
    return next((r for r in reversed(rows) if "eval_success" in r), {})


def plot(doc: Path, png: Path, out: Path = OUT, section: str = "baselines") -> None:
    import matplotlib  # the Agg backend before pyplot: no display here

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # plotting only

    runs = {n: r for n in NAMES if (r := load(n, out)) is not None}
    if not runs:
        raise SystemExit(f"no run logged in {out}: `run NAME` first")
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    panels = (("success", "success (fraction of agents at goal)"),
              ("cost", "episode cost (summed over agents)"),
              ("return", "return (per agent)"))  # fmt: skip
    colors = dict(zip(ALGOS, ("tab:blue", "tab:orange", "tab:green"), strict=True))
    for ax, (key, title) in zip(axes, panels, strict=True):
        for name, (_, rows) in runs.items():
            algo, shield = name.split("-")
            # the deterministic evaluation on fixed unseen seeds when the run has it (Curve's
            # eval_* keys), else the training episodes of each batch (older runs)
            k = f"eval_{key}" if any(f"eval_{key}" in r for r in rows) else key
            xs = [r["frames"] for r in rows if _finite(r.get(k))]
            ys = [r[k] for r in rows if _finite(r.get(k))]
            label = f"{algo.replace('_', ' ')}, shield {shield}"
            ax.plot(xs, ys, color=colors[algo], ls="-" if shield == "none" else "--",
                    marker="." if k == key else "o", ms=3 if k == key else 4, alpha=1.0,
                    label=label + ("" if k != key else " (training episodes)"))  # fmt: skip
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("frames (env steps x arenas)")
        ax.grid(alpha=0.3)
    axes[0].set_ylim(-0.02, 1.02)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    plt.close(fig)
    lines = [
        "| Run | Passes | Frames | Wall (s) | Stopped | Load | Eval success | Eval cost | "
        "Eval return | Train success | Train cost | Train return | Commit |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, (meta, rows) in runs.items():
        ev, stop = last_eval(rows), meta.get("stopped_at_max_minutes")
        passes = meta.get("passes") or f"{DEFAULT_PASSES[name.split('-')[0]]} (default)"
        lines.append(
            f"| `{name}` | {passes} | {rows[-1]['frames'] if rows else 0} | "
            f"{meta['wall_s']:.0f} | {'–' if stop is None else f'at {stop:g} min'} | "
            f"{meta['load_start']:.0f}-{meta['load_end']:.0f} | "
            f"{fmt(ev.get('eval_success'), 2)} | {fmt(ev.get('eval_cost'), 1)} | "
            f"{fmt(ev.get('eval_return'), 1)} | "
            f"{fmt(tail_mean(rows, 'success'), 2)} | {fmt(tail_mean(rows, 'cost'), 1)} | "
            f"{fmt(tail_mean(rows, 'return'), 1)} | {meta['commit']} |"
        )
    lines += ["", "Commands (from the repository root):", "", "```bash"]
    plot_cmd = "python scripts/baselines.py plot"
    if out != OUT:
        plot_cmd += f" --dir {out.relative_to(ROOT)} --png {png.relative_to(ROOT)}"
        plot_cmd += f" --section {section}"
    lines += [runs[n][0]["command"] for n in runs] + [plot_cmd, "```"]
    replace_section(doc, section, "\n".join(lines))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="run one baseline (see the module docstring)")
    r.add_argument("name", choices=NAMES)
    r.add_argument("--frames", type=int, default=120_000)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--dir", default=str(OUT), help="where the run's logs go")
    r.add_argument("--passes", type=int, default=None,
                   help="passes over each batch (default: the library's: TorchRL tutorial 30, "
                   "BenchMARL 45)")
    r.add_argument("--max-minutes", type=float, default=None,
                   help="stop the run after this wall time (the logged batches are kept)")
    p = sub.add_parser("plot", help="draw the logged runs and write the page's table")
    p.add_argument("--doc", default=str(ROOT / "docs" / "results" / "baselines.md"))
    p.add_argument("--png", default=str(ROOT / "docs" / "results" / "baselines.png"))
    p.add_argument("--dir", default=str(OUT), help="the runs' logs")
    p.add_argument("--section", default="baselines", help="the page's marker name")
    args = ap.parse_args(argv)
    if args.cmd == "run":
        out = Path(args.dir).resolve()
        run(args.name, args.frames, args.seed, args.max_minutes, args.passes, out)
    else:
        plot(Path(args.doc), Path(args.png).resolve(), Path(args.dir).resolve(), args.section)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
