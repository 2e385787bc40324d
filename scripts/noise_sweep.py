"""PCCA under sensing noise: h_min and liveness against the noise level (cbf_marl.studies).

Writes docs/figures/noise_sweep.png, the table between the ``noise`` markers of docs/beyond.md
and a JSON record of every trial::

    python scripts/noise_sweep.py                         # 100 trials, seed 0, 6 levels x 3
    python scripts/noise_sweep.py --trials 20 --doc out/x.md --png out/x.png --json out/x.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from _docs import fmt, replace_section

from cbf_marl.studies import ACCEL_VARIANTS, NOISE_LEVELS, noise_sweep, plot_noise_sweep


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--policy", default="pcca")
    ap.add_argument("--levels", default=",".join(f"{x:g}" for x in NOISE_LEVELS))
    ap.add_argument("--jobs", type=int, default=-1)
    ap.add_argument("--doc", default="docs/beyond.md")
    ap.add_argument("--png", default="docs/figures/noise_sweep.png")
    ap.add_argument("--json", default="results/noise_sweep.json")
    ap.add_argument(
        "--from-json", action="store_true", help="no simulation: redraw from --json's record"
    )
    args = ap.parse_args(argv)
    levels = [float(x) for x in args.levels.split(",") if x.strip()]

    if args.from_json:  # redraw and rewrite from a previous run's record
        saved = json.loads(Path(args.json).read_text())
        rows, records, wall = saved["rows"], saved["trials"], saved["wall_seconds"]
    else:
        t0 = time.perf_counter()
        rows, records = noise_sweep(
            args.trials, args.seed, levels, ACCEL_VARIANTS, args.policy, n_jobs=args.jobs
        )
        wall = time.perf_counter() - t0
    cmd = (
        f"python scripts/noise_sweep.py --trials {args.trials} --seed {args.seed} "
        f"--policy {args.policy} --levels {args.levels}"
    )
    png = plot_noise_sweep(
        rows,
        args.png,
        f"{args.policy}, {args.trials} trials per point, "
        f"seed {args.seed}, 5 agents; pos_noise = vel_noise",
    )
    lines = [
        f"Command: `{cmd}` ({wall:.0f} s wall, {len(records)} trials).",
        "",
        "| accelerations | noise std | h_min | median h_min | # h<0 | # h<-1 | t_mean (s) | "
        "# no converge | # gridlock |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['variant']} | {r['level']:g} | {fmt(r['h_min'])} | {fmt(r['h_min_median'])}"
            f" | {r['n_collided']} | {r['n_serious']} | {fmt(r['t_mean'], 2)} | "
            f"{r['n_no_converge']} | {r['n_gridlock']} |"
        )
    replace_section(args.doc, "noise", "\n".join(lines))
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not args.from_json:
        out.write_text(
            json.dumps(
                {"command": cmd, "wall_seconds": wall, "rows": rows, "trials": records}, indent=1
            )
        )
    print("\n".join(lines))
    print(f"wrote {png}, {args.doc}, {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
