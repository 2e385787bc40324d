"""Lock-step batched filter steps: one policy's filter for B trials at once, bit for bit.

:func:`batch_filter` turns a configured filter (Centralized, DF, DR, CCS2, PCCA, PCCA_0.2 at
the paper's settings) into a :class:`BatchFilter` that maps the states of B trials (arrays of
shape (B, N, 2)) and their nominal controls to the controls, status codes, infeasibility flags
and wall slacks the per-trial filter would return, **the same floats**:

* constraint terms, screens and filter memory (PCCA's w_hat_j and u*_ij) are the per-trial
  elementwise operations with a leading batch axis (identical floats);
* the matrix-vector products of the screens and QP bounds (``Au @ z`` in
  :class:`~cbf_marl.policies.joint.JointQP`, ``A2 @ u0`` of a DF/DR host) are stacked
  ``np.matmul`` calls over the same memory layout, which run the same BLAS gemv per item;
* a QP is built and solved only where the exact "nominal already feasible" test fails, with the
  per-trial filter's very arrays (H, f, A, lb), by the same backend;
* anything else (an infeasible QP: least-infeasible point, braking) is handed to the per-trial
  filter's own code on that item's terms.

The common part is :mod:`~cbf_marl.policies.batch_base`, Centralized/CCS2/PCCA are in
:mod:`~cbf_marl.policies.batch_joint`, DF/DR (:class:`BatchHostOnly`) and the factory here.

``tests/test_batch.py`` checks whole trials against :func:`cbf_marl.montecarlo.run_trial`.
Not batched (``batch_filter`` returns None, callers use the per-trial loop): sensing noise, a
finite sensing radius, deadlock resolution, static obstacles (handled by the caller), CCS2/PCCA
without the others' wall rows, PCCA's ``accel_source="velocity_diff"``, joint QPs too large
for the dense layout (more than ``JointQP.WORKING_SET_MIN_ROWS`` rows), fewer than 2 or more
than ``BATCH_MAX_AGENTS`` agents.
"""

from __future__ import annotations

import numpy as np

from cbf_marl.barriers import NO_OBSTACLES
from cbf_marl.policies.base import NOMINAL, QP, SafetyFilter
from cbf_marl.policies.batch_base import BatchFilter, BatchStep, FloatArray, IntArray, row_min
from cbf_marl.policies.batch_joint import BatchCCS2, BatchCentralized, BatchPCCA
from cbf_marl.policies.ccs2 import CCS2
from cbf_marl.policies.centralized import Centralized
from cbf_marl.policies.decentralized import (
    DecentralizedFollower,
    DecentralizedReciprocal,
    HostOnlyAgent,
    _rows_hold,
)
from cbf_marl.policies.pcca import PCCA, PCCALowPass
from cbf_marl.qp_batch import check_batch_solver


class BatchHostOnly(BatchFilter):
    """DF (eq. rQPd) and DR (eq. rQPr): one two-variable QP (+ wall slack) per host."""

    def __init__(self, filt: DecentralizedFollower, n_agents: int, batch_solver: str = "loop"):
        super().__init__(filt, n_agents, batch_solver)
        rows = filt._rows
        assert rows is not None
        self.K, self.sign, self.gamma = rows.K, rows.sign, rows.gamma
        self.H = np.diag([1.0, 1.0, self.params.wall_weight])

    def host_rows(self) -> tuple[FloatArray, FloatArray]:
        """Every host's rows (A (B, N, N, 2), lb (B, N, N)) as HostOnlyRows.update builds
        them: the N - 1 pair rows, the wall row last."""
        B, n = self.batch, self.n
        m = self.K.shape[1]
        A = np.empty((B, n, n, 2))
        lb = np.empty((B, n, n))
        A[:, :, :m] = self.b[:, self.K] * self.sign
        lb[:, :, :m] = -self.gamma * self.a[:, self.K]
        A[:, :, -1] = self.bw
        lb[:, :, -1] = -self.aw
        return A, lb

    def screen(self, A: FloatArray, lb: FloatArray, u_nom: FloatArray) -> tuple[IntArray, ...]:
        """The hosts (t, i) whose nominal fails a row: HostOnlyAgent.act's test
        (A2 @ u_0i - lb).min() >= 0, then the filter's screen (certain_nominal)."""
        exact = row_min(np.matmul(A, u_nom[..., None])[..., 0] - lb) >= 0.0
        t, i = np.nonzero(~exact)
        if t.size:  # the filter's screen (certain_nominal) would not ask these either
            asked = ~_rows_hold(A[t, i], lb[t, i], u_nom[t, i][:, None, :])
            t, i = t[asked], i[asked]
        return t, i

    def host_qps(
        self, A: FloatArray, lb: FloatArray, u_nom: FloatArray, t: IntArray, i: IntArray
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The QPs (A (K, N, 3), f (K, 3), lb (K, N)) of hosts (t, i), HostOnlyAgent.act's
        arrays: the rows with the wall slack's column, f = (-u_0i, 0)."""
        Aq = np.zeros((t.size, self.n, 3))
        Aq[:, :, :2] = A[t, i]
        Aq[:, -1, 2] = 1.0
        f = np.zeros((t.size, 3))
        f[:, :2] = -u_nom[t, i]
        return Aq, f, lb[t, i]

    def step(self, p, v, a_prev, u_nom, k, X, xx):  # noqa: ANN001, ANN201
        B, n = self.batch, self.n
        self._terms(p, v, X, xx)
        A, lb = self.host_rows()
        t, i = self.screen(A, lb, u_nom)
        u = u_nom.copy()
        status = np.zeros((B, n), np.int8)
        infeasible = np.zeros((B, n), bool)
        slack = np.zeros((B, n))
        viol = np.zeros((B, n))
        if t.size:
            Aq, f, lb_ti = self.host_qps(A, lb, u_nom, t, i)
            found, X = self.solve_qps(self.H, f, Aq, lb_ti)
            tf, i_f = t[found], i[found]
            u[tf, i_f] = X[found, :2]
            status[tf, i_f] = QP
            slack[tf, i_f] = np.maximum(X[found, 2], 0.0)  # max(float(x[2]), 0.0)
            for q in np.flatnonzero(~found):
                tq, iq = t[q], i[q]
                ui, st, inf, vi, sl = self.fallback(Aq[q], f[q], lb_ti[q], v[tq, iq], iq)
                u[tq, iq], status[tq, iq], infeasible[tq, iq], slack[tq, iq] = ui, st, inf, sl
                viol[tq, iq] = vi
        return BatchStep(u, status, infeasible, slack, viol)

    def fallback(
        self, Aq: FloatArray, f: FloatArray, lb: FloatArray, v_i: FloatArray, i: int
    ) -> tuple[FloatArray, int, bool, float, float]:
        """Host i's own fallback (HostOnlyAgent.infeasible) on the same arrays: (u_i, status,
        infeasible, violation, wall slack)."""
        filt = self.filt
        assert isinstance(filt, DecentralizedFollower)
        agent = filt.agents[i]
        assert isinstance(agent, HostOnlyAgent)
        agent.A[:, :2] = Aq[:, :2]
        agent.f[:2] = f[:2]
        return agent.infeasible(lb.copy(), v_i.copy())


#: largest N batched: DF/DR's rows are (B, N, N, 2) arrays (16 MB per trial at N = 1000), and
#: the joint filters are batched only at the dense size anyway (N <= 10)
BATCH_MAX_AGENTS = 32


def batch_filter(
    filt: SafetyFilter, n_agents: int, batch_solver: str = "loop"
) -> BatchFilter | None:
    """The batched form of ``filt`` for trials of ``n_agents``, or None when it has no exact
    batched form (module docstring; the caller then runs the per-trial loop).

    ``batch_solver``: ``"loop"`` (the filter's solver on every QP: the per-trial floats) or
    ``"pdas"`` (all QPs of a sample at once, :mod:`cbf_marl.qp_batch`: the same optimum to
    solver tolerance), see :class:`~cbf_marl.policies.batch_base.BatchFilter`."""
    check_batch_solver(batch_solver)
    if not 2 <= n_agents <= BATCH_MAX_AGENTS or filt.local or filt.deadlock is not None:
        return None
    if getattr(filt, "sensing", None) is not None:
        return None
    cls = type(filt)
    if cls is Centralized and isinstance(filt, Centralized):
        filt.reset(n_agents)
        return BatchCentralized(filt, n_agents, batch_solver) if filt.qp.L.dense else None
    if cls in (DecentralizedFollower, DecentralizedReciprocal):
        assert isinstance(filt, DecentralizedFollower)
        return BatchHostOnly(filt, n_agents, batch_solver)
    if not isinstance(filt, (CCS2, PCCA)) or not filt.others_wall:
        return None
    filt.reset(n_agents)
    layout = filt._shared_layout if filt.agents else None
    if layout is None or not layout.dense:
        return None
    if cls is CCS2 and isinstance(filt, CCS2):
        return BatchCCS2(filt, n_agents, batch_solver)
    if cls in (PCCA, PCCALowPass) and isinstance(filt, PCCA) and filt.accel_source == "measured":
        return BatchPCCA(filt, n_agents, batch_solver)
    return None


__all__ = ["NOMINAL", "NO_OBSTACLES", "BatchFilter", "BatchStep", "batch_filter"]
