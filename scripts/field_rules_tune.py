"""Traffic rules as roadmap costs on the random fields (issue 21), on tuning seeds only.

    python scripts/field_rules_tune.py --scene obstacles_dense --n-agents 8 --seeds 100-119 \\
        --policies centralized,pcca --rules stack,lane_cost:1,lane_cost:3,roundabout:3,roundabout:10

Trial s is trial 0 of ``scene_trials(scene, 1, seed=s)`` (as scripts/gridlock_diagnose.py),
run with the recommended stack (the path nominal, ``deadlock_resolution=True``,
``barrier_margin`` 0.2) and the path nominal's roadmap weighted by a rule
(:class:`~cbf_marl.policies.path.Roadmap`'s ``edge_cost``; functions of the map only, so the
nominal stays legal for the decentralized policies):

* ``stack``: none (edge lengths, the shortest path);
* ``lane_cost:LAM``: a metre in a one-lane passage costs 1 + LAM (a point is in one when the
  two nearest barriers on opposite sides of it, obstacle surfaces or the wall, are less than
  4 r0 + 0.5 apart: two agents cannot pass there), so agents keep to the wide ways where they
  can (fewer head-on meetings in lanes, the dominant gridlock of gridlock_diagnose.py);
* ``roundabout:LAM``: a metre driven clockwise about the arena's centre costs 1 + LAM
  max(0, -t), t the cosine between the edge and the counter-clockwise tangent at its midpoint:
  traffic in the ring around the central cluster goes one way (a roundabout), so no two
  agents meet head-on there.

Prints converged trials, the worst h_min and h_obs_min per (rule, policy). Tuning seeds only
(100-199); nothing here is evaluated on seed 0.
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import replace

import numpy as np
from giveway_tune import seeds_of  # the tuning seeds' "100-119" syntax
from joblib import Parallel, delayed

from cbf_marl.montecarlo import run_trial
from cbf_marl.params import ArenaParams
from cbf_marl.policies.nominal import PathNominal
from cbf_marl.policies.path import EdgeCost
from cbf_marl.scenes import scene_trials

#: sample spacing along an edge for the one-lane test (m)
STEP = 0.25
#: how much wider than 4 r0 a passage must be for two agents to pass
SLACK = 0.5


def lane_fraction(a, b, obstacles, params):  # noqa: ANN001, ANN201
    """The share of each segment a_p -> b_p (shapes (P, 2)) that lies in a one-lane passage."""
    out = np.zeros(len(a))
    if len(obstacles) == 0:
        return out
    R0, r0 = params.arena_radius, params.agent_radius
    L = np.linalg.norm(b - a, axis=1)
    for k in range(len(a)):
        m = max(2, int(L[k] / STEP) + 1)
        q = a[k] + ((np.arange(m) + 0.5) / m)[:, None] * (b[k] - a[k])
        rel = obstacles[None, :, :2] - q[:, None, :]
        dist = np.linalg.norm(rel, axis=2)
        nq = np.linalg.norm(q, axis=1)
        D = np.concatenate([dist - obstacles[None, :, 2], (R0 - nq)[:, None]], axis=1)
        U = np.concatenate([rel / np.maximum(dist, 1e-9)[:, :, None],
                            (q / np.maximum(nq, 1e-9)[:, None])[:, None, :]], axis=1)
        opposite = np.einsum("qkd,qjd->qkj", U, U) < 0.0
        width = np.where(opposite, D[:, :, None] + D[:, None, :], np.inf).reshape(m, -1).min(1)
        out[k] = float(np.mean(width < 4.0 * r0 + SLACK))
    return out


def rule_cost(rule: str, obstacles: np.ndarray, params: ArenaParams) -> EdgeCost | None:
    """The roadmap's edge cost of a rule (module docstring)."""
    if rule == "stack":
        return None
    name, _, val = rule.partition(":")
    try:
        lam = float(val)
    except ValueError:
        lam = math.nan
    if name not in ("lane_cost", "roundabout") or not (math.isfinite(lam) and lam >= 0):
        raise SystemExit(f"--rules: {rule!r} is not stack, lane_cost:LAM or roundabout:LAM "
                         "with LAM a number >= 0")
    if name == "lane_cost":
        return lambda a, b: np.linalg.norm(b - a, axis=1) * (
            1.0 + lam * lane_fraction(a, b, obstacles, params))

    def cost(a, b):  # noqa: ANN001, ANN202 - the roundabout
        d = b - a
        L = np.linalg.norm(d, axis=1)
        mid = 0.5 * (a + b)
        t = (mid[:, 0] * d[:, 1] - mid[:, 1] * d[:, 0]) / np.maximum(
            np.linalg.norm(mid, axis=1) * L, 1e-9)
        return L * (1.0 + lam * np.maximum(0.0, -t))

    return cost


def one(scene: str, n: int, seed: int, policy: str, rule: str, margin: float) -> tuple:
    sc = scene_trials(scene, 1, seed=seed, n_agents=n)[0]
    params = replace(sc.default_params(), barrier_margin=margin)
    nom = PathNominal(params, edge_cost=rule_cost(rule, sc.obstacles, params))
    r = run_trial(policy, sc, params=params, nominal=nom, record=False,
                  deadlock_resolution=True)
    return bool(r.converged), float(r.h_min), float(r.h_obs_min)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scene", default="obstacles_dense")
    ap.add_argument("--n-agents", type=int, default=8)
    ap.add_argument("--seeds", default="100-119")
    ap.add_argument("--policies", default="centralized,pcca")
    ap.add_argument("--rules", default="stack,lane_cost:1,lane_cost:3,roundabout:3,roundabout:10")
    ap.add_argument("--barrier-margin", type=float, default=0.2)
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args(argv)
    seeds = seeds_of(args.seeds)
    if any(not 100 <= s <= 199 for s in seeds):
        ap.error("--seeds: tuning seeds only (100-199); seed 0 is the evaluation's")
    rules = [r.strip() for r in args.rules.split(",") if r.strip()]
    policies = [p.strip() for p in args.policies.split(",") if p.strip()]
    for rule in rules:
        rule_cost(rule, np.zeros((0, 3)), ArenaParams())  # unknown rules fail before any work
    print(f"{args.scene} N={args.n_agents} seeds {args.seeds}, m = {args.barrier_margin}: "
          "converged, h_min, h_obs_min")
    for rule in rules:
        for pol in policies:
            t0 = time.time()
            res = Parallel(n_jobs=args.jobs)(
                delayed(one)(args.scene, args.n_agents, s, pol, rule, args.barrier_margin)
                for s in seeds)
            conv = sum(c for c, _, _ in res)
            print(f"  {rule:>14} {pol:>12}: {conv}/{len(res)}, "
                  f"{min(h for _, h, _ in res):.3f}, {min(h for _, _, h in res):.3f} "
                  f"({time.time() - t0:.0f} s)", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
