"""Measurements behind the env's default action bound ``DEFAULT_MAX_ACCEL`` (docs/env.md).

Prints, per component of the acceleration, in the paper's arena (N = 5, R0 = 11, r0 = 2):

1. the LQR's largest possible demand, ``k_p * 2 (R0 - r0)`` (at rest, goal diametrically
   opposite), and the largest it asks for on the paper's 100 Table I trials (no filter);
2. the largest safe acceleration each CBF filter asks for on those trials (LQR nominal);
3. the shield under a random nominal drawn uniformly from the env's box (what an untrained
   policy sends): the largest filtered acceleration, and the share of components the box clips.

Usage: ``python benchmarks/action_bound.py [--trials 100] [--episodes 4]``.
"""

from __future__ import annotations

import argparse

import numpy as np

from cbf_marl.envs.arena import DEFAULT_MAX_ACCEL
from cbf_marl.montecarlo import run_trial
from cbf_marl.params import ArenaParams
from cbf_marl.policies.nominal import lqr_gain
from cbf_marl.scenarios import sample_trials
from cbf_marl.shield import shielded_env


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--steps", type=int, default=400)
    args = ap.parse_args()
    prm = ArenaParams()
    k_p = float(lqr_gain(prm.lqr_q, prm.lqr_r)[0, 0])
    print(f"a_max (DEFAULT_MAX_ACCEL) = {DEFAULT_MAX_ACCEL:g}")
    print(
        f"LQR worst case k_p * 2 (R0 - r0) = {k_p:.4f} * {2 * prm.wall_radius:g} = "
        f"{k_p * 2 * prm.wall_radius:.2f}"
    )
    trials = sample_trials(args.trials, seed=0)
    for policy in ("none", "centralized", "ccs2", "pcca", "pcca_lpf", "df", "dr"):
        used = [run_trial(policy, sc, record=False).max_accel_used for sc in trials]
        over = sum(u > DEFAULT_MAX_ACCEL for u in used)
        label = "LQR, no filter" if policy == "none" else policy
        print(
            f"{label:>15}: max |u| component {max(used):9.2f} over {args.trials} trials; "
            f"trials above a_max: {over}"
        )
    for policy in ("centralized", "pcca"):
        env = shielded_env(policy, n_agents=5, max_cycles=args.steps)
        rng = np.random.default_rng(0)
        u_max, clipped, total, cost = 0.0, 0, 0, 0.0
        for ep in range(args.episodes):
            env.reset(seed=ep)
            while env.agents:
                nominal = {
                    a: rng.uniform(-DEFAULT_MAX_ACCEL, DEFAULT_MAX_ACCEL, 2) for a in env.agents
                }
                _, _, _, _, infos = env.step(nominal)
                u = np.array([infos[a]["filter_u_safe"] for a in env.possible_agents])
                u_max = max(u_max, float(np.abs(u).max()))
                clipped += int((np.abs(u) > DEFAULT_MAX_ACCEL).sum())
                total += u.size
            cost += sum(infos[a]["episode_cost"] for a in env.possible_agents)
        print(
            f"shield {policy:>11}, random nominal in the box: max |u_safe| {u_max:.2f}, "
            f"clipped {clipped}/{total} components, mean episode cost (sum over agents) "
            f"{cost / args.episodes:.1f}"
        )


if __name__ == "__main__":
    main()
