"""Batched joint-QP filters (:mod:`cbf_marl.policies.batch`): Centralized (one dense joint QP
per trial) and CCS2/PCCA (one dense joint QP per host), B trials at once, bit for bit."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from cbf_marl.policies.base import BRAKE, QP
from cbf_marl.policies.batch_base import BatchFilter, BatchStep, FloatArray, IntArray, row_min
from cbf_marl.policies.ccs2 import CCS2
from cbf_marl.policies.centralized import Centralized
from cbf_marl.policies.joint import JointLayout, JointQP
from cbf_marl.policies.pcca import PCCA, PCCAAgent
from cbf_marl.qp_batch import ItemGroups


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
        self, bf: BatchFilter, t: IntArray, zr: FloatArray, r0: FloatArray
    ) -> tuple[NDArray[np.bool_], FloatArray]:
        """QPs of items (trial t[k], centre zr[k] (2n,), row values r0[k]): (found (K,), the
        solutions z (K, nz) where found; the other items go to the per-trial code), by
        ``bf.solve_qps``."""
        f = np.zeros((t.size, self.L.nz))
        f[:, : self.n2] = -zr
        if bf.batch_solver == "loop":  # the per-trial arrays (JointQP.solve), bit for bit
            A = self.A[t]
            lb = np.matmul(A[:, :, : self.n2], zr[..., None])[..., 0] - r0
            return bf.solve_qps(self.L.H, f, A, lb)
        # lb = Au zr - r0 with the trials' matrices shared by their items (no copy per item)
        lb = ItemGroups(t, self.A.shape[0]).matvec(self.Au, zr) - r0
        return bf.solve_qps(self.L.H, f, self.A, lb, t)


class BatchCentralized(BatchFilter):
    """Centralized (eq. rQPc): one dense joint QP per trial."""

    def __init__(self, filt: Centralized, n_agents: int, batch_solver: str = "loop") -> None:
        super().__init__(filt, n_agents, batch_solver)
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
        viol = np.zeros((B, n))
        t = np.flatnonzero(~(row_min(r0) >= 0.0))
        if t.size:
            found, Z = self.J.solve(self, t, zr[t, 0], r0[t])
            tf = t[found]
            u[tf] = Z[found, : 2 * n].reshape(-1, n, 2)
            slack[tf[:, None], self.J.L.wall_agents] = np.maximum(Z[found, 2 * n :], 0.0)
            status[tf] = QP
            for tk in t[~found]:
                pairs, wall = self.item_terms(tk)
                z, sl, st, inf, vi = self.filt.qp.solve(
                    pairs, wall, u_nom[tk].copy(), self.filt._zero, self.filt._zero, None
                )
                u[tk] = -self.params.lambda1 * v[tk] if st == BRAKE else z
                slack[tk], status[tk], infeasible[tk], viol[tk] = sl, st, inf, vi
        return BatchStep(u, status, infeasible, slack, viol)


class _BatchJointHosts(BatchFilter):
    """CCS2 and PCCA: every host i solves a dense joint QP over a copy of everyone's control."""

    def __init__(self, filt: CCS2 | PCCA, n_agents: int, batch_solver: str = "loop") -> None:
        super().__init__(filt, n_agents, batch_solver)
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
        t, i = np.nonzero(~(row_min(r0) >= 0.0))
        found, Z = self.J.solve(self, t, zr2[t, i], r0[t, i])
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
        viol = np.zeros((B, n))
        tf, i_f = t[found], i[found]
        Zf = Z[found]
        zc = Zf[:, : 2 * n].reshape(-1, n, 2)[np.arange(tf.size), i_f]  # z_ii
        u[tf, i_f] = zc + u_nom[tf, i_f]
        status[tf, i_f] = QP
        slack[tf, i_f] = np.maximum(Zf[:, 2 * n :], 0.0)[np.arange(tf.size), i_f]
        for tq, iq in zip(t[~found], i[~found], strict=True):
            pairs, wall = self.item_terms(tq)
            zz, sl, st, inf, vi = self.qp.solve(pairs, wall, zr[tq, iq], c[tq, iq], cw[tq, iq])
            status[tq, iq], viol[tq, iq] = st, vi
            if st == BRAKE:
                u[tq, iq], infeasible[tq, iq] = -self.params.lambda1 * v[tq, iq], True
            else:
                u[tq, iq] = zz[iq] + u_nom[tq, iq]
                infeasible[tq, iq], slack[tq, iq] = inf, sl[iq]
        return BatchStep(u, status, infeasible, slack, viol)


class BatchPCCA(_BatchJointHosts):
    """PCCA (eq. rQPp, hatwj): per host the correction w_hat and the last answer u*_ij."""

    def __init__(self, filt: PCCA, n_agents: int, batch_solver: str = "loop") -> None:
        super().__init__(filt, n_agents, batch_solver)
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

    def reset_at(self, mask: NDArray[np.bool_]) -> None:
        self.w_hat[mask] = 0.0
        self.u_star[mask] = 0.0

    def step(self, p, v, a_prev, u_nom, k, X, xx):  # noqa: ANN001, ANN201
        B, n, d = self.batch, self.n, self.diag
        if np.ndim(k):  # each trial's own sample index (the vector env's autoreset)
            self._update_w_hat_at(a_prev, np.asarray(k))
        elif k > 0:  # eq. hatwj, one sample late (PCCAAgent.act)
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
        viol = np.zeros((B, n))
        tf, i_f = t[found], i[found]
        Zf = Z[found]
        u_star[tf, i_f] = Zf[:, : 2 * n].reshape(-1, n, 2)
        status[tf, i_f] = QP
        slack[tf, i_f] = np.maximum(Zf[:, 2 * n :], 0.0)[np.arange(tf.size), i_f]
        for tq, iq in zip(t[~found], i[~found], strict=True):
            pairs, wall = self.item_terms(tq)
            wk = w[tq, iq].copy()
            zz, sl, st, inf, vi = self.qp.solve(pairs, wall, zr[tq, iq].copy(), wk, wk)
            status[tq, iq], viol[tq, iq] = st, vi
            if st == BRAKE:
                u_star[tq, iq] = -self.params.lambda1 * v[tq]
                infeasible[tq, iq] = True
            else:
                u_star[tq, iq] = zz
                infeasible[tq, iq], slack[tq, iq] = inf, sl[iq]
        self.u_star = u_star
        return BatchStep(u_star[:, d, d].copy(), status, infeasible, slack, viol)

    def _update_w_hat_at(self, a_prev: FloatArray, k: IntArray) -> None:
        """eq. hatwj with a sample index k (B,) per trial: the floats of the scalar-k update
        on each trial with k > 0 (trials at k = 0 keep w_hat = 0 of their reset)."""
        on = k > 0
        if not on.any():
            return
        e = a_prev[on][:, None] - self.u_star[on]
        if self.alpha is None:
            w = e
        else:
            w = self.w_hat[on]
            w += self.alpha * (e - w)
            if self.first:
                first = k[on] == 1
                w[first] = e[first]
        w[:, self.diag, self.diag] = 0.0
        self.w_hat[on] = w
