"""Table I at N = 5, 10, 20 agents (density-preserving arenas) with wall time per policy, plus
the step benchmark's real-time margin at N = 50 (cbf_marl.studies.scale_study, cbf_marl.bench).

Writes the table between the ``scale`` markers of docs/beyond.md and results/scale/scale.json;
per-N table runs (cached, resumable) go to results/scale/n<N>::

    python scripts/scale_tables.py                                   # 100 trials per N
    python scripts/scale_tables.py --trials 5:100,10:100,20:30 --bench-n 50 --bench-steps 50
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

from _docs import fmt, replace_section

from cbf_marl.policies import POLICIES, display_name
from cbf_marl.studies import scale_study


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ns", default="5,10,20")
    ap.add_argument("--trials", default="100", help="N or N_agents:trials,... (e.g. 5:100,20:30)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--policies", default="all")
    ap.add_argument("--jobs", type=int, default=-1)
    ap.add_argument("--out", default="results/scale")
    ap.add_argument("--bench-n", type=int, default=50, help="0: no step benchmark")
    ap.add_argument("--bench-steps", type=int, default=50)
    ap.add_argument("--doc", default="docs/beyond.md")
    args = ap.parse_args(argv)
    ns = [int(x) for x in args.ns.split(",")]
    if ":" in args.trials:
        trials = {int(k): int(v) for k, v in (p.split(":") for p in args.trials.split(","))}
    else:
        trials = {n: int(args.trials) for n in ns}
    policies = list(POLICIES) if args.policies == "all" else args.policies.split(",")

    t0 = time.perf_counter()
    rows = scale_study(ns, trials, policies, args.seed, args.jobs, args.out)
    bench = []
    if args.bench_n:
        from cbf_marl.bench import bench_step

        bench = [bench_step(p, args.bench_n, args.bench_steps) for p in policies]
    wall = time.perf_counter() - t0
    trials_txt = ",".join(f"{n}:{trials[n]}" for n in ns)
    cmd = (
        f"python scripts/scale_tables.py --ns {args.ns} --trials {trials_txt} --seed "
        f"{args.seed} --policies {args.policies} --bench-n {args.bench_n} --bench-steps "
        f"{args.bench_steps}"
    )
    lines = [
        f"Command: `{cmd}` ({wall:.0f} s wall in all, {platform.python_version()}, "
        f"--jobs {args.jobs}). Wall = the policy's own `run_tables` call (0 when cached); "
        "CPU = sum of its trials' compute seconds.",
        "",
        "| N | R0 | policy | trials | t_mean (s) | t_max (s) | h_min | # h<0 | # no converge "
        "| # gridlock | # infeasible | wall (s) | CPU (s) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r.n_agents} | {r.arena_radius:.2f} | {display_name(r.policy)} | {r.trials} | "
            f"{fmt(r.row['t_mean'], 2)} | {fmt(r.row['t_max'], 2)} | {fmt(r.row['h_min'])} | "
            f"{r.safety['n_collided']} | {r.row['n_no_converge']} | "
            f"{r.liveness['n_gridlock']} | {r.row['n_infeasible']} | "
            f"{r.wall_seconds:.1f} | {r.compute_seconds:.1f} |"
        )
    if bench:
        lines += [
            "",
            f"Step benchmark, N = {args.bench_n} (arena R0 = {bench[0]['arena_radius']:.2f}), "
            f"{args.bench_steps} closed-loop steps per policy "
            f"(`cbf-marl bench --policies all --n-agents {args.bench_n} --steps "
            f"{args.bench_steps}`):",
            "",
            "| policy | median step (ms) | p99 (ms) | real-time margin (dt / median) |",
            "|---|---|---|---|",
        ]
        for b in bench:
            lines.append(
                f"| {display_name(b['policy'])} | {b['median_s'] * 1e3:.2f} | "
                f"{b['p99_s'] * 1e3:.2f} | {0.05 / b['median_s']:.1f}x |"
            )
    replace_section(args.doc, "scale", "\n".join(lines))
    out = Path(args.out) / "scale.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {
                "command": cmd,
                "wall_seconds": wall,
                "rows": [r.__dict__ for r in rows],
                "bench": bench,
            },
            indent=1,
        )
    )
    print("\n".join(lines))
    print(f"wrote {args.doc}, {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
