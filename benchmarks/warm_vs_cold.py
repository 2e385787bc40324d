"""Warm vs cold start of the Centralized joint QP with a sensing radius: the same optimum to
solver tolerance, not the same floats.

The warm start (:func:`cbf_marl.policies.rows.solve_rows` ``warm``) seeds the working set with
the rows active at the last answer; any start set reaches the same optimum, but DAQP stops at
its own tolerance from a different side, so the controls differ in the last digits. Usage::

    python benchmarks/warm_vs_cold.py --n-agents 30 --trials 3 --steps 200

runs the closed loop with the warm-started filter, feeds the very same states to a filter
whose warm start is cleared before every call, and prints the largest control difference.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from cbf_marl.dynamics import step as zoh_step  # noqa: E402
from cbf_marl.params import scaled_params  # noqa: E402
from cbf_marl.policies import PublicState, make_policy  # noqa: E402
from cbf_marl.policies.nominal import LQR  # noqa: E402
from cbf_marl.scenarios import sample_trials  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-agents", type=int, default=30)
    ap.add_argument("--trials", type=int, default=3)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--radius", type=float, default=10.0)
    args = ap.parse_args(argv)
    prm = scaled_params(args.n_agents)
    worst, n_calls = 0.0, 0
    for sc in sample_trials(args.trials, 0, prm, args.n_agents):
        warm = make_policy("centralized", prm, sensing_radius=args.radius)
        cold = make_policy("centralized", prm, sensing_radius=args.radius)
        warm.reset(sc.n_agents)
        cold.reset(sc.n_agents)
        nom = LQR(prm)
        nom.reset(sc.goals)
        p, v, a = sc.starts.copy(), np.zeros_like(sc.starts), np.zeros_like(sc.starts)
        for k in range(args.steps):
            s = PublicState(p, v, a, k)
            u0 = nom(p, v, a)
            cold._warm_keys = cold._warm_keys[:0]  # no working set carried over
            cold._warm_a = cold._warm_a[:0]
            uw, uc = warm(s, u0).u, cold(s, u0).u
            worst = max(worst, float(np.abs(uw - uc).max()))
            n_calls += 1
            p, v = zoh_step(p, v, uw, prm.dt)
            a = uw
    print(f"centralized, N = {args.n_agents}, sensing radius {args.radius:g}: {n_calls} calls, "
          f"max |u_warm - u_cold| = {worst:.3g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
