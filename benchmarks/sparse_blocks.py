"""Dense DAQP against the sparse path (Clarabel + exact polish) on the blocks of real joint QPs.

The blocks are those :func:`cbf_marl.policies.rows.solve_rows` solves in a closed-loop
Centralized trial at N agents (paper density, a sensing radius, the paper's LQR), from the
crowded start; each is solved by both, in process CPU time, and the answers compared. The
crossover sets ``cbf_marl.policies.rows.SPARSE_MIN_AGENTS`` (docs/scale.md).

Usage (from the repository root)::

    python benchmarks/sparse_blocks.py --n-agents 1000 --steps 3
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from cbf_marl.montecarlo.trial import run_trial  # noqa: E402
from cbf_marl.params import scaled_params  # noqa: E402
from cbf_marl.policies import rows  # noqa: E402
from cbf_marl.qp import get_backend, solve_sparse  # noqa: E402
from cbf_marl.scenarios import sample_trials  # noqa: E402

BINS = (2, 10, 25, 50, 75, 100, 150, 250, 500, 1000, 10**9)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-agents", type=int, default=1000)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--sensing-radius", type=float, default=10.0)
    args = ap.parse_args()
    daqp = get_backend("daqp")
    seen: list[tuple[int, float, float, float]] = []  # (agents, daqp s, sparse s, max |dx|)
    block_qp = rows._block_qp

    def both(R, agents, rp, ra, zref, lbp, lba):  # noqa: ANN001, ANN202
        out = block_qp(R, agents, rp, ra, zref, lbp, lba)
        t0 = time.process_time()
        d = daqp(*out[:4])
        t1 = time.process_time()
        s = solve_sparse(*rows._block_qp_sparse(R, agents, rp, ra, zref, lbp, lba))
        t2 = time.process_time()
        if d.found and s.found:
            seen.append((agents.size, t1 - t0, t2 - t1, float(np.abs(d.x - s.x).max())))
        return out

    rows._block_qp = both  # every block goes through both solvers (DAQP's answer is used)
    rows.SPARSE_MIN_AGENTS = 0
    params = scaled_params(args.n_agents)
    (sc,) = sample_trials(1, seed=0, params=params, n_agents=args.n_agents)
    run_trial(
        "centralized", sc, params, record=False, max_steps=args.steps,
        sensing_radius=args.sensing_radius,
    )
    a = np.array(seen)
    print(f"{len(a)} blocks; largest |x_daqp - x_sparse| = {a[:, 3].max():.1e}")
    print(f"{'agents':>12} {'blocks':>7} {'daqp median':>12} {'sparse median':>14} {'ratio':>7}")
    for lo, hi in zip(BINS[:-1], BINS[1:], strict=True):
        sel = (a[:, 0] >= lo) & (a[:, 0] < hi)
        if sel.any():
            d, s = np.median(a[sel, 1]), np.median(a[sel, 2])
            print(f"{lo:>5}-{hi - 1:<6} {sel.sum():>7} {d * 1e3:>10.2f}ms {s * 1e3:>12.2f}ms "
                  f"{d / s:>7.2f}")


if __name__ == "__main__":
    main()
