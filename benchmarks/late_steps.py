"""Where a large-N trial's late steps spend their CPU time (docs/scale.md, "Late steps").

    python benchmarks/late_steps.py --policy centralized --n-agents 500 --steps 700

One closed-loop trial (paper density, seed 0, the recommended large-N configuration: sensing
radius 10 m and ``lqr_max_speed=6`` unless given), process CPU time per control step in
windows of ``--window`` steps. For joint-QP policies (Centralized) every block solve is
counted: dense DAQP calls by size, sparse (Clarabel + polish) calls by status, and the dense
DAQP calls that follow a sparse solve that was neither optimal nor infeasible (the fallback of
``rows._solve_blocks``). Last, the running h_min of ``run_trial`` on every ``--every``-th
sample of the trajectory: all pairs (``barriers.pair_h``) against the k-d tree
(``neighbors.min_pair_h_below``) on the same samples, the same floats checked. With
``--failed-blocks K`` the first K such failed sparse blocks are solved again: cold dense DAQP
(what the fallback does), DAQP warm-started from Clarabel's active rows, and Clarabel's own
answer compared with DAQP's.
"""

from __future__ import annotations

import argparse
import collections
import time
from dataclasses import replace

import clarabel
import numpy as np
import scipy.sparse as sp

import cbf_marl.policies.rows as rows
import cbf_marl.qp as qp
from cbf_marl.barriers import pair_h
from cbf_marl.montecarlo.trial import StepInfo, run_trial
from cbf_marl.neighbors import min_pair_h_below
from cbf_marl.params import ArenaParams, scaled_params
from cbf_marl.scenarios import sample_trials

#: (kind, n variables, seconds, status) per solver call
CALLS: list[tuple[str, int, float, str]] = []
#: (diag H, f, A, lb) of the first sparse blocks that were neither optimal nor infeasible
FAILED: list[tuple[np.ndarray, np.ndarray, sp.csr_matrix, np.ndarray]] = []
KEEP = [0]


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
        if sol.status not in ("optimal", "infeasible") and len(FAILED) < KEEP[0]:
            FAILED.append((hdiag, f, sp.csr_matrix(A), lb))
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


def _failed_report() -> None:
    """Each kept block: dense DAQP cold (the fallback), DAQP warm-started from Clarabel's
    active rows, and Clarabel's own answer against the cold one."""
    for hdiag, f, A, lb in FAILED:
        Ad, H, scale = A.toarray(), np.diag(hdiag), 1.0 + np.abs(lb)
        t = time.process_time()
        cold = qp._solve_daqp(H, f, Ad, lb)
        t_cold = time.process_time() - t
        s = clarabel.DefaultSolver(
            sp.diags(hdiag, format="csc"), f, sp.csc_matrix(-A), -lb,
            [clarabel.NonnegativeConeT(lb.size)], qp._clarabel_settings(),
        )
        r = s.solve()
        x, y = np.asarray(r.x), np.asarray(r.z)
        guess = y > A @ x - lb
        t = time.process_time()
        xw, _ = qp.solve_daqp_warm(H, f, Ad, lb, np.where(guess, 3, 0).astype(np.int32))
        t_warm = time.process_time() - t
        if cold.x is None:
            print(f"  block {A.shape}: cold DAQP {cold.status}")
            continue
        act = Ad @ cold.x - lb <= 1e-9 * scale
        warm = "failed" if xw is None else f"{np.abs(xw - cold.x).max():.1e} from cold"
        print(
            f"  block {A.shape[0]} rows x {A.shape[1]} variables, {int(act.sum())} active at "
            f"the optimum: Clarabel {r.status} ({r.iterations} it.), its guess misses "
            f"{int((act ^ guess).sum())} rows, |x - x_cold| {np.abs(x - cold.x).max():.1e}, "
            f"worst row {((A @ x - lb) / scale).min():.1e} (cold DAQP's "
            f"{((Ad @ cold.x - lb) / scale).min():.1e}); cold DAQP {t_cold * 1e3:.0f} ms "
            f"({cold.iterations} it.), warm-started {t_warm * 1e3:.0f} ms ({warm})"
        )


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
    ap.add_argument("--failed-blocks", type=int, default=0,
                    help="analyse the first K sparse blocks Clarabel neither solved nor refuted")
    a = ap.parse_args()
    KEEP[0] = a.failed_blocks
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
    if FAILED:
        _failed_report()
    _h_min_report(res.trajectory()[0], params.true_r_sq, a.every)


if __name__ == "__main__":
    main()
