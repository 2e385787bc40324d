"""Joint QPs over several agents' controls (Centralized, CCS2, PCCA) and their host filters.

:class:`JointQP` is the QP of one decision maker (the central one, or one CCS2/PCCA host's copy
of everyone). :class:`JointAgent` / :class:`JointHostFilter` are the decentralized hosts' common
part: with a finite sensing radius each host's QP is over its neighbours only (and the pairs
among them), built from public data.
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np
from numpy.typing import NDArray

from cbf_marl.barriers import (
    ObstacleTerms,
    PairTerms,
    WallTerms,
    difference_matrix,
    pair_index,
    pair_terms,
    wall_terms,
)
from cbf_marl.neighbors import neighbour_lists
from cbf_marl.policies.base import (
    BRAKE,
    LEAST_INFEASIBLE,
    NOMINAL,
    QP,
    DecentralizedFilter,
    FilterResult,
    FloatArray,
    IntArray,
    LocalAgent,
    LocalObservation,
    PublicState,
    least_infeasible,
)
from cbf_marl.policies.hostrows import HostRows, host_layout, host_values
from cbf_marl.policies.hosts import MAX_FLAT_ROWS, HostAnswers, HostWarm, solve_hosts
from cbf_marl.policies.rows import JointRows, solve_rows
from cbf_marl.qp import get_backend


def joint_rows(
    pairs: PairTerms,
    wall: WallTerms,
    wall_agents: NDArray[np.intp],
    rho: float,
    n: int = -1,
    obstacles: ObstacleTerms | None = None,
) -> JointRows:
    """Rows of a joint QP: every pair of ``pairs`` (hard), the walls of ``wall_agents`` (soft
    agent rows), every agent's static-obstacle rows (hard agent rows, agent-major)."""
    n = wall.a.shape[0] if n < 0 else n
    aj, aa, ab = wall_agents, wall.a[wall_agents], wall.b[wall_agents]
    soft = np.ones(wall_agents.size, dtype=bool)
    if obstacles is not None and obstacles.a.size:
        M = obstacles.a.shape[1]
        aj = np.concatenate([aj, np.repeat(np.arange(n), M)])
        aa = np.concatenate([aa, obstacles.a.ravel()])
        ab = np.concatenate([ab, obstacles.b.reshape(-1, 2)])
        soft = np.concatenate([soft, np.zeros(n * M, dtype=bool)])
    return JointRows(n, pairs.iu, pairs.ju, pairs.a, pairs.b, aj, aa, ab, soft, rho)


class JointLayout:
    """Pre-built arrays of a joint QP over n agents' controls z (2n) plus W wall slacks s.

    The constraint matrix depends only on public information (positions, velocities), so the
    agents of a decentralized policy may share one layout: :meth:`fill` rebuilds ``A`` only when
    it is handed a new :class:`PairTerms` object (once per sample). Row order: the P pair rows
    (i < j), then the W wall rows, then (with M static obstacles) the n M hard obstacle rows
    b_jk z_j >= -a_jk, agent-major (row P + W + j M + k).
    """

    def __init__(
        self, n: int, wall_agents: NDArray[np.intp], rho: float, dense: bool | None = None
    ) -> None:
        wa = np.asarray(wall_agents, dtype=np.intp)
        self.iu, self.ju = pair_index(n)
        W = wa.size
        self.n, self.wall_agents, self.W, self.rho = n, wa, W, float(rho)
        self.P = self.iu.size
        self.nz = 2 * n + W
        #: one dense QP (small problems, JointQP.WORKING_SET_MIN_ROWS, or when asked: the
        #: plain reference of benchmarks/) or solve_rows (no dense arrays at all)
        self.dense = self.P + W <= JointQP.WORKING_SET_MIN_ROWS if dense is None else dense
        if self.dense:
            self._build_dense(rho)

    def _build_dense(self, rho: float) -> None:
        n, W = self.n, self.W
        self.D = difference_matrix(n)  # (P, n)
        self.H = np.diag(np.concatenate([np.ones(2 * n), np.full(W, float(rho))]))
        self.Sw = np.eye(n)[self.wall_agents]  # (W, n) selects the wall agents
        self._filled_for: object = None
        self._obstacles_for: object = None
        self._allocate(0)

    def _allocate(self, M: int) -> None:
        """(Re)build the row arrays for M obstacles per agent (obstacles are fixed per trial)."""
        n, P, W = self.n, self.P, self.W
        self.M = M
        rows = P + W + n * M
        self.A = np.zeros((rows, self.nz))
        if W:
            self.A[P + np.arange(W), 2 * n + np.arange(W)] = 1.0
        self.hard = np.ones(rows, dtype=bool)
        self.hard[P : P + W] = False
        self.obstacle_mask = np.zeros(rows, dtype=bool)
        self.obstacle_mask[P + W :] = True
        self.Au = self.A[:, : 2 * n]  # the rows' control columns (a view)
        self.neg_a = np.zeros(rows)
        self._obstacle_rows = P + W + np.arange(n * M)
        self._obstacle_agent = np.repeat(np.arange(n), M)  # agent of each obstacle row
        self._filled_for = None

    def fill(
        self, pairs: PairTerms, wall: WallTerms, obstacles: ObstacleTerms | None = None
    ) -> None:
        if self._filled_for is pairs and self._obstacles_for is obstacles:
            return
        n, P = self.n, self.P
        M = 0 if obstacles is None else obstacles.a.shape[1]
        if M != self.M:
            self._allocate(M)
        parts = [-pairs.a, -wall.a[self.wall_agents]]
        if M:  # obstacle row (j, k): b_jk on agent j's columns
            assert obstacles is not None
            parts.append(-obstacles.a.ravel())
            b = obstacles.b.reshape(n * M, 2)
            self.A[self._obstacle_rows, 2 * self._obstacle_agent] = b[:, 0]
            self.A[self._obstacle_rows, 2 * self._obstacle_agent + 1] = b[:, 1]
        self.neg_a = np.concatenate(parts)
        # pair row k: +b_k on agent iu[k]'s columns, -b_k on ju[k]'s (eq. h_constr)
        self.A[:P, : 2 * n] = (self.D[:, :, None] * pairs.b[:, None, :]).reshape(P, 2 * n)
        if self.W:
            self.A[P : P + self.W, : 2 * n] = (self.Sw[:, :, None] * wall.b[None, :, :]).reshape(
                self.W, 2 * n
            )
        self._filled_for = pairs
        self._obstacles_for = obstacles


class JointQP:
    """The QP that decides every agent's control at once (Centralized, CCS2, PCCA).

        min  sum_j |z_j - zref_j|^2 + rho sum_w s_w^2
        s.t. a_jk + b_jk ((z_j + c_j) - (z_k + c_k)) >= 0          for all pairs j < k
             a_w,j + b_w,j (z_j + cw_j) + s_j >= 0                 for j in wall_agents
             a_jk + b_jk (z_j + cw_j) >= 0                         for every agent j, obstacle k

    The three policies differ only in zref (cost centre) and the offsets c, cw (see each).
    When zref (with s = 0) satisfies every row it is the solution and no QP is solved.

    Small problems (the paper's N = 5: 15 rows) are solved as one dense QP. Large ones (more
    than ``WORKING_SET_MIN_ROWS`` rows, e.g. N = 50: 1275 rows) go to
    :func:`cbf_marl.policies.rows.solve_rows`: constraint generation by independent blocks
    (the same optimum to solver tolerance), without the dense matrix. Most pairs are far
    apart, so a few small QPs replace one with 1275 rows.
    """

    WORKING_SET_MIN_ROWS: ClassVar[int] = 64
    _ROW_TOL: ClassVar[float] = 1e-9

    def __init__(self, layout: JointLayout, solver: str) -> None:
        self.L = layout
        self.solver = solver
        self.backend = get_backend(solver)
        self.f = np.zeros(layout.nz if layout.dense else 0)
        self._warm: dict = {}  # the active rows of the last answer (solve_rows)

    def solve(
        self,
        pairs: PairTerms,
        wall: WallTerms,
        zref: FloatArray,
        c: FloatArray,
        cw: FloatArray,
        obstacles: ObstacleTerms | None = None,
    ) -> tuple[FloatArray, FloatArray, int, bool, float]:
        """Returns (z (n,2), slack (n,) per agent, status, infeasible, violation).

        Wall and obstacle rows act on z + cw; ``obstacles`` None: no obstacle rows.

        With status BRAKE (the solver failed twice) z is meaningless: the caller brakes.
        """
        L = self.L
        n, P, wa = L.n, L.P, L.wall_agents
        if not L.dense:
            rows = joint_rows(pairs, wall, wa, L.rho, obstacles=obstacles)
            return solve_rows(rows, zref, c, cw, self.backend, self.solver, self._warm)
        L.fill(pairs, wall, obstacles)  # once per sample for all hosts sharing the layout
        Au = L.Au
        zr = zref.ravel()
        slack = np.zeros(n)
        # row values at the unconstrained optimum z = zref, s = 0 (pair rows use the offsets c,
        # wall and obstacle rows cw): F = a + b.(zref + offset) = Au (zref + c) - neg_a
        r0 = Au @ (zr + c.ravel()) - L.neg_a
        if cw is not c and r0.size > P:
            r0[P:] += Au[P:] @ (cw - c).ravel()
        if r0.min() >= 0.0:  # every row holds there: it is the solution, no QP needed
            return zref.copy(), slack, NOMINAL, False, 0.0
        # lb = -a - (rows' b) . offsets, so that the rows read Au z (+ s) >= lb
        lb = Au @ zr - r0
        f = self.f
        f[: 2 * n] = -zr
        sol = self.backend(L.H, f, L.A, lb)
        z = sol.solution
        if z is not None:
            slack[wa] = np.maximum(z[2 * n :], 0.0)
            return z[: 2 * n].reshape(n, 2), slack, QP, False, 0.0
        sol2, viol = least_infeasible(L.H, f, L.A, lb, self.solver, L.hard, L.obstacle_mask)
        # stage 1 may find the rows satisfiable after all (a solver's false alarm)
        infeasible = viol > 1e-6
        z = sol2.solution
        if z is not None:
            slack[wa] = np.maximum(z[2 * n :], 0.0)
            return z[: 2 * n].reshape(n, 2), slack, LEAST_INFEASIBLE, infeasible, viol
        return np.zeros((n, 2)), slack, BRAKE, True, float("inf")


class JointAgent(LocalAgent):
    """A host that decides a copy of everyone's control (CCS2, PCCA): :meth:`solve_joint`."""

    def __init__(
        self, i: int, n_agents: int, params, solver: str, layout: JointLayout  # noqa: ANN001
    ) -> None:
        super().__init__(i, n_agents, params, solver)
        self.qp = JointQP(layout, solver)
        self.others_wall = layout.W == n_agents  # the copy carries everyone's wall row

    def solve_joint(
        self, obs: LocalObservation, zref: FloatArray, c: FloatArray, cw: FloatArray
    ) -> tuple[FloatArray, FloatArray, int, bool, float]:
        """The host's QP; with ``obs.neighbours`` over the neighbours only (others: z = zref).

        Returns (z (n, 2), slack (n,), status, infeasible, violation) as :meth:`JointQP.solve`.
        """
        nb = obs.neighbours
        if nb is None:
            return self.qp.solve(obs.pairs, obs.wall, zref, c, cw, obs.obstacles)
        prm = self.params
        st = obs.state
        pairs = pair_terms(st.p[nb], st.v[nb], prm.r_sq, prm.l0, prm.l1)  # pairs among them
        host = int(np.searchsorted(nb, self.i))
        walls = np.arange(nb.size) if self.others_wall else np.array([host])
        wall = WallTerms(obs.wall.h[nb], obs.wall.a[nb], obs.wall.b[nb])
        ob = obs.obstacles
        if ob is not None:
            ob = ObstacleTerms(ob.h[nb], ob.a[nb], ob.b[nb])
        rows = joint_rows(pairs, wall, walls, prm.wall_weight, nb.size, ob)
        zs, slack_s, status, infeasible, viol = solve_rows(
            rows, zref[nb], c[nb], cw[nb], self.qp.backend, self.solver
        )
        z = zref.copy()
        z[nb] = zs
        slack = np.zeros(self.n_agents)
        slack[nb] = slack_s
        return z, slack, status, infeasible, viol


class JointHostFilter(DecentralizedFilter):
    """Common part of CCS2 and PCCA: the shared joint layout of the hosts' QPs, and every
    host's QP solved together (:mod:`cbf_marl.policies.hosts`) where the per-host loop would
    take the row path (:func:`solve_rows`: a finite sensing radius, or N above the dense size).

    Information structure of the joint path: ``__call__`` puts u_nom[h] at host h's own entry
    (h, h) of an entry array and hands the subclass nothing else of u_nom (``u0e``: zero at
    every other entry); host h's problem is the slice of its own entries, and every row of
    :class:`~cbf_marl.policies.hostrows.HostRows` refers to one host's entries only.
    """

    others_wall: bool = True

    def reset(self, n_agents: int) -> None:
        self._shared_layout: JointLayout | None = None
        self._warm = HostWarm()
        self._joint: bool | None = None
        self._layout_all: HostRows | None = None
        super().reset(n_agents)

    def joint_ok(self) -> bool:
        """Whether this filter's options allow the joint path (subclasses)."""
        return False

    def _joint_neighbours(self, state: PublicState) -> tuple[bool, list | None]:
        """(use the joint path?, neighbour lists or None for everyone). Decided at a trial's
        first sample and kept (the hosts' memory lives in one place or the other)."""
        if self.sensing is not None or not self.joint_ok() or not self.agents:
            return False, None
        n = state.n_agents
        nbrs = neighbour_lists(state.p, self.sensing_radius) if self.local else None
        if self._joint is None:
            if nbrs is None:
                a0 = self.agents[0]  # plain_loop forces dense layouts
                dense = isinstance(a0, JointAgent) and a0.qp.L.dense
                self._joint = not dense and n * n * (n - 1) // 2 <= MAX_FLAT_ROWS
            else:
                self._joint = sum(nb.size * (nb.size - 1) // 2 for nb in nbrs) <= MAX_FLAT_ROWS
        return self._joint, nbrs

    def __call__(self, state: PublicState, u_nom: FloatArray) -> FilterResult:
        use, nbrs = self._joint_neighbours(state)
        if not use:
            return super().__call__(state, u_nom)
        u_nom = self._check(state, u_nom)
        prm = self.params
        wall = wall_terms(state.p, state.v, prm.wall_radius, prm.l0, prm.l1)
        obst = self.obstacle_terms(state)
        M = 0 if obst is None else obst.a.shape[1]
        L = self._layout_all if nbrs is None else None
        if L is None or L.agent_kind.max(initial=0) != M:  # the layout changes with a radius
            L = host_layout(state.n_agents, nbrs, self.others_wall, M, prm.wall_weight)
            if nbrs is None:
                self._layout_all = L
        R = host_values(L, state.p, state.v, wall, obst, prm.r_sq, prm.l0, prm.l1, nbrs is None)
        own = R.own_entries()
        u0e = np.zeros((R.ent_agent.size, 2))
        u0e[own] = u_nom  # host h's own nominal u_0h at its entry (h, h): nothing else of u_nom
        zref, c, cw = self.host_centres(state, R, own, u0e)
        ans = solve_hosts(R, zref, c, cw, self.solver, self._warm)
        res = FilterResult.empty(state.n_agents)
        res.u[:] = self.host_controls(state, R, own, u0e, ans)
        res.status[:] = ans.status
        res.infeasible[:] = ans.infeasible | (ans.status == BRAKE)
        res.violation[:] = ans.violation
        res.wall_slack[:] = np.where(ans.status == BRAKE, 0.0, ans.slack[own])
        return res

    def host_centres(
        self, state: PublicState, R: HostRows, own: IntArray, u0e: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(zref, c, cw) per entry (E, 2) of every host's QP, host h's from its own memory,
        the public state and u0e at its own entry only (subclasses with ``joint_ok``)."""
        raise NotImplementedError

    def host_controls(
        self, state: PublicState, R: HostRows, own: IntArray, u0e: FloatArray, ans: HostAnswers
    ) -> FloatArray:
        """Every host's applied control (N, 2) from its answer (and its memory's update)."""
        raise NotImplementedError

    def layout(self, i: int, n_agents: int) -> JointLayout:
        """Joint-QP layout for agent i's copy of everyone's controls.

        With ``others_wall`` (default) the copy carries every agent's wall row and all agents
        share one layout (its matrix depends on public data only); otherwise only i's own.
        """
        if not self.others_wall:
            return JointLayout(n_agents, np.array([i]), self.params.wall_weight)
        shared = self._shared_layout
        if shared is None or shared.n != n_agents:
            shared = JointLayout(n_agents, np.arange(n_agents), self.params.wall_weight)
            self._shared_layout = shared
        return shared


__all__ = ["JointAgent", "JointHostFilter", "JointLayout", "JointQP", "LEAST_INFEASIBLE"]
