"""The plain per-agent loop: the reference the step benchmarks state their speed-ups against.

Every host of a decentralized joint policy (CCS2, PCCA) builds its whole QP (every pair, every
wall: N (N - 1) / 2 + N rows over 3 N variables) as one dense problem, skips it exactly when its
nominal already satisfies every row, and otherwise hands it to native DAQP. Same policy, same
answers (up to DAQP's tolerance), none of the shortcuts of :mod:`cbf_marl.policies.rows`.

Usage (from the repository root)::

    python benchmarks/plain_loop.py --n-agents 50 --steps 40

times the first ``--steps`` control steps (the crowded start) of the same closed-loop trial
with the library's PCCA and with the plain loop, and prints both and their ratio.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from cbf_marl.params import scaled_params  # noqa: E402
from cbf_marl.policies import make_policy  # noqa: E402
from cbf_marl.policies.base import PublicState, SafetyFilter  # noqa: E402
from cbf_marl.policies.joint import JointHostFilter, JointLayout  # noqa: E402
from cbf_marl.scenarios import sample_trials  # noqa: E402


def plain(policy: str, params) -> SafetyFilter:  # noqa: ANN001
    """``policy`` (ccs2, pcca, pcca_lpf) with every host on one dense QP (the plain loop)."""
    f = make_policy(policy, params)
    if not isinstance(f, JointHostFilter):
        raise ValueError(f"the plain loop is for the joint hosts (ccs2, pcca), got {policy!r}")
    make = f.layout

    def dense_layout(i: int, n: int) -> JointLayout:
        lay = make(i, n)
        if not lay.dense:
            lay = JointLayout(n, lay.wall_agents, params.wall_weight, dense=True)
            f._shared_layout = lay  # one shared dense layout, as the small-N default
        return lay

    f.layout = dense_layout  # type: ignore[method-assign]
    return f


def time_steps(filt: SafetyFilter, sc, params, steps: int) -> list[float]:  # noqa: ANN001
    """Wall time of each of the first ``steps`` filter calls of the closed-loop trial."""
    from cbf_marl.dynamics import step as zoh_step
    from cbf_marl.policies.nominal import LQR

    n = sc.n_agents
    p, v, a = sc.starts.copy(), np.zeros((n, 2)), np.zeros((n, 2))
    nom = LQR(params)
    nom.reset(sc.goals)
    filt.reset(n)
    out = []
    for k in range(steps):
        u0 = nom(p, v, a)
        t0 = time.perf_counter()
        u = filt(PublicState(p, v, a, k), u0).u
        out.append(time.perf_counter() - t0)
        p, v = zoh_step(p, v, u, params.dt)
        a = u
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", default="pcca")
    ap.add_argument("--n-agents", type=int, default=50)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cpu", action="store_true", help="process CPU time instead of wall time")
    args = ap.parse_args()
    if args.cpu:  # a shared machine: CPU time is far less sensitive to the others' load
        time.perf_counter = time.process_time  # type: ignore[assignment]
    params = scaled_params(args.n_agents)
    (sc,) = sample_trials(1, seed=args.seed, params=params, n_agents=args.n_agents)
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        fast = time_steps(make_policy(args.policy, params), sc, params, args.steps)
        ref = time_steps(plain(args.policy, params), sc, params, args.steps)
    f, r = 1e3 * np.mean(fast), 1e3 * np.mean(ref)
    print(f"{args.policy} N={args.n_agents}, first {args.steps} steps, mean per step:")
    for label, t in (("library", fast), ("plain loop", ref)):
        print(
            f"  {label:<11} {1e3 * np.mean(t):8.2f} ms  (median {1e3 * np.median(t):.2f}, "
            f"max {1e3 * max(t):.2f})"
        )
    print(f"  speed-up    {r / f:8.2f} x")


if __name__ == "__main__":
    main()
