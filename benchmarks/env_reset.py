"""Construction and reset time of ``arena_v0.parallel_env(n_agents=N)`` (arena scaled with N).

Prints, per N, the median over ``--repeats`` of constructing the env and of one ``reset(seed)``
(new seed each time), in milliseconds. The issue's target: N = 15 resets in < 1 s.
Usage: ``python benchmarks/env_reset.py [--n 5 15 50] [--repeats 20]``.
"""

from __future__ import annotations

import argparse
import statistics
import time

from cbf_marl import arena_v0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, nargs="+", default=[5, 15, 50])
    ap.add_argument("--repeats", type=int, default=20)
    args = ap.parse_args()
    for n in args.n:
        build, reset = [], []
        for seed in range(args.repeats):
            t0 = time.perf_counter()
            env = arena_v0.parallel_env(n_agents=n)
            t1 = time.perf_counter()
            env.reset(seed=seed)
            t2 = time.perf_counter()
            build.append(t1 - t0)
            reset.append(t2 - t1)
        print(
            f"N = {n:3d} (R0 = {env.params.arena_radius:.2f}): construct "
            f"{1e3 * statistics.median(build):.2f} ms, "
            f"reset {1e3 * statistics.median(reset):.2f} ms "
            f"(max {1e3 * max(reset):.2f} ms over {args.repeats} seeds)"
        )


if __name__ == "__main__":
    main()
