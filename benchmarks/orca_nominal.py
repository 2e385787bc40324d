"""Per-step cost of the ORCA nominal (RVO2) against the LQR's, in the same run (issue 21).

    python benchmarks/orca_nominal.py [--scene obstacles] [--n-agents 8 --n-agents 100] [--repeat 5]

1. Per call: replays the states of one recorded trial (ORCA alone, policy ``none``, on trial 0
   of the scene, seed 0; or the paper's trial 0 of seed 0 without ``--scene``) through ``LQR``
   and ``ORCANominal`` and prints the best-of-``repeat`` time per call of each and their ratio.
   The ORCA call is split into RVO2's ``doStep`` alone and the Python around it (setting every
   agent's position, velocity and preferred velocity, reading the velocities back).
2. The closed loop: wall time per sample of the whole trial (nominal + PCCA filter) with either
   nominal on the same trial, and the ratio.
"""

from __future__ import annotations

import argparse
import os
import time
import timeit

import numpy as np

from cbf_marl.montecarlo import run_trial
from cbf_marl.params import ArenaParams, scaled_params
from cbf_marl.policies.nominal import LQR, reset_nominal
from cbf_marl.policies.orca import ORCANominal
from cbf_marl.scenarios import sample_trials
from cbf_marl.scenes import scene_trials


def bench(scene: str | None, n: int, repeat: int) -> None:
    if scene is None:
        params = scaled_params(n)
        sc = sample_trials(1, 0, params, n)[0]
        what = f"paper's trials N = {n}"
    else:
        sc = scene_trials(scene, 1, 0, n_agents=n)[0]
        params = sc.default_params()
        what = f"{scene} N = {n}, {len(sc.obstacles)} obstacles"
    params = params if isinstance(params, ArenaParams) else ArenaParams()
    rec = run_trial("none", sc, params, nominal="orca", record=True, max_steps=400)
    p, v, u = rec.trajectory()
    states = list(zip(p[:-1], v[:-1], u, strict=True))
    m = len(states)

    def replay(nom):  # noqa: ANN001
        def run() -> None:
            for s in states:
                nom(*s)
        return run

    lqr = LQR(params)
    reset_nominal(lqr, sc.goals, sc.obstacles)
    orca = ORCANominal(params)
    reset_nominal(orca, sc.goals, sc.obstacles)
    t_lqr = min(timeit.repeat(replay(lqr), number=1, repeat=repeat)) / m
    t_orca = min(timeit.repeat(replay(orca), number=1, repeat=repeat)) / m
    sim = orca._sim
    t_step = min(timeit.repeat(sim.doStep, number=m, repeat=repeat)) / m
    print(f"{what}, {m} samples (ORCA alone): per call LQR {1e6 * t_lqr:.1f} us, ORCA "
          f"{1e6 * t_orca:.1f} us ({t_orca / t_lqr:.1f}x; RVO2 doStep alone "
          f"{1e6 * t_step:.1f} us)")
    walls = {}
    for nom in ("lqr", "orca"):
        best = np.inf
        for _ in range(max(1, repeat // 2)):
            t0 = time.perf_counter()
            res = run_trial("pcca", sc, params, nominal=nom, record=False, max_steps=m)
            best = min(best, (time.perf_counter() - t0) / max(res.steps, 1))
        walls[nom] = best
    print(f"  closed loop per sample (PCCA + nominal): LQR {1e3 * walls['lqr']:.2f} ms, ORCA "
          f"{1e3 * walls['orca']:.2f} ms, ratio {walls['orca'] / walls['lqr']:.2f}x")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default=None, help="a named scene (default: the paper's trials)")
    ap.add_argument("--n-agents", type=int, action="append", default=None)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    print(f"load: {os.getloadavg()[0]:.2f} (1 min)")
    for n in args.n_agents or [5]:
        bench(args.scene, n, args.repeat)


if __name__ == "__main__":
    main()
