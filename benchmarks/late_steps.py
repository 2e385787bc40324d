"""Where a large-N trial's late steps spend their CPU time (docs/scale.md, "Late steps").

    python benchmarks/late_steps.py --policy centralized --n-agents 500 --steps 700

One closed-loop trial (paper density, seed 0, the recommended large-N configuration: sensing
radius 10 m and ``lqr_max_speed=6`` unless given), process CPU time per control step in
windows of ``--window`` steps. For joint-QP policies (Centralized) every block solve is
counted: dense DAQP calls by size, sparse (Clarabel + polish) calls by status, and the dense
DAQP calls that follow a sparse solve that was neither optimal nor infeasible (the fallback of
``rows._solve_blocks``). Last, the running h_min of ``run_trial`` on every ``--every``-th
sample of the trajectory: all pairs (``barriers.pair_h``) against the k-d tree
(``neighbors.min_pair_h_below``) on the same samples, the same floats checked.
"""

from __future__ import annotations

import argparse
import collections
import time
from dataclasses import replace

import numpy as np

import cbf_marl.policies.rows as rows
import cbf_marl.qp as qp
from cbf_marl.barriers import pair_h
from cbf_marl.montecarlo.trial import StepInfo, run_trial
from cbf_marl.neighbors import min_pair_h_below
from cbf_marl.params import ArenaParams, scaled_params
from cbf_marl.scenarios import sample_trials

#: (kind, n variables, seconds, status) per solver call; the step it belongs to
CALLS: list[tuple[str, int, float, str]] = []


def _instrument() -> None:
    dense, sparse = qp.SOLVERS["daqp"], rows.solve_sparse

    def timed_dense(H, f, A, lb):  # type: ignore[no-untyped-def]
        t = time.process_time()
        sol = dense(H, f, A, lb)
        CALLS.append(("dense", A.shape[1], time.process_time() - t, sol.status))
        return sol

    def timed_sparse(hdiag, f, A, lb):  # type: ignore[no-untyped-def]
        t = time.process_time()
        sol = sparse(hdiag, f, A, lb)
        CALLS.append(("sparse", A.shape[1], time.process_time() - t, sol.status))
        return sol

    qp.SOLVERS["daqp"] = timed_dense  # before make_policy: get_backend reads the registry
    rows.solve_sparse = timed_sparse  # type: ignore[assignment]


def _solver_report() -> None:
    dense = [c for c in CALLS if c[0] == "dense"]
    sparse = [c for c in CALLS if c[0] == "sparse"]
    # a dense call right after a sparse one that failed is its fallback (same block)
    fallback = [
        b for a, b in zip(CALLS, CALLS[1:], strict=False)
        if a[0] == "sparse" and a[3] not in ("optimal", "infeasible") and b[0] == "dense"
    ]
    tot = sum(c[2] for c in CALLS)
    print(f"solver calls: {len(CALLS)}, {tot:.1f} s CPU")
    buckets: dict[int, list[float]] = collections.defaultdict(list)
    for c in dense:
        buckets[min(c[1] // 100 * 100, 800)].append(c[2])
    for b, ts in sorted(buckets.items()):
        print(f"  dense DAQP, {b}-{b + 99} variables: {len(ts)} calls, {sum(ts):.1f} s, "
              f"{np.mean(ts) * 1e3:.2f} ms each")
    st = collections.Counter(c[3] for c in sparse)
    print(f"  sparse: {len(sparse)} calls, {sum(c[2] for c in sparse):.1f} s; statuses {dict(st)}")
    if fallback:
        ft = sum(c[2] for c in fallback)
        print(f"  dense DAQP after a failed sparse solve: {len(fallback)} calls, {ft:.1f} s "
              f"({ft / tot:.0%} of the solver time), {ft / len(fallback) * 1e3:.0f} ms each, "
              f"{np.mean([c[1] for c in fallback]):.0f} variables on average")


def _h_min_report(p: np.ndarray, r_sq: float, every: int) -> None:
    ks = range(1, p.shape[0], every)
    bound = float(pair_h(p[0], r_sq).min())
    t_all = t_tree = 0.0
    for k in ks:
        t = time.process_time()
        h_all = float(pair_h(p[k], r_sq).min())
        t_all += time.process_time() - t
        t = time.process_time()
        h_tree = min_pair_h_below(p[k], r_sq, bound)
        t_tree += time.process_time() - t
        if h_all < bound:
            assert h_tree == h_all, (k, h_tree, h_all)
            bound = h_all
        else:
            assert h_tree >= bound
    n = len(ks)
    print(f"running h_min on {n} samples: all pairs {t_all / n * 1e3:.2f} ms, k-d tree "
          f"{t_tree / n * 1e3:.3f} ms per sample ({t_all / t_tree:.1f}x), the same floats")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--policy", default="centralized")
    ap.add_argument("--n-agents", type=int, default=500)
    ap.add_argument("--steps", type=int, default=700)
    ap.add_argument("--window", type=int, default=100)
    ap.add_argument("--sensing-radius", type=float, default=10.0)
    ap.add_argument("--lqr-max-speed", type=float, default=6.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--every", type=int, default=10, help="h_min timing: every k-th sample")
    a = ap.parse_args()
    _instrument()
    params = scaled_params(a.n_agents, replace(ArenaParams(), lqr_max_speed=a.lqr_max_speed))
    (sc,) = sample_trials(1, seed=a.seed, params=params, n_agents=a.n_agents)
    times: list[float] = []
    last = [time.process_time()]

    def hook(_: StepInfo) -> None:
        t = time.process_time()
        times.append(t - last[0])
        last[0] = t

    t0 = time.process_time()
    res = run_trial(
        a.policy, sc, params, max_steps=a.steps, sensing_radius=a.sensing_radius, on_step=hook
    )
    print(f"{a.policy}, N = {a.n_agents}, radius {a.sensing_radius}, lqr_max_speed "
          f"{a.lqr_max_speed}: {res.steps} steps, {time.process_time() - t0:.1f} s CPU, "
          f"h_min {res.h_min:.4f}")
    ts = np.array(times)
    for s in range(0, ts.size, a.window):
        w = ts[s : s + a.window]
        print(f"  steps {s}-{s + w.size - 1}: median {np.median(w) * 1e3:.1f} ms, mean "
              f"{w.mean() * 1e3:.1f} ms, sum {w.sum():.1f} s")
    if CALLS:
        _solver_report()
    _h_min_report(res.trajectory()[0], params.true_r_sq, a.every)


if __name__ == "__main__":
    main()
