"""Centralized policy (paper eq. rQPc): one QP over every agent's control.

    min_{u_1..u_N}  sum_i |u_i - u_0i|^2 + rho sum_i s_i^2
    s.t.            a_ij + b_ij (u_i - u_j) >= 0        for all i < j      (eq. h_constr)
                    a_w,i + b_w,i u_i + s_i >= 0        for all i          (soft wall)
                    a_ik + b_ik u_i >= 0                for all i, obstacles k

Needs every agent's nominal control, i.e. communication; feasible in C* (Proposition 1).
"""

from __future__ import annotations

import numpy as np

from cbf_marl.policies.base import (
    BRAKE,
    FilterResult,
    FloatArray,
    JointLayout,
    JointQP,
    PublicState,
    SafetyFilter,
)


class Centralized(SafetyFilter):
    name = "centralized"
    display_name = "Central"
    decentralized = False
    equation = "rQPc"

    def reset(self, n_agents: int) -> None:
        super().reset(n_agents)
        layout = JointLayout(n_agents, np.arange(n_agents), self.params.wall_weight)
        self.qp = JointQP(layout, self.solver)
        self._zero = np.zeros((n_agents, 2))

    def __call__(self, state: PublicState, u_nom: FloatArray) -> FilterResult:
        u_nom = self._check(state, u_nom)
        pairs, wall = self.terms(state)
        z, slack, status, infeasible, viol = self.qp.solve(
            pairs, wall, u_nom, self._zero, self._zero, self.obstacle_terms(state)
        )
        n = state.n_agents
        u = -self.params.lambda1 * state.v if status == BRAKE else z
        return FilterResult(
            u=np.array(u, dtype=float),
            status=np.full(n, status, np.int8),
            infeasible=np.full(n, infeasible),
            violation=np.full(n, viol),
            wall_slack=slack,
        )
