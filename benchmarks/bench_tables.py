"""Wall time of the Monte Carlo Tables I and II (100 trials each, all cores), per policy and total.

Two measurements, each on a fresh cache (a temporary directory):

* ``combined``: exactly what ``cbf-marl table`` does (all policies in one parallel pass per
  table), cold: worker start-up included. Reports the wall time per table and in total, the sum
  of per-trial compute times, and the parallel/caching overhead
  ``wall - sum(trial seconds) / workers``.
* ``per-policy``: each policy alone (its Table I, then its Table II), so each policy gets its
  own wall time.

Usage: ``python benchmarks/bench_tables.py [--trials 100] [--jobs -1] [--mode both]``.
The CPU may be shared: timings are noisy, rerun before drawing conclusions.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from cbf_marl.montecarlo import TableConfig, run_tables
from cbf_marl.policies import POLICIES, display_name


def _compute(run, table: int | None = None) -> float:
    return sum(s.compute_seconds for (t, _), s in run.stats.items() if table in (None, t))


def bench_combined(config: TableConfig, jobs: int, root: Path) -> None:
    t0 = time.perf_counter()
    run = run_tables(config, root / "combined", n_jobs=jobs, progress=False)
    wall = time.perf_counter() - t0
    w = run.n_workers
    print(f"\n== combined run (as `cbf-marl table`), {w} workers, cold start ==")
    print(f"{'policy':<10} {'table':>5} {'trials':>6} {'compute s':>10} {'s/trial':>8}")
    for (t, p), s in run.stats.items():
        n = s.computed
        print(f"{display_name(p):<10} {t:>5} {n:>6} {s.compute_seconds:>10.2f} "
              f"{s.compute_seconds / max(n, 1):>8.3f}")
    for t, wt in run.wall_seconds.items():
        c = _compute(run, t)
        print(f"Table {t}: wall {wt:6.2f} s, compute {c:7.2f} s, ideal {c / w:6.2f} s, "
              f"overhead {wt - c / w:+5.2f} s")
    c = _compute(run)
    print(f"TOTAL (sampling, cache and output files included): wall {wall:6.2f} s, "
          f"compute {c:7.2f} s, ideal wall {c / w:6.2f} s, overhead {wall - c / w:+5.2f} s "
          f"({100 * (wall - c / w) / wall:.1f} % of wall), parallel efficiency "
          f"{100 * c / w / wall:.1f} %")


def bench_per_policy(config: TableConfig, jobs: int, root: Path) -> None:
    print("\n== each policy alone (Table I then Table II) ==")
    print(f"{'policy':<10} {'I wall s':>9} {'II wall s':>9} {'sum s':>8} {'compute s':>10}")
    tot = comp = 0.0
    for p in config.policies:
        cfg = TableConfig(trials=config.trials, seed=config.seed, policies=(p,),
                          params=config.params)
        t0 = time.perf_counter()
        run = run_tables(cfg, root / p, n_jobs=jobs, progress=False, write=False)
        wall = time.perf_counter() - t0
        tot += wall
        comp += _compute(run)
        print(f"{display_name(p):<10} {run.wall_seconds[1]:>9.2f} {run.wall_seconds[2]:>9.2f} "
              f"{wall:>8.2f} {_compute(run):>10.2f}")
    print(f"{'TOTAL':<10} {'':>9} {'':>9} {tot:>8.2f} {comp:>10.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=-1)
    ap.add_argument("--policies", default="all")
    ap.add_argument("--mode", choices=("combined", "per-policy", "both"), default="both")
    args = ap.parse_args()
    pols = tuple(POLICIES) if args.policies == "all" else tuple(args.policies.split(","))
    config = TableConfig(trials=args.trials, seed=args.seed, policies=pols)
    with tempfile.TemporaryDirectory(prefix="bench_tables_") as tmp:
        root = Path(tmp)
        if args.mode in ("combined", "both"):
            bench_combined(config, args.jobs, root)
        if args.mode in ("per-policy", "both"):
            bench_per_policy(config, args.jobs, root)


if __name__ == "__main__":
    main()
