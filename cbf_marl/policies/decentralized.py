"""Host-only decentralized policies: Decentralized Follower (eq. rQPd) and Reciprocal (eq. rQPr).

Agent i decides only its own control:

    min_{u_i}  |u_i - u_0i|^2 + rho s_i^2
    s.t.       gamma a_ij + b_ij u_i >= 0        for all j != i
               a_w,i + b_w,i u_i + s_i >= 0      (soft wall)

with gamma = 1 (DF: full responsibility) or gamma = 1/2 (DR: half responsibility). Neither QP
is guaranteed feasible; when infeasible the least-infeasible control is applied and flagged
(paper Sec. V: "the QP solver ... was configured to return the least infeasible solution").
"""

from __future__ import annotations

import numpy as np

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
)
from cbf_marl.qp import get_backend, solve_least_infeasible


class HostOnlyAgent(LocalAgent):
    """On-board QP of agent i with only its own control as decision variable."""

    def __init__(self, i: int, n_agents: int, params: ArenaParams, solver: str, gamma: float):
        super().__init__(i, n_agents, params, solver)
        from cbf_marl.barriers import pair_index

        self.gamma = gamma
        iu, ju = pair_index(n_agents)
        self.k = np.flatnonzero((iu == i) | (ju == i))  # pairs that involve i
        # b_ij = 2 xi_ij = +b_k when i is the first index of pair k, -b_k otherwise
        self.sign = np.where(iu[self.k] == i, 1.0, -1.0)
        m = self.k.size
        self.H = np.diag([1.0, 1.0, params.wall_weight])
        self.A = np.zeros((m + 1, 3))
        self.A[m, 2] = 1.0
        self.lb = np.zeros(m + 1)
        self.f = np.zeros(3)
        self.hard = np.ones(m + 1, dtype=bool)
        self.hard[m] = False
        self.backend = get_backend(solver)

    def act(self, obs: LocalObservation) -> tuple[FloatArray, int, bool, float, float]:
        i, u0 = self.i, obs.u0_i
        a = self.gamma * obs.pairs.a[self.k]
        b = obs.pairs.b[self.k] * self.sign[:, None]
        aw, bw = obs.wall.a[i], obs.wall.b[i]
        # nominal safe for this agent's own constraints: it is the QP's solution
        bu0 = b[:, 0] * u0[0] + b[:, 1] * u0[1]  # (no BLAS for tiny products)
        if (a.size == 0 or (a + bu0).min() >= 0.0) and aw + bw[0] * u0[0] + bw[1] * u0[1] >= 0.0:
            return u0, NOMINAL, False, 0.0, 0.0
        m = self.k.size
        self.A[:m, :2] = b
        self.A[m, :2] = bw
        self.lb[:m] = -a
        self.lb[m] = -aw
        self.f[:2] = -u0
        sol = self.backend(self.H, self.f, self.A, self.lb)
        if sol.found:
            return sol.x[:2].copy(), QP, False, 0.0, max(float(sol.x[2]), 0.0)
        sol2, viol = solve_least_infeasible(self.H, self.f, self.A, self.lb, self.solver, self.hard)
        if sol2.found:
            return (
                sol2.x[:2].copy(),
                LEAST_INFEASIBLE,
                viol > 1e-6,
                viol,
                max(float(sol2.x[2]), 0.0),
            )
        v_i = obs.state.v[i]
        return -self.params.lambda1 * v_i, BRAKE, True, float("inf"), 0.0


class DecentralizedFollower(DecentralizedFilter):
    """DF (eq. rQPd): each agent takes full responsibility for every pair."""

    name = "df"
    display_name = "DF"
    equation = "rQPd"
    gamma = 1.0

    def make_agent(self, i: int, n_agents: int) -> LocalAgent:
        return HostOnlyAgent(i, n_agents, self.params, self.solver, self.gamma)


class DecentralizedReciprocal(DecentralizedFollower):
    """DR (eq. rQPr): each agent takes half the responsibility (1/2 a_ij)."""

    name = "dr"
    display_name = "DR"
    equation = "rQPr"
    gamma = 0.5
