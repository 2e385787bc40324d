"""Per-step cost of the path nominal against the LQR's, in the same run (issue 21).

    python benchmarks/path_nominal.py [--scene obstacles] [--n-agents 8] [--repeat 5]

1. Replays the states of one recorded trial (PCCA with the path nominal on trial 0 of the scene,
   seed 0) through ``LQR`` and ``PathNominal`` and prints the best-of-``repeat`` time per call
   of each and their ratio (the target: <= 2x), with and without the replans of agents pushed
   off their paths. The path nominal's planning (its roadmap and every agent's first plan, once
   per trial) is timed separately.
2. The closed loop: wall time per sample of the whole trial (nominal + PCCA filter) with either
   nominal on the same scene, and the ratio.
3. The graph search of one plan: scipy.sparse.csgraph.dijkstra (used) against networkx's
   ``dijkstra_path`` on the same roadmap (when networkx is installed).
"""

from __future__ import annotations

import argparse
import os
import time
import timeit

import numpy as np

from cbf_marl.montecarlo import run_trial
from cbf_marl.policies.nominal import LQR, PathNominal, reset_nominal
from cbf_marl.scenes import scene_trials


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
    t_lqr = min(timeit.repeat(replay(lqr), number=1, repeat=args.repeat))
    t_plan, t_path, t_track = np.inf, np.inf, np.inf
    for _ in range(args.repeat):
        nom = PathNominal(params)
        t0 = time.perf_counter()
        reset_nominal(nom, sc.goals, sc.obstacles)
        nom(*states[0])  # the roadmap and every agent's first plan
        t1 = time.perf_counter()
        replan = [0.0]
        plan = nom._plan

        def timed(i, p_i, plan=plan, replan=replan):  # noqa: ANN001, ANN202
            t = time.perf_counter()
            plan(i, p_i)
            replan[0] += time.perf_counter() - t

        nom._plan = timed  # type: ignore[method-assign]
        replay(nom)()
        t2 = time.perf_counter()
        t_plan, t_path = min(t_plan, t1 - t0), min(t_path, t2 - t1)
        t_track = min(t_track, t2 - t1 - replan[0])
        path = nom
    k = len(states) - 1
    t_lqr, t_path, t_track = t_lqr / k, t_path / k, t_track / k
    print(f"per call: LQR {1e6 * t_lqr:.1f} us; path {1e6 * t_path:.1f} us with its "
          f"{path.n_replans} replans (pushed off its path), ratio {t_path / t_lqr:.2f}x; "
          f"tracking only {1e6 * t_track:.1f} us, ratio {t_track / t_lqr:.2f}x "
          f"(planning once per trial: {1e3 * t_plan:.1f} ms)")

    walls = {}
    for nom in ("lqr", "path"):
        best = np.inf
        for _ in range(max(1, args.repeat // 2)):
            t0 = time.perf_counter()
            res = run_trial("pcca", sc, nominal=nom, record=False, max_steps=len(states))
            best = min(best, (time.perf_counter() - t0) / max(res.steps, 1))
        walls[nom] = best
    print(f"closed loop per sample (PCCA + nominal): LQR {1e3 * walls['lqr']:.2f} ms, path "
          f"{1e3 * walls['path']:.2f} ms, ratio {walls['path'] / walls['lqr']:.2f}x")

    assert path.roadmap is not None
    rm = path.roadmap
    start, goal = sc.starts[0], sc.goals[0]
    t_sp = min(timeit.repeat(lambda: rm.plan(start, goal), number=20, repeat=args.repeat)) / 20
    try:
        import networkx as nx
    except ImportError:
        print(f"one plan: scipy {1e3 * t_sp:.2f} ms (networkx not installed)")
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

    t_nx = min(timeit.repeat(nx_plan, number=20, repeat=args.repeat)) / 20
    print(f"one plan ({V} roadmap nodes): scipy.sparse.csgraph {1e3 * t_sp:.2f} ms, networkx "
          f"{1e3 * t_nx:.2f} ms ({t_nx / t_sp:.1f}x)")


if __name__ == "__main__":
    main()
