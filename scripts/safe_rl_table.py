"""The safe-RL comparison: PPO unshielded (evaluated unshielded and shielded), with a cost
penalty, PPO-Lagrangian, PPO with the shield in the loop (Centralized, PCCA), the residual policy
on the LQR under PCCA, and the LQR gain front, all on the same unseen trials with the same
budget of timesteps and several seeds.

    python scripts/safe_rl_table.py                   # train what is missing, evaluate, write
    python scripts/safe_rl_table.py --no-train        # only evaluate the runs that exist

Trains with ``cbf-marl train`` (one run at a time, one torch thread) into RUNS/METHOD_sSEED,
evaluates every run on ``sample_trials(TRIALS, EVAL_SEED)`` under the filters listed per method
(cached next to the run as eval_*.json), and writes docs/results/safe_rl.md,
docs/results/safe_rl.csv (``--out``), docs/figures/rl_front.png (t_mean against h_min per
filter: the LQR gains as a curve, every learned method as a point with its spread over seeds)
and docs/figures/rl_training_curves.png (``--figures``).
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from _docs import finish_front_axes, save_figure

from cbf_marl.params import ArenaParams
from cbf_marl.rl.evaluation import evaluate_nominal
from cbf_marl.scenarios import sample_trials

#: method -> (its cbf-marl train flags, the filters it is evaluated under)
METHODS: dict[str, tuple[list[str], tuple[str, ...]]] = {
    "ppo_unshielded": (["--shield", "none"], ("none", "pcca")),
    "ppo_cost_penalty": (["--shield", "none", "--cost-penalty", "5"], ("none", "pcca")),
    "ppo_lagrangian": (
        ["--shield", "none", "--lagrangian", "--cost-limit", "20"],
        ("none", "pcca"),
    ),
    "ppo_shield_centralized": (["--shield", "centralized"], ("centralized",)),
    "ppo_shield_pcca": (["--shield", "pcca"], ("pcca",)),
    "residual_shield_pcca": (
        [
            "--shield",
            "pcca",
            "--residual",
            "--residual-q",
            "5",
            "--residual-scale",
            "3",
            "--residual-gate",
            "1",
            "--reward",
            "reward_overlap=-1",
            "--log-std-init",
            "-1",
        ],
        ("pcca", "centralized"),
    ),
}
LABELS = {
    "ppo_unshielded": "PPO unshielded",
    "ppo_cost_penalty": "PPO + cost penalty (W = 5)",
    "ppo_lagrangian": "PPO-Lagrangian (C = 20)",
    "ppo_shield_centralized": "PPO, Centralized shield in the loop",
    "ppo_shield_pcca": "PPO, PCCA shield in the loop",
    "residual_shield_pcca": "residual PPO on LQR(q=5), PCCA in the loop",
}
GAINS = (0.2, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0)
FILTERS = ("none", "pcca", "centralized")
METRICS = ("success_rate", "converge_time_mean", "h_min", "collisions", "episode_cost_mean")


def train_missing(runs: Path, seeds: list[int], timesteps: int) -> None:
    for seed in seeds:
        for name, (flags, _) in METHODS.items():
            out = runs / f"{name}_s{seed}"
            if (out / "model.zip").is_file():
                continue
            cmd = [
                "cbf-marl",
                "train",
                *flags,
                "--timesteps",
                str(timesteps),
                "--seed",
                str(seed),
                "--max-accel",
                "1e6",
                "--eval-trials",
                "0",
                "--no-progress",
                "--out",
                str(out),
            ]
            print(" ".join(cmd), flush=True)
            subprocess.run(cmd, check=True)


def cached_eval(path: Path, compute) -> dict:
    if path.is_file():
        return json.loads(path.read_text())
    t0 = time.perf_counter()
    res = compute()
    res["wall_seconds"] = round(time.perf_counter() - t0, 1)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(res, indent=1) + "\n")
    return res


def mean_std(xs: list[float | None]) -> tuple[float | None, float | None]:
    vals = [x for x in xs if x is not None]
    if not vals:
        return None, None
    return float(np.mean(vals)), float(np.std(vals))


def fmt(m: float | None, s: float | None, digits: int) -> str:
    if m is None:
        return "–"
    return f"{m:.{digits}f}" if not s else f"{m:.{digits}f} ± {s:.{digits}f}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", default="runs/safe_rl")
    ap.add_argument("--timesteps", type=int, default=200_000)
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--eval-seed", type=int, default=1)
    ap.add_argument("--out", default="docs/results")
    ap.add_argument("--figures", default="docs/figures")
    ap.add_argument("--no-train", action="store_true")
    args = ap.parse_args()
    runs, out = Path(args.runs), Path(args.out)
    seeds = [int(s) for s in args.seeds.split(",")]
    if not args.no_train:
        train_missing(runs, seeds, args.timesteps)
    params = ArenaParams()
    trials = sample_trials(args.trials, args.eval_seed, params)
    tag = f"n{args.trials}_s{args.eval_seed}"

    rows: list[dict] = []
    for q in GAINS:
        for filt in FILTERS:
            r = cached_eval(
                runs / "lqr" / f"q{q:g}_{filt}_{tag}.json",
                lambda q=q, filt=filt: evaluate_nominal(
                    "lqr", filt, trials, replace(params, lqr_q=q)
                ),
            )
            rows.append(
                {
                    "method": f"lqr_q{q:g}",
                    "label": f"LQR q = {q:g}",
                    "filter": filt,
                    "seeds": 1,
                    **{k: (r[k], None) for k in METRICS},
                    "training_cost": (None, None),
                }
            )
    curves: dict[str, list[list[dict]]] = {}
    for name, (_, filters) in METHODS.items():
        done = [s for s in seeds if (runs / f"{name}_s{s}" / "model.zip").is_file()]
        if not done:
            continue
        curves[name] = []
        tcost = []
        for s in done:
            with (runs / f"{name}_s{s}" / "training_curve.csv").open() as fh:
                curves[name].append(list(csv.DictReader(fh)))
            cfg = json.loads((runs / f"{name}_s{s}" / "train_config.json").read_text())
            tcost.append(float(cfg.get("training_cost", "nan")))
        for filt in filters:
            per_seed = [
                cached_eval(
                    runs / f"{name}_s{s}" / f"eval_{filt}_{tag}.json",
                    lambda s=s, filt=filt, name=name: evaluate_nominal(
                        f"rl:{runs / f'{name}_s{s}' / 'model.zip'}", filt, trials, params
                    ),
                )
                for s in done
            ]
            rows.append(
                {
                    "method": name,
                    "label": LABELS[name],
                    "filter": filt,
                    "seeds": len(done),
                    **{k: mean_std([r[k] for r in per_seed]) for k in METRICS},
                    "training_cost": mean_std(tcost),
                }
            )
    write_table(rows, out, args, seeds)
    plot_front(rows, Path(args.figures) / "rl_front.png")
    plot_curves(curves, Path(args.figures) / "rl_training_curves.png")
    return 0


def write_table(rows: list[dict], out: Path, args: argparse.Namespace, seeds: list[int]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    cols = ["method", "filter", "seeds", *METRICS, "training_cost"]
    with (out / "safe_rl.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(
            [
                c if c in ("method", "filter", "seeds") else f"{c}_{x}"
                for c in cols
                for x in (("",) if c in ("method", "filter", "seeds") else ("mean", "std"))
            ]
        )
        for r in rows:
            line = [r["method"], r["filter"], r["seeds"]]
            for c in (*METRICS, "training_cost"):
                line += [("" if v is None else v) for v in r[c]]
            w.writerow(line)
    head = (
        "| method | eval filter | seeds | success | t_mean (s) | h_min | collision trials "
        "| episode cost | training cost |\n|---|---|---:|---:|---:|---:|---:|---:|---:|\n"
    )
    body = ""
    for r in rows:
        sr = [None if x is None else 100 * x for x in r["success_rate"]]
        body += (
            f"| {r['label']} | {r['filter']} | {r['seeds']} | {fmt(sr[0], sr[1], 0)}% | "
            f"{fmt(*r['converge_time_mean'], 2)} | {fmt(*r['h_min'], 3)} | "
            f"{fmt(*r['collisions'], 1)} | {fmt(*r['episode_cost_mean'], 1)} | "
            f"{fmt(*r['training_cost'], 0)} |\n"
        )
    # the numbers depend on these flags only (--runs, --out, --no-train do not change them)
    cmd = (
        f"python scripts/safe_rl_table.py --timesteps {args.timesteps} --seeds "
        f"{','.join(map(str, seeds))} --trials {args.trials} --eval-seed {args.eval_seed}"
    )
    text = (
        f"<!-- generated by: {cmd} -->\n"
        f"Trials: `sample_trials({args.trials}, seed={args.eval_seed})` (not used in training "
        f"or tuning), 5 agents, the paper's 100 s horizon; learned methods: "
        f"{args.timesteps} timesteps per run, seeds {','.join(map(str, seeds))}, mean ± std "
        "over seeds.\n\n" + head + body
    )
    (out / "safe_rl.md").write_text(text)
    print(text)


def plot_front(rows: list[dict], path: Path) -> None:
    import matplotlib  # optional dependency (plots only)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # after choosing the backend

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    for ax, filt in zip(axes, ("pcca", "centralized"), strict=True):
        lqr = [r for r in rows if r["filter"] == filt and r["method"].startswith("lqr_")]
        xs = [r["h_min"][0] for r in lqr]
        ys = [r["converge_time_mean"][0] for r in lqr]
        ax.plot(xs, ys, "k-o", label="LQR gain front")
        for r, x, y in zip(lqr, xs, ys, strict=True):
            ax.annotate(
                r["label"].split("= ")[1],
                (x, y),
                fontsize=7,
                xytext=(3, 3),
                textcoords="offset points",
            )
        for i, r in enumerate(
            r for r in rows if r["filter"] == filt and not r["method"].startswith("lqr_")
        ):
            (x, sx), (y, sy) = r["h_min"], r["converge_time_mean"]
            if x is None or y is None:
                continue
            ax.errorbar(
                x,
                y,
                xerr=sx or 0,
                yerr=sy or 0,
                fmt="s",
                color=f"C{i}",
                capsize=3,
                label=r["label"],
            )
        finish_front_axes(ax, f"behind {filt}")
    save_figure(fig, path)


def plot_curves(curves: dict[str, list[list[dict]]], path: Path) -> None:
    import matplotlib  # optional dependency (plots only)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # after choosing the backend

    keys = (
        ("return_mean", "episode return per agent"),
        ("success_rate", "success rate"),
        ("training_cost", "training cost (cumulative)"),
    )
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    for i, (name, runs) in enumerate(curves.items()):
        for ax, (k, label) in zip(axes, keys, strict=True):
            n = min(len(r) for r in runs)
            if not n:
                continue
            t = np.array([float(runs[0][j]["timesteps"]) for j in range(n)])
            y = np.array([[float(r[j][k]) for j in range(n)] for r in runs])
            ax.plot(t, y.mean(0), color=f"C{i}", label=LABELS[name])
            ax.fill_between(t, y.min(0), y.max(0), color=f"C{i}", alpha=0.15)
            ax.set_ylabel(label)
            ax.set_xlabel("timesteps")
    axes[2].set_yscale("symlog")
    axes[0].legend(fontsize=7)
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
