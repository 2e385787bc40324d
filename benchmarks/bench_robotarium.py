"""The project's Central step against a Robotarium-style barrier certificate, in one run.

The Robotarium's ``si_barrier_cert`` (create_single_integrator_barrier_certificate) is one
centralized QP over every agent's velocity, solved with cvxopt at each step:

    min |u - u_hat|^2   s.t.   -2 (x_i - x_j)'(u_i - u_j) <= gamma h_ij^3   for all i < j,
    h_ij = |x_i - x_j|^2 - d^2,   H = 2 I,   cvxopt options reltol = feastol = 1e-2,
    maxiters = 50 (the Robotarium's settings).

This script rebuilds that QP (same sizes: 2N variables, N(N-1)/2 rows; positions scaled to the
Robotarium's 1.5 m arena so that gamma h^3 is as conditioned as there) on the states of real
closed-loop Central trials (scaled arena, LQR nominal; the states come from
``run_trial(..., on_step=...)``) and times, on the very same states:

* ``cvxopt``: the Robotarium certificate (it solves a QP every step; cvxopt matrices built
  from numpy inside the timing, as ``si_barrier_cert`` does);
* ``clarabel``: the same certificate QP through qpsolvers + Clarabel (sparse matrices);
* ``ours``: the project's whole Central step (eq. rQPc, daqp; no QP when the nominal is safe);
* ``ours_qp``: the same, only the steps at which Central solved a QP.

Medians (ms) and the ratios cvxopt / ours, cvxopt / ours_qp, clarabel / ours are printed.
Needs the ``bench`` extra (``pip install -e .[bench]``: cvxopt).

    python benchmarks/bench_robotarium.py [--n-agents 5 20 50] [--steps 200]
"""

from __future__ import annotations

import argparse
import statistics
import time

import cvxopt
import numpy as np
import qpsolvers
import scipy.sparse
from cvxopt import solvers
from threadpoolctl import threadpool_limits

from cbf_marl.montecarlo import StepInfo, run_trial
from cbf_marl.params import scaled_params
from cbf_marl.policies import make_policy
from cbf_marl.policies.base import NOMINAL, PublicState
from cbf_marl.scenarios import sample_trials

solvers.options.update({"show_progress": False, "reltol": 1e-2, "feastol": 1e-2, "maxiters": 50})


def certificate_qp(p: np.ndarray, u_hat: np.ndarray, d: float, gamma: float):
    """H, f, G, h of the Robotarium certificate (G u <= h) at positions p for inputs u_hat."""
    n = p.shape[0]
    iu, ju = np.triu_indices(n, 1)
    err = p[iu] - p[ju]
    hij = np.einsum("pk,pk->p", err, err) - d * d
    G = np.zeros((iu.size, 2 * n))
    rows = np.arange(iu.size)
    for k in range(2):
        G[rows, 2 * iu + k] = -2.0 * err[:, k]
        G[rows, 2 * ju + k] = 2.0 * err[:, k]
    return 2.0 * np.eye(2 * n), -2.0 * u_hat.ravel(), G, gamma * hij**3


def collect(n: int, steps: int, seed: int = 0):
    """(state, u0, QP solved) of the first ``steps`` Central steps of seed's trials."""
    params = scaled_params(n)
    out: list[tuple[PublicState, np.ndarray, bool]] = []

    def keep(info: StepInfo) -> None:
        s = info.state
        out.append((PublicState(s.p.copy(), s.v.copy(), s.a_prev.copy(), s.step),
                    info.u_nominal.copy(), bool(info.result.status.max() > NOMINAL)))

    trial = 0
    while len(out) < steps:
        (sc,) = sample_trials(1, seed + 1000 * trial, params, n)
        run_trial("centralized", sc, params, record=False, max_steps=steps - len(out),
                  on_step=keep)
        trial += 1
    return params, out[:steps]


def _time(fn, *args) -> float:
    t0 = time.perf_counter()
    fn(*args)
    return time.perf_counter() - t0


def _clarabel(H, f, G, h) -> None:  # noqa: ANN001
    qpsolvers.solve_qp(H, f, G, h, solver="clarabel")


def bench(n: int, steps: int) -> dict[str, float]:
    params, states = collect(n, steps)
    # the Robotarium's scale: our arena shrunk to its 1.5 m, so h_ij^3 is as well conditioned as
    # on the testbed (gamma = 100, its default barrier gain); the QP's structure is unchanged
    scale = 1.5 / params.arena_radius
    d, gamma = 2.0 * params.agent_radius * scale, 100.0
    filt = make_policy("centralized", params)
    filt.reset(n)
    t: dict[str, list[float]] = {"cvxopt": [], "clarabel": [], "ours": [], "ours_qp": []}
    for state, u0, solved in states:
        H, f, G, h = certificate_qp(scale * state.p, scale * u0, d, gamma)
        t["cvxopt"].append(_time(solvers.qp, *(cvxopt.matrix(x) for x in (H, f, G, h))))
        Hs, Gs = scipy.sparse.csc_matrix(H), scipy.sparse.csc_matrix(G)
        t["clarabel"].append(_time(_clarabel, Hs, f, Gs, h))
        dt = _time(filt, state, u0)
        t["ours"].append(dt)
        if solved:
            t["ours_qp"].append(dt)
    med = {k: statistics.median(v) if v else float("nan") for k, v in t.items()}
    med["qp_steps"] = len(t["ours_qp"])
    return med


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-agents", type=int, nargs="+", default=[5, 20, 50])
    ap.add_argument("--steps", type=int, default=200, help="states timed per N")
    args = ap.parse_args()
    print(f"{'N':>4} {'cvxopt':>9} {'clarabel':>9} {'ours':>9} {'ours_qp':>9}  "
          "cvxopt/ours  cvxopt/ours_qp  clarabel/ours  (medians in ms; QP steps)")
    for n in args.n_agents:
        with threadpool_limits(limits=1):  # every solver on one BLAS thread, like run_trial
            m = bench(n, args.steps)
        ms = {k: 1e3 * v for k, v in m.items() if k != "qp_steps"}
        print(f"{n:>4} {ms['cvxopt']:>9.3f} {ms['clarabel']:>9.3f} {ms['ours']:>9.3f} "
              f"{ms['ours_qp']:>9.3f}  {m['cvxopt'] / m['ours']:>11.1f}x "
              f"{m['cvxopt'] / m['ours_qp']:>14.1f}x {m['clarabel'] / m['ours']:>13.1f}x  "
              f"({m['qp_steps']} of {args.steps})", flush=True)


if __name__ == "__main__":
    main()
