"""Host-only decentralized policies: Decentralized Follower (eq. rQPd) and Reciprocal (eq. rQPr).

Agent i decides only its own control:

    min_{u_i}  |u_i - u_0i|^2 + rho s_i^2
    s.t.       gamma a_ij + b_ij u_i >= 0        for all j != i
               a_ik + b_ik u_i >= 0              for every static obstacle k (full a_ik)
               a_w,i + b_w,i u_i + s_i >= 0      (soft wall)

with gamma = 1 (DF: full responsibility) or gamma = 1/2 (DR: half responsibility). Neither QP
is guaranteed feasible; when infeasible the least-infeasible control is applied and flagged
(paper Sec. V: "the QP solver ... was configured to return the least infeasible solution"),
see :func:`cbf_marl.qp.solve_least_infeasible`. ``infeasible_fallback="brake"`` applies the
proportional braking u_i = -lambda1 v_i instead (the remedy of Wang et al. that the paper
discusses), still flagged.

Which least-infeasible point: ``least_infeasible="sum_sq"`` (default) minimises the sum of the
squared constraint violations, then the cost within them; ``"linf"`` minimises the largest
violation first, then the cost. The paper does not say which its solver used; the choice moves
DF's and DR's Table I rows (docs/results/deviations.md, variant ``least_infeasible_linf``).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from cbf_marl.barriers import ObstacleTerms, PairTerms, WallTerms, pair_index
from cbf_marl.params import ArenaParams
from cbf_marl.policies.base import (
    BRAKE,
    LEAST_INFEASIBLE,
    NOMINAL,
    QP,
    DecentralizedFilter,
    FloatArray,
    LocalAgent,
    LocalObservation,
    least_infeasible,
)
from cbf_marl.qp import check_criterion, get_backend

#: relative margin of :meth:`HostOnlyRows.certain_nominal` (round-off is ~1e-16 relative)
_MARGIN = 1e-9


def _rows_hold(
    B: FloatArray, lb: FloatArray, u: FloatArray, axis: int | None = -1
) -> NDArray[np.bool_]:
    """b.u - lb > margin for rows B (..., 2), lb (...), u broadcast to B; all over ``axis``."""
    b0, b1 = B[..., 0] * u[..., 0], B[..., 1] * u[..., 1]
    ok = b0 + b1 - lb > _MARGIN * (np.abs(b0) + np.abs(b1) + np.abs(lb))
    return ok if axis is None else np.all(ok, axis=axis)


class HostOnlyRows:
    """Every host's constraint rows at one sample, from public data only (shared by the hosts).

    Row block of host i: ``A[i] u_i >= lb[i]`` with the m = N - 1 rows
    ``b_ij u_i >= -gamma a_ij`` (b_ij = 2 xi_ij, signed for the host), the M obstacle rows
    ``b_ik u_i >= -a_ik`` (an obstacle takes no responsibility: no gamma) and, last, the wall row
    ``b_w,i u_i (+ s_i) >= -a_w,i``. Rebuilt when handed a new PairTerms object.

    With a finite sensing radius (``local``) ``pairs`` holds only the pairs within it and host
    i's block has one pair row per neighbour, in the same order (:meth:`host`).
    """

    def __init__(self, n_agents: int, gamma: float, local: bool = False) -> None:
        self.gamma = gamma
        self.n_agents = n_agents
        self.local = local
        if not local:
            iu, ju = pair_index(n_agents)
            # K[i] = the pairs that involve i; sign +1 where i is the pair's first index
            self.K = np.array(
                [np.flatnonzero((iu == i) | (ju == i)) for i in range(n_agents)], dtype=np.intp
            ).reshape(n_agents, n_agents - 1)
            self.sign = np.where(iu[self.K] == np.arange(n_agents)[:, None], 1.0, -1.0)
            self.sign = self.sign[:, :, None]
        self._allocate(0)

    def _allocate(self, M: int) -> None:
        n = self.n_agents
        self.M = M
        self.A = np.zeros((n, n + M, 2))
        self.lb = np.zeros((n, n + M))
        self._for: object = None

    def certain_nominal(self, u0: FloatArray) -> NDArray[np.bool_]:
        """Hosts whose every row holds at their own nominal by a margin far above round-off.

        Row values b u_0i - lb of all hosts at once; host i's depend on u0[i] only. A host
        within 1e-9 of its scale is left to :meth:`HostOnlyAgent.act`, which decides
        ``(A u_0i - lb).min() >= 0`` exactly as before (so results are unchanged bit for bit).
        """
        if not self.local:
            return _rows_hold(self.A, self.lb, u0[:, None, :])
        ok = np.ones(self.n_agents, dtype=bool)
        h = self.host_of_row
        if h.size:
            ok[h[~_rows_hold(self.A_loc, self.lb_loc, u0[h], axis=None)]] = False
        ok &= _rows_hold(self.obst_b, self.obst_lb, u0[:, None, :])
        ok &= _rows_hold(self.wall_b[:, None], self.wall_lb[:, None], u0[:, None, :])
        return ok

    def host(self, i: int) -> tuple[FloatArray, FloatArray]:
        """Host i's rows (A (m, 2), lb (m,)): pair rows, obstacle rows, the wall row last."""
        if not self.local:
            return self.A[i], self.lb[i]
        s, e = self.start[i], self.start[i + 1]
        return (
            np.concatenate([self.A_loc[s:e], self.obst_b[i], self.wall_b[i : i + 1]]),
            np.concatenate([self.lb_loc[s:e], self.obst_lb[i], self.wall_lb[i : i + 1]]),
        )

    def update(
        self, pairs: PairTerms, wall: WallTerms, obstacles: ObstacleTerms | None = None
    ) -> None:
        if self._for is pairs:
            return
        if self.local:
            self._update_local(pairs, wall, obstacles)
            return
        m = self.K.shape[1]
        M = 0 if obstacles is None else obstacles.a.shape[1]
        if M != self.M:
            self._allocate(M)
        self.A[:, :m] = pairs.b[self.K] * self.sign
        self.lb[:, :m] = -self.gamma * pairs.a[self.K]
        if M:
            assert obstacles is not None
            self.A[:, m : m + M] = obstacles.b
            self.lb[:, m : m + M] = -obstacles.a
        self.A[:, -1] = wall.b
        self.lb[:, -1] = -wall.a
        self._for = pairs

    def _update_local(
        self, pairs: PairTerms, wall: WallTerms, obstacles: ObstacleTerms | None
    ) -> None:
        n, E = self.n_agents, pairs.iu.size
        host = np.concatenate([pairs.iu, pairs.ju])
        k = np.concatenate([np.arange(E), np.arange(E)])
        sign = np.concatenate([np.ones(E), -np.ones(E)])
        order = np.argsort(host, kind="stable")  # by host, then by pair: the all-pairs order
        host, k, sign = host[order], k[order], sign[order]
        self.start = np.searchsorted(host, np.arange(n + 1))
        self.host_of_row = host
        self.A_loc = pairs.b[k] * sign[:, None]
        self.lb_loc = -self.gamma * pairs.a[k]
        if obstacles is None:
            self.obst_b, self.obst_lb = np.zeros((n, 0, 2)), np.zeros((n, 0))
        else:
            self.obst_b, self.obst_lb = obstacles.b, -obstacles.a
        self.wall_b, self.wall_lb = wall.b, -wall.a
        self._for = pairs


class HostOnlyAgent(LocalAgent):
    """On-board QP of agent i with only its own control as decision variable."""

    def __init__(
        self,
        i: int,
        n_agents: int,
        params: ArenaParams,
        solver: str,
        rows: HostOnlyRows,
        fallback: str = "least_infeasible",
        criterion: str = "sum_sq",
    ):
        super().__init__(i, n_agents, params, solver)
        self.rows = rows
        self.fallback = fallback
        self.criterion = criterion
        self.H = np.diag([1.0, 1.0, params.wall_weight])
        self.f = np.zeros(3)
        self.backend = get_backend(solver)
        self._allocate(n_agents)

    def _allocate(self, n_rows: int, n_obstacles: int = 0) -> None:
        """Row arrays for n_rows = pair rows (N - 1, or one per neighbour) + n_obstacles
        obstacle rows + the wall row (last)."""
        self._shape = (n_rows, n_obstacles)
        self.A = np.zeros((n_rows, 3))
        self.A[-1, 2] = 1.0  # the wall slack
        self.hard = np.ones(n_rows, dtype=bool)
        self.hard[-1] = False
        self.obstacle_rows = np.zeros(n_rows, dtype=bool)
        self.obstacle_rows[n_rows - 1 - n_obstacles : -1] = True  # after the pair rows

    def act(self, obs: LocalObservation) -> tuple[FloatArray, int, bool, float, float]:
        i, u0 = self.i, obs.u0_i
        self.rows.update(obs.pairs, obs.wall, obs.obstacles)
        A2, lb = self.rows.host(i)
        n_obst = 0 if obs.obstacles is None else obs.obstacles.a.shape[1]
        # rebuild on any change of (rows, obstacle rows): with a sensing radius the row count
        # alone can stay N while M of them become obstacle rows (N - M - 1 neighbours)
        if (A2.shape[0], n_obst) != self._shape:
            self._allocate(A2.shape[0], n_obst)
        # every row holds at u_i = u_0i (no slack): the nominal is the QP's solution
        if (A2 @ u0 - lb).min() >= 0.0:
            return u0, NOMINAL, False, 0.0, 0.0
        self.A[:, :2] = A2
        self.f[:2] = -u0
        x = self.backend(self.H, self.f, self.A, lb).solution
        if x is not None:
            return x[:2].copy(), QP, False, 0.0, max(float(x[2]), 0.0)
        return self.infeasible(lb, obs.state.v[i])

    def infeasible(
        self, lb: FloatArray, v_i: FloatArray
    ) -> tuple[FloatArray, int, bool, float, float]:
        """The fallback of :meth:`act` once the QP in ``self.A``, ``self.f``, ``lb`` found no
        solution: braking or the least-infeasible point (the batched runner calls it too)."""
        if self.fallback == "brake":  # Wang et al.'s alternative: brake when infeasible
            u = -self.params.lambda1 * v_i
            viol = float(max((lb - self.A[:, :2] @ u)[:-1].max(), 0.0))
            return u, BRAKE, True, viol, 0.0
        sol2, viol = least_infeasible(
            self.H, self.f, self.A, lb, self.solver, self.hard, self.obstacle_rows, self.criterion
        )
        x = sol2.solution
        if x is not None:
            return x[:2].copy(), LEAST_INFEASIBLE, viol > 1e-6, viol, max(float(x[2]), 0.0)
        return -self.params.lambda1 * v_i, BRAKE, True, float("inf"), 0.0


class DecentralizedFollower(DecentralizedFilter):
    """DF (eq. rQPd): each agent takes full responsibility for every pair."""

    display_name = "DF"
    equation = "rQPd"
    gamma = 1.0
    uses_neighbours = False  # its rows come from the pairs within the radius

    def __init__(
        self,
        params: ArenaParams | None = None,
        solver: str = "daqp",
        infeasible_fallback: str = "least_infeasible",
        sensing_radius: float = math.inf,
        least_infeasible: str = "sum_sq",
    ) -> None:
        super().__init__(params, solver, sensing_radius)
        self.least_infeasible = check_criterion(least_infeasible)
        if infeasible_fallback not in ("least_infeasible", "brake"):
            raise ValueError(
                "infeasible_fallback must be 'least_infeasible' (the paper's) or 'brake' "
                f"(u_i = -lambda1 v_i), got {infeasible_fallback!r}"
            )
        self.infeasible_fallback = infeasible_fallback

    def reset(self, n_agents: int) -> None:
        self._rows = HostOnlyRows(n_agents, self.gamma, self.local) if n_agents > 0 else None
        super().reset(n_agents)

    def certain_nominal(
        self,
        u_nom: FloatArray,
        pairs: PairTerms,
        wall: WallTerms,
        obstacles: ObstacleTerms | None,
    ) -> NDArray[np.bool_] | None:
        if self._rows is None:
            return None
        self._rows.update(pairs, wall, obstacles)
        return self._rows.certain_nominal(u_nom)

    def make_agent(self, i: int, n_agents: int) -> LocalAgent:
        if self._rows is None:  # pragma: no cover - reset(0) makes no agents
            raise RuntimeError("reset(n_agents) must be called before make_agent")
        return HostOnlyAgent(
            i,
            n_agents,
            self.params,
            self.solver,
            self._rows,
            self.infeasible_fallback,
            self.least_infeasible,
        )


class DecentralizedReciprocal(DecentralizedFollower):
    """DR (eq. rQPr): each agent takes half the responsibility (1/2 a_ij)."""

    display_name = "DR"
    equation = "rQPr"
    gamma = 0.5
