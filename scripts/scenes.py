"""The scene tables of docs/results/scenes.md: every benchmark scene under every policy,
without and with deadlock resolution, plus a Fig. 1-style snapshot and a GIF per scene
(docs/figures/scenes/, shown in docs/scenes.md).

Each (scene, deadlock resolution off/on) pair is one ``cbf-marl table`` run (cached, resumable)::

    python scripts/scenes.py --trials 10 --n-agents 8 --jobs 2

is the same as, per scene S, ``cbf-marl table --scene S --n-agents 8 --trials 10 --tables 1
--out results/scenes/S/paper`` and the same with ``--policy-option deadlock_resolution=right_hand
--out results/scenes/S/dr``; the script then writes the summary table between the ``scenes``
markers of docs/results/scenes.md and the pictures into docs/figures/scenes/. ``antipodal`` and
``swap`` are also run exactly symmetric (``--scene-jitter 0 --trials 1``, rows "(exact)").
"""

from __future__ import annotations

import argparse
from pathlib import Path

from _docs import fmt, replace_section

from cbf_marl.montecarlo.config import TableConfig
from cbf_marl.montecarlo.tables import run_tables
from cbf_marl.params import scaled_params
from cbf_marl.policies import POLICIES
from cbf_marl.policies.spec import row_label
from cbf_marl.scenes import SCENES

#: "dr": the right-hand rule alone (``deadlock_resolution=True`` is turn taking since issue 21:
#: scripts/scene_tables.py)
MODES = {"paper": {}, "dr": {"deadlock_resolution": "right_hand"}}
#: the symmetric scenes also run exactly (no perturbation: one trial, ``--scene-jitter 0``)
EXACT = ("antipodal", "swap")


def scene_rows(scene: str, mode: str, run) -> list[str]:  # noqa: ANN001
    lines = []
    for p in run.config.policies:
        row, live = run.rows[1][p], run.liveness[1][p]
        dr_active = sum(r.get("n_deadlock_active", 0) for r in run.records if r["policy"] == p)
        lines.append(
            f"| {scene} | {row_label(p)} | {'on' if mode == 'dr' else 'off'} | "
            f"{live['n_converged']}/{live['trials']} | {fmt(row['t_mean'], 1)} | "
            f"{fmt(live['agent_t_max'], 1)} | {live['n_gridlock']} | {live['n_moving']} | "
            f"{fmt(row['h_min'], 3)} | {fmt(row.get('h_obs_min'), 3)} | "
            f"{row['n_infeasible']} | {dr_active if mode == 'dr' else '–'} |"
        )
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--n-agents", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--scenes", default=",".join(SCENES))
    ap.add_argument("--out", default="results/scenes")
    ap.add_argument("--doc", default="docs/results/scenes.md")
    ap.add_argument("--figures", default="docs/figures/scenes")
    ap.add_argument("--no-figures", action="store_true")
    args = ap.parse_args(argv)
    scenes = [s.strip() for s in args.scenes.split(",") if s.strip()]
    params = scaled_params(args.n_agents)
    lines = [
        f"`python scripts/scenes.py --trials {args.trials} --n-agents {args.n_agents} "
        f"--seed {args.seed}` (one `cbf-marl table --scene S --tables 1` run per scene and "
        "mode, outputs in results/scenes/S/{paper,dr}).",
        "",
        "| scene | policy | deadlock res. | converged | t_mean (s) | agent t_max (s) | "
        "gridlock | moving | h_min | h_obs_min | # infeasible | DR active (agent-samples) |",
        "|---" * 12 + "|",
    ]
    runs = [(s, s, args.trials, None) for s in scenes]
    runs += [(f"{s} (exact)", s, 1, 0.0) for s in EXACT if s in scenes]
    for label, scene, trials, jitter in runs:
        for mode, opts in MODES.items():
            cfg = TableConfig(
                trials=trials, seed=args.seed, n_agents=args.n_agents, tables=(1,),
                params=params, scene=scene, scene_jitter=jitter,
                policy_options={p: opts for p in POLICIES},
            )
            sub = scene if jitter is None else f"{scene}_exact"
            run = run_tables(cfg, Path(args.out) / sub / mode, n_jobs=args.jobs,
                             progress=False)
            lines += scene_rows(label, mode, run)
    replace_section(args.doc, "scenes", "\n".join(lines))
    print("\n".join(lines))
    if not args.no_figures:
        import matplotlib  # the pictures only

        matplotlib.use("Agg")
        from cbf_marl.scene_figures import write_scene_pictures

        for path in write_scene_pictures(scenes, args.n_agents, args.figures, args.seed):
            print(f"wrote {path} ({path.stat().st_size // 1024} KB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
