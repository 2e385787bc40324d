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
from cbf_marl.policies.batch_base import BatchFilter, BatchStep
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
from cbf_marl.qp import solve_stack


class BatchHostOnly(BatchFilter):
    """DF (eq. rQPd) and DR (eq. rQPr): one two-variable QP (+ wall slack) per host."""

    def __init__(self, filt: DecentralizedFollower, n_agents: int) -> None:
        super().__init__(filt, n_agents)
        rows = filt._rows
        assert rows is not None
        self.K, self.sign, self.gamma = rows.K, rows.sign, rows.gamma
        self.H = np.diag([1.0, 1.0, self.params.wall_weight])

    def step(self, p, v, a_prev, u_nom, k, X, xx):  # noqa: ANN001, ANN201
        B, n = self.batch, self.n
        self._terms(p, v, X, xx)
        m = self.K.shape[1]
        A = np.empty((B, n, n, 2))
        lb = np.empty((B, n, n))
        A[:, :, :m] = self.b[:, self.K] * self.sign
        lb[:, :, :m] = -self.gamma * self.a[:, self.K]
        A[:, :, -1] = self.bw
        lb[:, :, -1] = -self.aw
        # HostOnlyAgent.act's test (A2 @ u_0i - lb).min() >= 0 for every host
        exact = (np.matmul(A, u_nom[..., None])[..., 0] - lb).min(axis=2) >= 0.0
        u = u_nom.copy()
        status = np.zeros((B, n), np.int8)
        infeasible = np.zeros((B, n), bool)
        slack = np.zeros((B, n))
        viol = np.zeros((B, n))
        t, i = np.nonzero(~exact)
        if t.size:  # the filter's screen (certain_nominal) would not ask these either
            A_ti, u_ti = A[t, i], u_nom[t, i]
            asked = ~_rows_hold(A_ti, lb[t, i], u_ti[:, None, :])
            t, i, A_ti, u_ti = t[asked], i[asked], A_ti[asked], u_ti[asked]
        if t.size:
            Aq = np.zeros((t.size, n, 3))
            Aq[:, :, :2] = A_ti
            Aq[:, -1, 2] = 1.0
            f = np.zeros((t.size, 3))
            f[:, :2] = -u_ti
            found, X = solve_stack(self.H, f, Aq, lb[t, i], self.filt.solver)
            tf, i_f = t[found], i[found]
            u[tf, i_f] = X[found, :2]
            status[tf, i_f] = QP
            slack[tf, i_f] = np.maximum(X[found, 2], 0.0)  # max(float(x[2]), 0.0)
            for q in np.flatnonzero(~found):  # the host's own fallback on the same arrays
                tq, iq = t[q], i[q]
                agent = self.filt.agents[iq]
                assert isinstance(agent, HostOnlyAgent)
                agent.A[:, :2] = Aq[q, :, :2]
                agent.f[:2] = f[q, :2]
                ui, st, inf, vi, sl = agent.infeasible(lb[tq, iq].copy(), v[tq, iq].copy())
                u[tq, iq], status[tq, iq], infeasible[tq, iq], slack[tq, iq] = ui, st, inf, sl
                viol[tq, iq] = vi
        return BatchStep(u, status, infeasible, slack, viol)


#: largest N batched: DF/DR's rows are (B, N, N, 2) arrays (16 MB per trial at N = 1000), and
#: the joint filters are batched only at the dense size anyway (N <= 10)
BATCH_MAX_AGENTS = 32


def batch_filter(filt: SafetyFilter, n_agents: int) -> BatchFilter | None:
    """The batched form of ``filt`` for trials of ``n_agents``, or None when it has no exact
    batched form (module docstring; the caller then runs the per-trial loop)."""
    if not 2 <= n_agents <= BATCH_MAX_AGENTS or filt.local or filt.deadlock is not None:
        return None
    if getattr(filt, "sensing", None) is not None:
        return None
    cls = type(filt)
    if cls is Centralized and isinstance(filt, Centralized):
        filt.reset(n_agents)
        return BatchCentralized(filt, n_agents) if filt.qp.L.dense else None
    if cls in (DecentralizedFollower, DecentralizedReciprocal):
        assert isinstance(filt, DecentralizedFollower)
        return BatchHostOnly(filt, n_agents)
    if not isinstance(filt, (CCS2, PCCA)) or not filt.others_wall:
        return None
    filt.reset(n_agents)
    layout = filt._shared_layout if filt.agents else None
    if layout is None or not layout.dense:
        return None
    if cls is CCS2 and isinstance(filt, CCS2):
        return BatchCCS2(filt, n_agents)
    if cls in (PCCA, PCCALowPass) and isinstance(filt, PCCA) and filt.accel_source == "measured":
        return BatchPCCA(filt, n_agents)
    return None


__all__ = ["NOMINAL", "NO_OBSTACLES", "BatchFilter", "BatchStep", "batch_filter"]
