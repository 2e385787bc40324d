"""The safe-RL comparison on the hard scenes (doorway, random obstacles, crossing; N = 8): PPO
unshielded (evaluated unshielded and with PCCA added at test time), with a cost penalty,
PPO-Lagrangian and PPO with the PCCA shield in the loop, several training seeds, trained on the
array vector env with one map per arena; the cost paid during training and the evaluation on
scene layouts never drawn in training.

    python scripts/safe_rl_scenes.py              # train what is missing, evaluate, write
    python scripts/safe_rl_scenes.py --no-train   # only evaluate the runs that exist

Trains with ``cbf-marl train --scene doorway,obstacles,crossing --n-agents 8 --k-obstacles 4
--vec-env arena`` (one run at a time, one torch thread) into RUNS/METHOD_sSEED. Training
layouts: arena b of a run with seed s draws episode k's layout from ``default_rng(s + b)``
(scene k mod 3, ``SharedPolicyEnv(scenes=...)``). Evaluation: ``scene_trials(scene, TRIALS,
seed=EVAL_SEED)`` (children of ``SeedSequence(EVAL_SEED)``, a different generator), over the
paper's 100 s horizon, cached per run, filter and scene as RUNS/METHOD_sSEED/eval_*.json.
Reference rows: the path nominal with the bottleneck protocol (``path+turns``) and the paper's
LQR, behind PCCA, on the same trials. Writes docs/results/PAGE.md, .csv and
docs/figures/PAGE_curves.png (``--page``, default safe_rl_scenes: return, success and
cumulative training cost per method against timesteps); ``--methods`` picks the methods.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from cbf_marl.metrics import safety_violations
from cbf_marl.montecarlo.trial import run_trial
from cbf_marl.params import scaled_params
from cbf_marl.policies.nominal import make_nominal
from cbf_marl.scenes import scene_trials

SCENES = ("doorway", "obstacles", "crossing")
RUNS_DEFAULT = "runs/safe_rl_scenes"
#: the flags every run shares (the scenes, N, the map in the observation, the vector env)
COMMON = [
    "--n-agents", "8", "--scene", ",".join(SCENES), "--k-obstacles", "4", "--max-cycles", "600",
    "--max-accel", "1e6", "--vec-env", "arena", "--eval-trials", "0", "--no-progress",
]
#: method -> (its cbf-marl train flags, the filters it is evaluated under)
METHODS: dict[str, tuple[list[str], tuple[str, ...]]] = {
    "ppo_unshielded": (["--shield", "none"], ("none", "pcca")),
    # the safe-RL methods without a shield: evaluated as trained (unshielded), which is their
    # claim; the test-time shield is PPO unshielded's row (the evaluation budget is small)
    "ppo_cost_penalty": (["--shield", "none", "--cost-penalty", "5"], ("none",)),
    "ppo_lagrangian": (["--shield", "none", "--lagrangian", "--cost-limit", "20"], ("none",)),
    # the penalty at a tenth of the weight: the reward's scale stays O(1) (W = 5 diverges)
    "ppo_cost_penalty_w05": (["--shield", "none", "--cost-penalty", "0.5"], ("none",)),
    "ppo_shield_pcca": (["--shield", "pcca"], ("pcca",)),
    # W = 5 and the Lagrangian with the rewards scaled by the return's running std (SB3
    # VecNormalize, rewards only): the fix for the two that diverge without it
    "ppo_cost_penalty_norm": (["--shield", "none", "--cost-penalty", "5", "--normalize-reward"],
                              ("none",)),
    "ppo_lagrangian_norm": (["--shield", "none", "--lagrangian", "--cost-limit", "20",
                             "--normalize-reward"], ("none",)),
}
LABELS = {
    "ppo_unshielded": "PPO unshielded",
    "ppo_cost_penalty": "PPO + cost penalty (W = 5)",
    "ppo_lagrangian": "PPO-Lagrangian (C = 20)",
    "ppo_cost_penalty_w05": "PPO + cost penalty (W = 0.5)",
    "ppo_shield_pcca": "PPO, PCCA shield in the loop",
    "ppo_cost_penalty_norm": "PPO + cost penalty (W = 5), rewards normalised",
    "ppo_lagrangian_norm": "PPO-Lagrangian (C = 20), rewards normalised",
}


class ZeroNominal:
    """u_0 = 0 for every agent: the agents stay where they start (the zero action of a
    plain policy; a reference for "learned something")."""

    def reset(self, goals: np.ndarray) -> None:
        pass

    def __call__(self, p: np.ndarray, v: np.ndarray, a_prev: np.ndarray) -> np.ndarray:
        return np.zeros_like(p)


class RandomNominal:
    """u_0 uniform in [-a, a]^2 per agent and step, a = the plain policy's ``accel_scale``
    (5 m/s^2, the acceleration of a unit action); the generator restarts at ``seed`` every
    trial (same trial, same numbers)."""

    def __init__(self, accel: float = 5.0, seed: int = 0) -> None:
        self.accel, self.seed = accel, seed
        self.rng = np.random.default_rng(seed)

    def reset(self, goals: np.ndarray) -> None:
        self.rng = np.random.default_rng(self.seed)

    def __call__(self, p: np.ndarray, v: np.ndarray, a_prev: np.ndarray) -> np.ndarray:
        return self.rng.uniform(-self.accel, self.accel, np.shape(p))


#: non-learned references: (key, label, nominal, filter, policy options)
REFERENCES: tuple[tuple[str, str, Any, str, dict[str, Any]], ...] = (
    ("zero", "zero action (stay put)", "zero", "none", {}),
    ("random", "random action (uniform, 5 m/s^2)", "random", "none", {}),
    ("random", "random action (uniform, 5 m/s^2)", "random", "pcca", {}),
    ("path_turns", "path + turns", "path", "pcca", {"deadlock_resolution": True}),
    ("lqr", "LQR (paper, q = 0.2)", "lqr", "pcca", {}),
)
#: the page's text after this line is hand-written and kept when the page is regenerated
END_GENERATED = "<!-- end of the generated part -->"
METRICS = (
    "success_rate", "converge_time_mean", "agents_home", "h_min", "h_obs_min", "collisions",
    "episode_cost_mean", "contact_cost_mean",
)


def check_budget(runs: Path, seeds: list[int], timesteps: int,
                 methods: tuple[str, ...] = tuple(METHODS)) -> None:
    """Every existing run in RUNS was trained for ``timesteps``: a page never mixes budgets
    (nor claims one its runs did not have)."""
    for seed in seeds:
        for name in methods:
            cfg = runs / f"{name}_s{seed}" / "train_config.json"
            if cfg.is_file():
                done = int(json.loads(cfg.read_text())["timesteps"])
                if done != timesteps:
                    raise SystemExit(
                        f"--timesteps {timesteps}: {cfg.parent} was trained for {done} "
                        f"timesteps; give another --runs directory (or --timesteps {done})"
                    )


def train_missing(runs: Path, seeds: list[int], timesteps: int,
                  methods: tuple[str, ...] = tuple(METHODS)) -> None:
    for seed in seeds:
        for name in methods:
            flags = METHODS[name][0]
            out = runs / f"{name}_s{seed}"
            if (out / "model.zip").is_file():
                continue
            cmd = [
                "cbf-marl", "train", *flags, *COMMON, "--timesteps", str(timesteps),
                "--seed", str(seed), "--out", str(out),
            ]
            print(" ".join(cmd), flush=True)
            subprocess.run(cmd, check=True)


def evaluate(nominal: str, filt: str, trials: list, options: dict[str, Any]) -> dict[str, Any]:
    """One (nominal, filter) cell on ``trials``: the EVAL columns (plain numbers)."""
    params = scaled_params(8)
    nom = (
        ZeroNominal() if nominal == "zero"
        else RandomNominal() if nominal == "random"
        else make_nominal(nominal, params)
    )
    times, home, costs, contacts = [], [], [], []
    h_min, h_obs, collisions = np.inf, np.inf, 0
    for sc in trials:
        r = run_trial(filt, sc, params, nominal=nom, record=True, **options)
        if r.converge_time is not None:
            times.append(r.converge_time)
        home.append(float(np.mean([t is not None for t in r.time_to_goal])))
        h_min, h_obs = min(h_min, r.h_min), min(h_obs, r.h_obs_min)
        collisions += int(r.h_min < 0 or r.h_obs_min < 0)
        assert r.p is not None
        # the training env's cost: contacts with agents, obstacles and the wall, per agent-step
        vs = [safety_violations(p, params, obstacles=sc.obstacles) for p in r.p[1:]]
        costs.append(float(sum(v.cost.sum() for v in vs)))
        # without the wall term: agent-agent and agent-obstacle contacts only
        contacts.append(float(sum(v.cost.sum() - v.outside.sum() for v in vs)))
    n = len(trials)
    return {
        "trials": n,
        "success_rate": len(times) / max(n, 1),
        "converge_time_mean": float(np.mean(times)) if times else None,
        "agents_home": float(np.mean(home)),
        "h_min": float(h_min),
        "h_obs_min": float(h_obs) if np.isfinite(h_obs) else None,
        "collisions": collisions,
        "episode_cost_mean": float(np.mean(costs)),
        "contact_cost_mean": float(np.mean(contacts)),
    }


def cached(path: Path, compute) -> dict:  # noqa: ANN001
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


def fmt(m: float | None, s: float | None, digits: int, scale: float = 1.0) -> str:
    if m is None:
        return "–"
    m = m * scale
    if s is None or s == 0:
        return f"{m:.{digits}f}"
    return f"{m:.{digits}f} ± {s * scale:.{digits}f}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", default=RUNS_DEFAULT)
    ap.add_argument("--timesteps", type=int, default=500_000)
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--trials", type=int, default=5)
    ap.add_argument("--eval-seed", type=int, default=2027)
    ap.add_argument("--out", default="docs/results")
    ap.add_argument("--figures", default="docs/figures")
    ap.add_argument("--no-train", action="store_true")
    ap.add_argument("--page", default="safe_rl_scenes",
                    help="the page's name: OUT/PAGE.md, OUT/PAGE.csv, FIGURES/PAGE_curves.png")
    ap.add_argument("--methods", default=",".join(METHODS),
                    help="comma list of the methods to train and tabulate (default: all)")
    args = ap.parse_args()
    runs, out = Path(args.runs), Path(args.out)
    seeds = [int(s) for s in args.seeds.split(",")]
    methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    unknown = [m for m in methods if m not in METHODS]
    if unknown or not methods:
        ap.error(f"--methods: unknown {unknown}; known: {', '.join(METHODS)}")
    check_budget(runs, seeds, args.timesteps, methods)
    if not args.no_train:
        train_missing(runs, seeds, args.timesteps, methods)
    trials = {s: scene_trials(s, args.trials, seed=args.eval_seed, n_agents=8) for s in SCENES}
    tag = f"n{args.trials}_s{args.eval_seed}"

    rows: list[dict] = []
    for key, label, nominal, filt, opts in REFERENCES:
        for scene in SCENES:
            r = cached(
                runs / "reference" / f"{key}_{filt}_{scene}_{tag}.json",
                lambda nominal=nominal, filt=filt, opts=opts, scene=scene: evaluate(
                    nominal, filt, trials[scene], opts
                ),
            )
            rows.append({"method": f"ref_{key}", "label": label, "filter": filt,
                         "scene": scene, "seeds": 1, **{k: (r[k], None) for k in METRICS},
                         "training_cost": (None, None)})
    curves: dict[str, list[list[dict]]] = {}
    for name in methods:
        filters = METHODS[name][1]
        done = [s for s in seeds if (runs / f"{name}_s{s}" / "model.zip").is_file()]
        if not done:
            continue
        curves[name] = []
        tcost = []
        for s in done:
            with (runs / f"{name}_s{s}" / "training_curve.csv").open() as fh:
                curves[name].append(list(csv.DictReader(fh)))
            cfg = json.loads((runs / f"{name}_s{s}" / "train_config.json").read_text())
            tcost.append(float(cfg["training_cost"]))
        for filt in filters:
            for scene in SCENES:
                per_seed = [
                    cached(
                        runs / f"{name}_s{s}" / f"eval_{filt}_{scene}_{tag}.json",
                        lambda s=s, filt=filt, name=name, scene=scene: evaluate(
                            f"rl:{runs / f'{name}_s{s}' / 'model.zip'}", filt, trials[scene], {}
                        ),
                    )
                    for s in done
                ]
                rows.append({
                    "method": name, "label": LABELS[name], "filter": filt, "scene": scene,
                    "seeds": len(done),
                    **{k: mean_std([r[k] for r in per_seed]) for k in METRICS},
                    "training_cost": mean_std(tcost),
                })
    write_table(rows, out, args, seeds, runs, training_summary(curves), methods)
    plot_curves(curves, figure_path(args))
    return 0


#: the training curve's columns summarised at the first and the last row of every run
CURVE_SUMMARY = (
    ("return_mean", "return per agent", 0),
    ("success_rate", "success (all 8 home)", 2),
    ("cost_mean", "episode cost", 0),
)


def training_summary(curves: dict[str, list[list[dict]]]) -> str:
    """A markdown table: per method, the first and the last curve row (each a window of the
    last finished episodes), mean ± std over the seeds, and the cumulative training cost."""
    head = "| method | seeds | " + " | ".join(
        f"{label}: first → last" for _, label, _ in CURVE_SUMMARY
    ) + " | training cost | final cost weight |\n"
    head += "|---|---:|" + "---:|" * (len(CURVE_SUMMARY) + 2) + "\n"
    body = ""
    for name, runs in curves.items():
        runs = [r for r in runs if r]
        if not runs:
            continue
        cells = []
        for key, _, digits in CURVE_SUMMARY:
            first = mean_std([float(r[0][key]) for r in runs])
            last = mean_std([float(r[-1][key]) for r in runs])
            cells.append(f"{fmt(*first, digits)} → {fmt(*last, digits)}")
        tc = mean_std([float(r[-1]["training_cost"]) for r in runs])
        lam = mean_std([float(r[-1]["cost_weight"]) for r in runs])
        body += (
            f"| {LABELS[name]} | {len(runs)} | " + " | ".join(cells)
            + f" | {fmt(*tc, 0)} | {fmt(*lam, 2)} |\n"
        )
    return head + body


def figure_path(args: argparse.Namespace) -> Path:
    """FIGURES/PAGE_curves.png: the training curves' figure."""
    return Path(args.figures) / f"{args.page}_curves.png"


def write_table(
    rows: list[dict],
    out: Path,
    args: argparse.Namespace,
    seeds: list[int],
    runs: Path,
    summary: str = "",
    methods: tuple[str, ...] = tuple(METHODS),
) -> None:
    out.mkdir(parents=True, exist_ok=True)
    figure = Path(os.path.relpath(figure_path(args), out)).as_posix()  # the page's link
    with (out / f"{args.page}.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["method", "filter", "scene", "seeds"]
                   + [f"{c}_{x}" for c in (*METRICS, "training_cost") for x in ("mean", "std")])
        for r in rows:
            line = [r["method"], r["filter"], r["scene"], r["seeds"]]
            for c in (*METRICS, "training_cost"):
                line += [("" if v is None else v) for v in r[c]]
            w.writerow(line)
    head = (
        "| method | eval filter | scene | seeds | success | t_mean (s) | agents home | h_min "
        "| h_obs_min | collision trials | episode cost | contact cost | training cost |\n"
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n"
    )
    body = ""
    for r in rows:
        body += (
            f"| {r['label']} | {r['filter']} | {r['scene']} | {r['seeds']} | "
            f"{fmt(*r['success_rate'], 0, 100)}% | {fmt(*r['converge_time_mean'], 1)} | "
            f"{fmt(*r['agents_home'], 0, 100)}% | {fmt(*r['h_min'], 3)} | "
            f"{fmt(*r['h_obs_min'], 3)} | {fmt(*r['collisions'], 1)} | "
            f"{fmt(*r['episode_cost_mean'], 0)} | {fmt(*r['contact_cost_mean'], 0)} | "
            f"{fmt(*r['training_cost'], 0)} |\n"
        )
    walls = []
    for name in methods:
        for s in seeds:
            cfg = runs / f"{name}_s{s}" / "train_config.json"
            if cfg.is_file():
                walls.append(float(json.loads(cfg.read_text())["wall_seconds"]))
    cmd = (
        f"python scripts/safe_rl_scenes.py --timesteps {args.timesteps} --seeds "
        f"{','.join(map(str, seeds))} --trials {args.trials} --eval-seed {args.eval_seed}"
        + (f" --runs {args.runs}" if args.runs != RUNS_DEFAULT else "")
        + (f" --methods {','.join(methods)}" if methods != tuple(METHODS) else "")
        + (f" --page {args.page}" if args.page != "safe_rl_scenes" else "")
    )
    text = (
        f"<!-- generated by: {cmd} -->\n"
        "# Safe RL on the hard scenes\n\n"
        f"Generated by `{cmd}` (the page, [{args.page}.csv]({args.page}.csv) and "
        "the training curves below; method flags and discussion in "
        "[docs/rl.md](../rl.md#safe-rl-on-the-hard-scenes)).\n\n"
        f"* **Training**: every learned method {args.timesteps} timesteps (agent-steps) per run, "
        f"training seeds {','.join(map(str, seeds))}, `cbf-marl train "
        + " ".join(COMMON[:-3]) + "` plus the method's flags; 8 arenas of 8 agents on the "
        "array vector env, each arena with its own map. Training layouts: arena b of the run "
        "with seed s draws episode k's layout (scene k mod 3, starting at scene s + b) from "
        "`default_rng(s + b)`.\n"
        f"* **Evaluation**: `scene_trials(scene, {args.trials}, seed={args.eval_seed})` per "
        "scene (children of `SeedSequence("
        f"{args.eval_seed})`: layouts never drawn in training; seed {args.eval_seed} was not "
        "used for training or tuning), N = 8, the paper's 100 s horizon, deterministic "
        "policies; mean ± std over the training seeds.\n"
        f"* Training wall time per run: {min(walls, default=0):.0f}-{max(walls, default=0):.0f} s "
        "(`wall_seconds` of train_config.json; 2-core machine shared with other jobs).\n\n"
        "Columns: success = trials in which all 8 agents converged within 100 s; t_mean over "
        "those; agents home = agents that reached their goal at least once, share of all; "
        "h_min the worst agent-agent |xi_ij|^2 - (2 r0)^2 over the trials; h_obs_min the worst "
        "|p_i - c_k|^2 - (r0 + rho_k)^2; collision trials = trials with h_min < 0 or "
        "h_obs_min < 0; episode cost = the training env's safety cost (contacts with agents and "
        "obstacles, the wall) summed over a trial's steps and agents; contact cost = the same "
        "without the wall term (agent-agent and agent-obstacle contacts only); training cost = "
        "the full cost summed over every agent-step of training (all arenas, the curve's "
        "`training_cost`). Reference rows: one deterministic run per trial.\n\n"
        + head + body
        + "\n## Training\n\nFirst and last row of each run's `training_curve.csv` (each row "
        "summarises the last finished training episodes, 600 steps = 30 s each, the stochastic "
        "policy); mean ± std over the seeds. Cost weight: the reward's weight on the cost at "
        "the end (-W for the penalty, -lambda for PPO-Lagrangian).\n\n"
        + summary
        + f"\n![training curves]({figure})\n"
    )
    page = out / f"{args.page}.md"
    if page.is_file() and END_GENERATED in page.read_text():  # keep the hand-written part
        text += "\n" + END_GENERATED + page.read_text().split(END_GENERATED, 1)[1]
    page.write_text(text)
    print(text)


def plot_curves(curves: dict[str, list[list[dict]]], path: Path) -> None:
    import matplotlib  # optional dependency (plots only)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # after choosing the backend

    keys = (
        ("return_mean", "episode return per agent"),
        ("cost_mean", "episode cost (sum over steps and agents)"),
        ("training_cost", "training cost (cumulative)"),
    )
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    for i, (name, runs) in enumerate(curves.items()):
        n = min(len(r) for r in runs)
        if not n:
            continue
        t = np.array([float(runs[0][j]["timesteps"]) for j in range(n)])
        for ax, (k, label) in zip(axes, keys, strict=True):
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
