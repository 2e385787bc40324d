"""Per-step cost of the path nominal against the LQR's, in the same run (issue 21).

    python benchmarks/path_nominal.py [--scene obstacles] [--n-agents 8] [--repeat 5]

1. Replays the states of one recorded trial (PCCA with the path nominal on trial 0 of the scene,
   seed 0) through ``LQR`` and ``PathNominal`` and prints the best-of-``repeat`` time per call
   of each and their ratio (the target: <= 2x), with and without the replans of agents pushed
   off their paths; once with the compiled loops of :mod:`cbf_marl.policies.path_kernels`
   (numba) and once with their numpy versions (what runs without numba). The path nominal's
   planning (its roadmap and every agent's first plan, once per trial) is timed separately.
2. The closed loop: time per sample of the whole trial (nominal + PCCA filter) with either
   nominal on the same scene, and the ratio.
3. One plan of an agent whose straight path is blocked: the compiled search (numba), the
   numpy one (scipy.sparse.csgraph.dijkstra on the same CSR graph) and networkx's
   ``dijkstra_path`` on the same roadmap (when networkx is installed).

Every time is this process's CPU time (``time.process_time``), best of ``repeat``.
"""

from __future__ import annotations

import argparse
import os
import time
import timeit

import numpy as np

import cbf_marl.policies.nominal as nominal_mod
from cbf_marl.montecarlo import run_trial
from cbf_marl.policies import path as path_mod
from cbf_marl.policies.nominal import LQR, PathNominal, reset_nominal
from cbf_marl.policies.path_kernels import NUMPY_KERNELS, compiled_kernels
from cbf_marl.scenes import scene_trials

#: CPU time of this process: on the shared, loaded machine a wall clock also counts the time
#: the process waits for a core, which a long replay always does and a short one may not
CLOCK = time.process_time


def use_kernels(kern) -> None:  # noqa: ANN001
    """Make PathNominal and Roadmap use ``kern`` (compiled or numpy) from now on."""
    nominal_mod.kernels = path_mod.kernels = lambda: kern  # type: ignore[assignment]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="obstacles")
    ap.add_argument("--n-agents", type=int, default=8)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    print(f"load: {os.getloadavg()[0]:.2f} (1 min)")
    sc = scene_trials(args.scene, 1, 0, n_agents=args.n_agents)[0]
    params = sc.default_params()
    rec = run_trial("pcca", sc, nominal="path", record=True)
    p, v, u = rec.trajectory()
    states = list(zip(p[:-1], v[:-1], u, strict=True))
    print(f"{args.scene} N = {args.n_agents}, {len(sc.obstacles)} obstacles, "
          f"{len(states)} samples (trial 0 under PCCA + path)")

    lqr = LQR(params)

    def replay(nom):  # noqa: ANN001
        def run() -> None:
            for s in states[1:]:
                nom(*s)
        return run

    reset_nominal(lqr, sc.goals, sc.obstacles)
    t_lqr = min(timeit.repeat(replay(lqr), number=1, repeat=args.repeat, timer=CLOCK))
    k = len(states) - 1
    compiled = compiled_kernels()
    variants = [("numba", compiled)] if compiled is not None else []
    variants.append(("numpy", NUMPY_KERNELS))
    print(f"per call: LQR {1e6 * t_lqr / k:.1f} us")
    for label, kern in variants:
        use_kernels(kern)
        t_plan, t_path, t_track = np.inf, np.inf, np.inf
        for _ in range(args.repeat):
            nom = PathNominal(params)
            t0 = CLOCK()
            reset_nominal(nom, sc.goals, sc.obstacles)
            nom(*states[0])  # the roadmap and every agent's first plan
            t1 = CLOCK()
            replan = [0.0]
            plan = nom._plan

            def timed(i, p_i, plan=plan, replan=replan):  # noqa: ANN001, ANN202
                t = CLOCK()
                plan(i, p_i)
                replan[0] += CLOCK() - t

            nom._plan = timed  # type: ignore[method-assign]
            replay(nom)()
            t2 = CLOCK()
            t_plan, t_path = min(t_plan, t1 - t0), min(t_path, t2 - t1)
            t_track = min(t_track, t2 - t1 - replan[0])
            path = nom
        print(f"  path ({label} loops) {1e6 * t_path / k:.1f} us with its {path.n_replans} "
              f"replans (pushed off its path), ratio {t_path / t_lqr:.2f}x; tracking only "
              f"{1e6 * t_track / k:.1f} us, ratio {t_track / t_lqr:.2f}x (planning once per "
              f"trial: {1e3 * t_plan:.1f} ms)")
    use_kernels(compiled or NUMPY_KERNELS)

    walls = {}
    for nom in ("lqr", "path"):
        best = np.inf
        for _ in range(max(1, args.repeat // 2)):
            t0 = CLOCK()
            res = run_trial("pcca", sc, nominal=nom, record=False, max_steps=len(states))
            best = min(best, (CLOCK() - t0) / max(res.steps, 1))
        walls[nom] = best
    print(f"closed loop per sample (PCCA + nominal): LQR {1e3 * walls['lqr']:.2f} ms, path "
          f"{1e3 * walls['path']:.2f} ms, ratio {walls['path'] / walls['lqr']:.2f}x")

    assert path.roadmap is not None
    rm = path.roadmap
    blocked = [i for i in range(sc.n_agents)
               if not rm.clear(sc.starts[i][None], sc.goals[i][None])[0]]
    if not blocked:
        print("one plan: every straight path of trial 0 is clear")
        return
    start, goal = sc.starts[blocked[0]], sc.goals[blocked[0]]
    t_plans = {}
    for label, kern in variants:
        use_kernels(kern)
        t_plans[label] = min(timeit.repeat(lambda: rm.plan(start, goal), number=20,
                                           repeat=args.repeat, timer=CLOCK)) / 20
    use_kernels(compiled or NUMPY_KERNELS)
    line = ", ".join(f"{label} {1e3 * t:.3f} ms" for label, t in t_plans.items())
    t_sp = t_plans["numpy"]
    try:
        import networkx as nx
    except ImportError:
        print(f"one plan: {line} (networkx not installed)")
        return
    V = len(rm.nodes)
    rows, cols, w = rm._edges

    def nx_plan() -> list[int]:
        g = nx.DiGraph()
        g.add_weighted_edges_from(zip(rows.tolist(), cols.tolist(), w.tolist(), strict=True))
        s_ok = np.flatnonzero(rm.clear(np.broadcast_to(start, (V, 2)), rm.nodes))
        g_ok = np.flatnonzero(rm.clear(rm.nodes, np.broadcast_to(goal, (V, 2))))
        g.add_weighted_edges_from((V, int(k), float(np.linalg.norm(rm.nodes[k] - start)))
                                  for k in s_ok)
        g.add_weighted_edges_from((int(k), V + 1, float(np.linalg.norm(rm.nodes[k] - goal)))
                                  for k in g_ok)
        return nx.dijkstra_path(g, V, V + 1)

    t_nx = min(timeit.repeat(nx_plan, number=20, repeat=args.repeat, timer=CLOCK)) / 20
    print(f"one plan ({V} roadmap nodes, agent {blocked[0]}): {line} (numpy: scipy.sparse."
          f"csgraph), networkx {1e3 * t_nx:.3f} ms ({t_nx / t_sp:.1f}x the numpy one's)")


if __name__ == "__main__":
    main()
