"""Centralized policy (paper eq. rQPc): one QP over every agent's control.

    min_{u_1..u_N}  sum_i |u_i - u_0i|^2 + rho sum_i s_i^2
    s.t.            a_ij + b_ij (u_i - u_j) >= 0        for all i < j      (eq. h_constr)
                    a_w,i + b_w,i u_i + s_i >= 0        for all i          (soft wall)
                    a_ik + b_ik u_i >= 0                for all i, obstacles k

Needs every agent's nominal control, i.e. communication; feasible in C* (Proposition 1).
With a finite ``sensing_radius`` only the pairs within it are rows; the joint QP is then solved
by independent blocks (the same optimum to solver tolerance) (:mod:`cbf_marl.policies.rows`).
"""

from __future__ import annotations

import numpy as np

from cbf_marl.policies.base import BRAKE, FilterResult, FloatArray, PublicState, SafetyFilter
from cbf_marl.policies.joint import JointLayout, JointQP, joint_rows
from cbf_marl.policies.rows import solve_rows


class Centralized(SafetyFilter):
    display_name = "Central"
    decentralized = False
    equation = "rQPc"

    def reset(self, n_agents: int) -> None:
        super().reset(n_agents)
        layout = JointLayout(n_agents, np.arange(n_agents), self.params.wall_weight)
        self.qp = JointQP(layout, self.solver)
        self._zero = np.zeros((n_agents, 2))
        self._warm_keys = np.zeros(0, dtype=np.intp)  # pair keys i N + j active last step
        self._warm_a = np.zeros(0, dtype=bool)  # agent rows active last step

    def __call__(self, state: PublicState, u_nom: FloatArray) -> FilterResult:
        u_nom = self._check(state, u_nom)
        pairs, wall = self.terms(state)
        obst = self.obstacle_terms(state)
        if self.local:  # the pairs within the sensing radius, solved by independent blocks
            rows = joint_rows(
                pairs, wall, np.arange(self.n_agents), self.params.wall_weight, obstacles=obst
            )
            # warm start keyed by pair: the pairs (and agent rows) active at the last answer
            # start this step's working set (same optimum to solver tolerance; fewer rounds)
            keys = rows.pair_i * self.n_agents + rows.pair_j
            warm = {"p": np.isin(keys, self._warm_keys), "a": self._warm_a}
            if warm["a"].size != rows.agent_j.size:
                warm["a"] = np.zeros(rows.agent_j.size, dtype=bool)
            z, slack, status, infeasible, viol = solve_rows(
                rows, u_nom, self._zero, self._zero, self.qp.backend, self.solver, warm
            )
            self._warm_keys = keys[warm["p"]] if warm else self._warm_keys[:0]
            self._warm_a = warm.get("a", self._warm_a[:0])
        else:
            z, slack, status, infeasible, viol = self.qp.solve(
                pairs, wall, u_nom, self._zero, self._zero, obst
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
