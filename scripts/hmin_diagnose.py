"""Where a scene cell's worst h_min comes from (issue 21): the pair, the time and its start.

    python scripts/hmin_diagnose.py --scene obstacles --n-agents 8 --trials 100 --seed 0 \\
        --policy pcca --barrier-margin 0.2 [--below -0.05] [--worst 3]

Reruns the trials of ``scene_trials(scene, trials, seed)`` whose h_min is below ``--below``
(or the ``--worst`` lowest) with the recommended stack (``nominal="path"``,
``deadlock_resolution=True``, or False with ``--no-resolution``; ``barrier_margin``), and
prints for each the pair (i, j) and the time of its minimum of h_ij = |p_i - p_j|^2 -
(2 r0)^2, h_ij at t = 0 (a pair that starts inside the filter's margin, h_ij(0) < m, has no
room to absorb a first-sample mismatch), the pair's approach d . (u_i - u_j) (d = p_i - p_j;
negative: the applied accelerations close the pair) at the first samples, and the largest
one-sample change of either agent's applied acceleration in the second before the minimum (a
nominal that switches: PCCA predicts a neighbour from its last sample). The trials' h_min is
read from a rerun, not from a cache.
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np

from cbf_marl.montecarlo import run_trial
from cbf_marl.scenes import scene_trials


def pair_minimum(p, r0):  # noqa: ANN001, ANN201
    """(sample, i, j, h_ij over time) of the smallest h_ij over the trial; p (T, N, 2)."""
    d = p[:, :, None, :] - p[:, None, :, :]
    h = np.einsum("tijd,tijd->tij", d, d) - 4.0 * r0 * r0
    n = p.shape[1]
    iu, ju = np.triu_indices(n, 1)
    hp = h[:, iu, ju]
    t, k = np.unravel_index(int(np.argmin(hp)), hp.shape)
    return int(t), int(iu[k]), int(ju[k]), h[:, iu[k], ju[k]]


def describe(k: int, r, r0: float, dt: float) -> str:  # noqa: ANN001
    """Trial k's line (module docstring) from its recorded run r."""
    p, u = np.asarray(r.p), np.asarray(r.u)
    t, i, j, h = pair_minimum(p, r0)
    d = p[:3, i] - p[:3, j]
    approach = [float(d[s] @ (u[s, i] - u[s, j])) for s in range(min(3, len(u)))]
    # the largest one-sample change of either agent's applied acceleration in the second
    # before the minimum (a nominal that switches: PCCA predicts from the last sample)
    lo = max(1, t - round(1.0 / dt))
    jump, who, when = 0.0, i, 0
    for a_ in (i, j):
        du = np.linalg.norm(np.diff(u[lo - 1 : t + 1, a_], axis=0), axis=1)
        if du.size and float(du.max()) > jump:
            jump, who, when = float(du.max()), a_, lo + int(np.argmax(du))
    return (f"  trial {k}: h_min {float(h[t]):.4f} at t = {t * dt:.2f} s, pair ({i}, {j}), "
            f"h_ij(0) = {float(h[0]):.4f}, d.(u_i - u_j) at k = 0, 1, 2: "
            + ", ".join(f"{a:.2f}" for a in approach)
            + f"; largest |u(k) - u(k-1)| of the pair in the second before: {jump:.2f} m/s^2 "
            f"(agent {who}, t = {when * dt:.2f} s); converged {r.converged}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scene", default="obstacles")
    ap.add_argument("--n-agents", type=int, default=8)
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--policy", default="pcca")
    ap.add_argument("--barrier-margin", type=float, default=0.2)
    ap.add_argument("--below", type=float, default=-0.05)
    ap.add_argument("--no-resolution", action="store_true",
                    help="deadlock_resolution=False instead of True (what the protocol costs)")
    ap.add_argument("--worst", type=int, default=0,
                    help="also the WORST lowest trials, whatever their h_min")
    args = ap.parse_args(argv)
    if args.trials < 1:
        ap.error(f"--trials must be >= 1, got {args.trials}")
    scs = scene_trials(args.scene, args.trials, seed=args.seed, n_agents=args.n_agents)
    res = []  # (h_min, trial, its line): one run per trial, the trajectory dropped after it
    for k, sc in enumerate(scs):
        params = replace(sc.default_params(), barrier_margin=args.barrier_margin)
        r = run_trial(args.policy, sc, params=params, nominal="path",
                      deadlock_resolution=not args.no_resolution)
        res.append((float(r.h_min), k, describe(k, r, params.agent_radius, params.dt)))
    res.sort()
    below = [line for h, _, line in res if h < args.below]
    worst = [line for h, _, line in res[: args.worst] if not h < args.below]
    print(f"{args.scene} N={args.n_agents} {args.policy} m={args.barrier_margin}"
          + (" deadlock_resolution=False" if args.no_resolution else "") + ": "
          f"{len(below)}/{len(res)} trials with h_min < {args.below}; worst {res[0][0]:.4f} "
          f"(trial {res[0][1]})")
    for line in below + worst:
        print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
