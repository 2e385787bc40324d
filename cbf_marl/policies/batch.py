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

``tests/test_batch.py`` checks whole trials against :func:`cbf_marl.montecarlo.run_trial`.
Not batched (``batch_filter`` returns None, callers use the per-trial loop): sensing noise, a
finite sensing radius, deadlock resolution, static obstacles (handled by the caller), CCS2/PCCA
without the others' wall rows, PCCA's ``accel_source="velocity_diff"``, joint QPs too large
for the dense layout (more than ``JointQP.WORKING_SET_MIN_ROWS`` rows), fewer than 2 or more
than ``BATCH_MAX_AGENTS`` agents.
"""

from __future__ import annotations

import abc
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from cbf_marl.barriers import NO_OBSTACLES, PairTerms, WallTerms, pair_index
from cbf_marl.policies.base import (
    BRAKE,
    NOMINAL,
    QP,
    SafetyFilter,
)
from cbf_marl.policies.ccs2 import CCS2
from cbf_marl.policies.centralized import Centralized
from cbf_marl.policies.decentralized import (
    DecentralizedFollower,
    DecentralizedReciprocal,
    HostOnlyAgent,
    _rows_hold,
)
from cbf_marl.policies.joint import JointLayout, JointQP
from cbf_marl.policies.pcca import PCCA, PCCAAgent, PCCALowPass
from cbf_marl.qp import get_backend, solve_stack

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]


class BatchStep(NamedTuple):
    """What the batched filter returns for B trials (the per-trial FilterResult fields the
    trial loop reads). u (B, N, 2); status (B, N) int8; infeasible (B, N) bool; wall_slack
    (B, N)."""

    u: FloatArray
    status: NDArray[np.int8]
    infeasible: NDArray[np.bool_]
    wall_slack: FloatArray


def batch_terms(
    p: FloatArray,
    v: FloatArray,
    X: FloatArray,
    xx: FloatArray,
    r_sq: float,
    l0: float,
    l1: float,
    wall_radius: float,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """:func:`cbf_marl.barriers.pair_terms` and ``wall_terms`` of B trials, the per-trial
    floats: p, v (B, N, 2); X (B, P, 4) the pairs' (xi_ij, v_ij) and xx (B, P) = |xi_ij|^2 as
    pair_terms computes them. Returns (h, a (B, P), b (B, P, 2), wall h, a (B, N), b (B, N, 2))."""
    xi, vij = X[..., :2], X[..., 2:]
    h = xx - r_sq
    a = np.add.reduce(vij * (2.0 * vij + (2.0 * l1) * xi), axis=2) + l0 * h
    hw = wall_radius * wall_radius - np.add.reduce(p * p, axis=2)
    aw = l0 * hw - np.add.reduce(v * (2.0 * v + (2.0 * l1) * p), axis=2)
    return h, a, 2.0 * xi, hw, aw, -2.0 * p


def pair_differences(p: FloatArray, v: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(X, xx) of :func:`batch_terms`: rows (xi_ij, v_ij) gathered as pair_terms does."""
    iu, ju = pair_index(p.shape[1])
    X = np.concatenate([p, v], axis=2)
    X = X[:, iu] - X[:, ju]
    xi = X[..., :2]
    return X, np.add.reduce(xi * xi, axis=2)


class BatchFilter(abc.ABC):
    """One policy's filter over B trials in lock step (module docstring).

    ``reset(B)`` at the start, ``step(p, v, a_prev, u_nom, k, X, xx)`` each sample (k: the
    sample index, the same for all B; X, xx: :func:`pair_differences` of p, v), ``keep(rows)``
    when trials finish (memory of the kept trials, in that order).
    """

    def __init__(self, filt: SafetyFilter, n_agents: int) -> None:
        self.filt = filt
        self.params = filt.params
        self.n = n_agents
        get_backend(filt.solver)  # fail early on an unknown solver
        filt.reset(n_agents)  # the per-trial objects the exceptional cases are handed to
        self.iu, self.ju = pair_index(n_agents)

    def reset(self, batch: int) -> None:
        self.batch = batch

    def keep(self, rows: IntArray) -> None:
        self.batch = rows.size

    def _terms(self, p: FloatArray, v: FloatArray, X: FloatArray, xx: FloatArray) -> None:
        prm = self.params
        self.h, self.a, self.b, self.hw, self.aw, self.bw = batch_terms(
            p, v, X, xx, prm.r_sq, prm.l0, prm.l1, prm.wall_radius
        )

    def item_terms(self, t: int) -> tuple[PairTerms, WallTerms]:
        """Trial t's PairTerms and WallTerms (contiguous copies, the per-trial floats)."""
        pairs = PairTerms(
            self.iu, self.ju, self.h[t].copy(), self.a[t].copy(), self.b[t].copy()
        )
        return pairs, WallTerms(self.hw[t].copy(), self.aw[t].copy(), self.bw[t].copy())

    @abc.abstractmethod
    def step(
        self,
        p: FloatArray,
        v: FloatArray,
        a_prev: FloatArray,
        u_nom: FloatArray,
        k: int,
        X: FloatArray,
        xx: FloatArray,
    ) -> BatchStep:
        """The B trials' filter outputs at sample k."""


class _DenseJoint:
    """The dense joint-QP arrays of B trials: :meth:`JointLayout.fill` per trial, stacked, in
    the same memory layout (``Au`` a column slice of ``A``, as in the layout)."""

    def __init__(self, layout: JointLayout) -> None:
        self.L = layout
        n, P, W = layout.n, layout.P, layout.W
        self.n2 = 2 * n
        self._rows = P + W
        self._slack = (P + np.arange(W), 2 * n + np.arange(W))
        self.A = np.zeros((0, P + W, layout.nz))

    def fill(self, bf: BatchFilter) -> None:
        L, B, n2, P = self.L, bf.batch, self.n2, self.L.P
        if self.A.shape[0] != B:
            self.A = np.zeros((B, self._rows, L.nz))
            self.A[:, self._slack[0], self._slack[1]] = 1.0
        A = self.A
        A[:, :P, :n2] = (L.D[None, :, :, None] * bf.b[:, :, None, :]).reshape(B, P, n2)
        wb = bf.bw[:, None, :, :]
        A[:, P:, :n2] = (L.Sw[None, :, :, None] * wb).reshape(B, L.W, n2)
        self.neg_a = np.concatenate([-bf.a, -bf.aw[:, L.wall_agents]], axis=1)
        self.Au = A[:, :, :n2]

    def screen(self, zr: FloatArray, c: FloatArray, cw: FloatArray | None) -> FloatArray:
        """Row values r0 (B, H, rows) of H hosts' QPs at their cost centres zr (B, H, 2n), as
        JointQP.solve computes them (pair rows with offsets c, wall rows with cw; cw None: the
        same object as c)."""
        Au = self.Au[:, None]
        r0 = np.matmul(Au, (zr + c)[..., None])[..., 0] - self.neg_a[:, None]
        if cw is not None:
            P = self.L.P
            r0[..., P:] += np.matmul(Au[:, :, P:], (cw - c)[..., None])[..., 0]
        return r0

    def solve(
        self, t: IntArray, zr: FloatArray, r0: FloatArray, solver: str
    ) -> tuple[NDArray[np.bool_], FloatArray]:
        """QPs of items (trial t[k], centre zr[k] (2n,), row values r0[k]): (found (K,), the
        solutions z (K, nz) where found; the other items go to the per-trial code)."""
        A = self.A[t]
        lb = np.matmul(A[:, :, : self.n2], zr[..., None])[..., 0] - r0
        f = np.zeros((t.size, self.L.nz))
        f[:, : self.n2] = -zr
        return solve_stack(self.L.H, f, A, lb, solver)


class BatchCentralized(BatchFilter):
    """Centralized (eq. rQPc): one dense joint QP per trial."""

    def __init__(self, filt: Centralized, n_agents: int) -> None:
        super().__init__(filt, n_agents)
        self.J = _DenseJoint(filt.qp.L)
        self.zero = np.zeros(2 * n_agents)

    def step(self, p, v, a_prev, u_nom, k, X, xx):  # noqa: ANN001, ANN201
        B, n = self.batch, self.n
        self._terms(p, v, X, xx)
        self.J.fill(self)
        zr = u_nom.reshape(B, 1, 2 * n)
        r0 = self.J.screen(zr, self.zero, None)[:, 0]
        u = u_nom.copy()
        status = np.zeros((B, n), np.int8)
        infeasible = np.zeros((B, n), bool)
        slack = np.zeros((B, n))
        t = np.flatnonzero(~(r0.min(axis=1) >= 0.0))
        if t.size:
            found, Z = self.J.solve(t, zr[t, 0], r0[t], self.filt.solver)
            tf = t[found]
            u[tf] = Z[found, : 2 * n].reshape(-1, n, 2)
            slack[tf[:, None], self.J.L.wall_agents] = np.maximum(Z[found, 2 * n :], 0.0)
            status[tf] = QP
            for tk in t[~found]:
                pairs, wall = self.item_terms(tk)
                z, sl, st, inf, _ = self.filt.qp.solve(
                    pairs, wall, u_nom[tk].copy(), self.filt._zero, self.filt._zero, None
                )
                u[tk] = -self.params.lambda1 * v[tk] if st == BRAKE else z
                slack[tk], status[tk], infeasible[tk] = sl, st, inf
        return BatchStep(u, status, infeasible, slack)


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
                ui, st, inf, _, sl = agent.infeasible(lb[tq, iq].copy(), v[tq, iq].copy())
                u[tq, iq], status[tq, iq], infeasible[tq, iq], slack[tq, iq] = ui, st, inf, sl
        return BatchStep(u, status, infeasible, slack)


class _BatchJointHosts(BatchFilter):
    """CCS2 and PCCA: every host i solves a dense joint QP over a copy of everyone's control."""

    def __init__(self, filt: CCS2 | PCCA, n_agents: int) -> None:
        super().__init__(filt, n_agents)
        layout = filt._shared_layout
        assert layout is not None
        self.J = _DenseJoint(layout)
        self.qp = JointQP(layout, filt.solver)  # the per-trial host QP, for exceptional items
        self.diag = np.arange(n_agents)

    def _hosts(
        self, zr: FloatArray, c: FloatArray, cw: FloatArray | None
    ) -> tuple[IntArray, IntArray, NDArray[np.bool_], FloatArray]:
        """Screen every host (B, N) and solve the QPs needed: (t, i, found, Z) of
        :meth:`_DenseJoint.solve` for the hosts (t, i) whose nominal is not feasible."""
        B, n = self.batch, self.n
        zr2 = zr.reshape(B, n, 2 * n)
        c2 = c.reshape(B, n, 2 * n)
        r0 = self.J.screen(zr2, c2, None if cw is None else cw.reshape(B, n, 2 * n))
        t, i = np.nonzero(~(r0.min(axis=2) >= 0.0))
        found, Z = self.J.solve(t, zr2[t, i], r0[t, i], self.filt.solver)
        return t, i, found, Z


class BatchCCS2(_BatchJointHosts):
    """CCS2 (eq. rQPccs): zref = 0, c_i = 2 u_0i, the host's wall row on u_ii + u_0i."""

    def step(self, p, v, a_prev, u_nom, k, X, xx):  # noqa: ANN001, ANN201
        B, n, d = self.batch, self.n, self.diag
        self._terms(p, v, X, xx)
        self.J.fill(self)
        zr = np.zeros((B, n, n, 2))
        c = np.zeros((B, n, n, 2))
        cw = np.zeros((B, n, n, 2))
        c[:, d, d] = 2.0 * u_nom
        cw[:, d, d] = u_nom
        t, i, found, Z = self._hosts(zr, c, cw)
        u = 0.0 + u_nom  # z_ii + u_0i with z = zref = 0 (NOMINAL)
        status = np.zeros((B, n), np.int8)
        infeasible = np.zeros((B, n), bool)
        slack = np.zeros((B, n))
        tf, i_f = t[found], i[found]
        Zf = Z[found]
        zc = Zf[:, : 2 * n].reshape(-1, n, 2)[np.arange(tf.size), i_f]  # z_ii
        u[tf, i_f] = zc + u_nom[tf, i_f]
        status[tf, i_f] = QP
        slack[tf, i_f] = np.maximum(Zf[:, 2 * n :], 0.0)[np.arange(tf.size), i_f]
        for tq, iq in zip(t[~found], i[~found], strict=True):
            pairs, wall = self.item_terms(tq)
            zz, sl, st, inf, _ = self.qp.solve(pairs, wall, zr[tq, iq], c[tq, iq], cw[tq, iq])
            status[tq, iq] = st
            if st == BRAKE:
                u[tq, iq], infeasible[tq, iq] = -self.params.lambda1 * v[tq, iq], True
            else:
                u[tq, iq] = zz[iq] + u_nom[tq, iq]
                infeasible[tq, iq], slack[tq, iq] = inf, sl[iq]
        return BatchStep(u, status, infeasible, slack)


class BatchPCCA(_BatchJointHosts):
    """PCCA (eq. rQPp, hatwj): per host the correction w_hat and the last answer u*_ij."""

    def __init__(self, filt: PCCA, n_agents: int) -> None:
        super().__init__(filt, n_agents)
        agent = filt.agents[0]
        assert isinstance(agent, PCCAAgent)
        self.alpha, self.first = agent.alpha, agent.lowpass_init == "first"

    def reset(self, batch: int) -> None:
        super().reset(batch)
        n = self.n
        self.w_hat = np.zeros((batch, n, n, 2))  # [trial, host i, agent j]
        self.u_star = np.zeros((batch, n, n, 2))

    def keep(self, rows: IntArray) -> None:
        super().keep(rows)
        self.w_hat, self.u_star = self.w_hat[rows], self.u_star[rows]

    def step(self, p, v, a_prev, u_nom, k, X, xx):  # noqa: ANN001, ANN201
        B, n, d = self.batch, self.n, self.diag
        if k > 0:  # eq. hatwj, one sample late (PCCAAgent.act)
            e = a_prev[:, None] - self.u_star
            if self.alpha is None or (k == 1 and self.first):
                self.w_hat = e
            else:
                self.w_hat += self.alpha * (e - self.w_hat)
            self.w_hat[:, d, d] = 0.0
        self._terms(p, v, X, xx)
        self.J.fill(self)
        zr = np.zeros((B, n, n, 2))
        zr[:, d, d] = u_nom
        w = self.w_hat
        t, i, found, Z = self._hosts(zr, w, None)
        u_star = zr.copy()  # NOMINAL: z = zref
        status = np.zeros((B, n), np.int8)
        infeasible = np.zeros((B, n), bool)
        slack = np.zeros((B, n))
        tf, i_f = t[found], i[found]
        Zf = Z[found]
        u_star[tf, i_f] = Zf[:, : 2 * n].reshape(-1, n, 2)
        status[tf, i_f] = QP
        slack[tf, i_f] = np.maximum(Zf[:, 2 * n :], 0.0)[np.arange(tf.size), i_f]
        for tq, iq in zip(t[~found], i[~found], strict=True):
            pairs, wall = self.item_terms(tq)
            wk = w[tq, iq].copy()
            zz, sl, st, inf, _ = self.qp.solve(pairs, wall, zr[tq, iq].copy(), wk, wk)
            status[tq, iq] = st
            if st == BRAKE:
                u_star[tq, iq] = -self.params.lambda1 * v[tq]
                infeasible[tq, iq] = True
            else:
                u_star[tq, iq] = zz
                infeasible[tq, iq], slack[tq, iq] = inf, sl[iq]
        self.u_star = u_star
        return BatchStep(u_star[:, d, d].copy(), status, infeasible, slack)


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
