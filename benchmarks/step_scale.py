"""Step time against N per policy, with and without a sensing radius: JSON and a log-log plot.

Whole control step = LQR nominal + every agent's filter (:func:`cbf_marl.bench.bench_step`),
timed inside real closed-loop trials at the paper's density (arena scaled with N), from the
crowded start, in process CPU time: the machine may be shared, and CPU time is much less
sensitive to that than wall time (``cbf-marl bench`` gives wall time).

Usage (from the repository root)::

    python benchmarks/step_scale.py --out docs/results/scale_steps.json \
        --plot docs/figures/scale_steps.png

``--cases`` picks policy:radius:N,N,... groups (radius ``inf`` = the paper's all pairs);
``--steps`` are the timed steps per case at N <= 100, fewer above (see ``steps_for``);
``--param KEY=VALUE`` overrides an ArenaParams field (e.g. ``lqr_max_speed=6``, the saturated
LQR); ``--dense-blocks`` solves every block with dense DAQP (the path before the sparse one:
``cbf_marl.policies.rows.SPARSE_MIN_AGENTS = 0``), the baseline of the sparse path's speed-up.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from cbf_marl.bench import bench_step  # noqa: E402
from cbf_marl.params import parse_param_overrides  # noqa: E402
from cbf_marl.policies import rows  # noqa: E402

DEFAULT_CASES = (
    "df:inf:5,20,50,100",
    "centralized:inf:5,20,50,100",
    "pcca:inf:5,20,50",
    "df:10:5,20,50,100,200,500,1000",
    "centralized:10:5,20,50,100,200,500,1000",
    "pcca:10:5,20,50,100,200,500,1000",
)


def steps_for(n: int, steps: int) -> int:
    """Timed steps: ``steps`` up to N = 100, then fewer (the crowded start is the costly part)."""
    return steps if n <= 100 else max(10, steps // (2 if n <= 200 else 4))


def cpu_bench(
    policy: str, n: int, steps: int, radius: float, overrides: dict | None = None
) -> dict:
    """bench_step timed in process CPU time (perf_counter swapped for process_time)."""
    real = time.perf_counter
    time.perf_counter = time.process_time  # type: ignore[assignment]
    try:
        r = bench_step(policy, n, steps, sensing_radius=radius, overrides=overrides)
    finally:
        time.perf_counter = real  # type: ignore[assignment]
    return {
        **{k: r[k] for k in ("policy", "n_agents", "steps", "arena_radius")},
        "sensing_radius": None if math.isinf(radius) else radius,  # None: all pairs
        "cpu_median_s": r["median_s"],
        "cpu_p99_s": r["p99_s"],
        "cpu_mean_s": r["mean_s"],
    }


def plot(rows: list[dict], path: str) -> None:
    import matplotlib  # optional heavy dependency: only for the figure

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    keys = sorted({(r["policy"], r["sensing_radius"]) for r in rows}, key=str)
    for pol, rad in keys:
        pts = sorted(
            (r["n_agents"], r["cpu_median_s"])
            for r in rows
            if r["policy"] == pol and r["sensing_radius"] == rad
        )
        ls = "-" if rad is None else "--"
        label = f"{pol}, " + ("all pairs" if rad is None else f"radius {rad:g} m")
        ax.loglog(*zip(*pts, strict=True), ls, marker="o", label=label)
    ax.axhline(0.05, color="grey", lw=0.8)
    ax.text(5, 0.055, "dt = 50 ms", color="grey", fontsize=8)
    ax.set_xlabel("agents N (paper density)")
    ax.set_ylabel("median CPU time per control step [s]")
    ax.legend(fontsize=7)
    ax.grid(True, which="both", lw=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="*", default=list(DEFAULT_CASES))
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--out", default="scale_steps.json")
    ap.add_argument("--plot", default=None)
    ap.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="an ArenaParams override as in cbf-marl bench, e.g. lqr_max_speed=6 (repeatable)",
    )
    ap.add_argument(
        "--dense-blocks",
        action="store_true",
        help="every joint-QP block by dense DAQP (SPARSE_MIN_AGENTS = 0): the sparse baseline",
    )
    args = ap.parse_args()
    overrides = parse_param_overrides(args.param, forbidden=("n_agents", "arena_radius"))
    if args.dense_blocks:
        rows.SPARSE_MIN_AGENTS = 0
    out = []
    for case in args.cases:
        pol, rad, ns = case.split(":")
        for n in (int(x) for x in ns.split(",")):
            r = cpu_bench(pol, n, steps_for(n, args.steps), float(rad), overrides)
            out.append(r)
            print(
                f"{pol:<12} N={n:>5} radius={rad:>4}  cpu median {r['cpu_median_s'] * 1e3:9.2f} ms"
                f"  p99 {r['cpu_p99_s'] * 1e3:9.2f} ms  ({r['steps']} steps)",
                flush=True,
            )
            Path(args.out).write_text(json.dumps(out, indent=1))
    if args.plot:
        plot(out, args.plot)


if __name__ == "__main__":
    main()
