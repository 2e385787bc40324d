"""Complete Constraint Set 2 (paper eq. rQPccs): agent i decides everyone's control, with
zeros in place of the unknown nominal controls u_0j.

    min_{u_i1..u_iN}  sum_j |u_ij|^2 + rho sum_j s_j^2
    s.t.  a_ij + 2 b_ij u_0i + b_ij (u_ii - u_ij) >= 0          for j != i
          a_jk + b_jk (u_ij - u_ik) >= 0                        for j, k != i, j != k
          wall rows (soft), see below

and agent i applies u_i = u_ii* + u_0i. Always feasible (Proposition 1).

Wall rows (the paper is silent): the host's own row acts on its applied control
u_ii + u_0i; by default the copy also carries every other agent's wall row on u_ij
(``others_wall=True``): the host assumes the others respect the arena too. These copied wall
rows are this package's choice, beyond eq. rQPccs (which has agent-agent rows only). Measured
on Table I (100 trials, seed 0; ``python scripts/deviations.py``, docs/results/deviations.md,
variant ``own_wall_only``): with them CCS2's h_min is -2.384, with the host's own wall row
only -3.096 (t_max 31.85 s vs 32.75 s); ``others_wall=False`` gives the latter. Static obstacle
rows (hard, always for every agent) take the same offsets: the host's on u_ii + u_0i, the
copies' on u_ij.
"""

from __future__ import annotations

import math

import numpy as np

from cbf_marl.params import ArenaParams
from cbf_marl.policies.base import (
    BRAKE,
    FloatArray,
    IntArray,
    LocalAgent,
    LocalObservation,
    PublicState,
)
from cbf_marl.policies.hostrows import HostRows
from cbf_marl.policies.hosts import HostAnswers
from cbf_marl.policies.joint import JointAgent, JointHostFilter, JointLayout


class CCS2Agent(JointAgent):
    def __init__(
        self, i: int, n_agents: int, params: ArenaParams, solver: str, layout: JointLayout
    ):
        super().__init__(i, n_agents, params, solver, layout)
        self.zref = np.zeros((n_agents, 2))
        self.c = np.zeros((n_agents, 2))
        self.cw = np.zeros((n_agents, 2))

    def act(self, obs: LocalObservation) -> tuple[FloatArray, int, bool, float, float]:
        i, u0 = self.i, obs.u0_i
        self.c[i] = 2.0 * u0  # the "x 2" multiplier of eq. rQPccs
        self.cw[i] = u0  # the host's wall row acts on its applied u_ii + u_0i
        z, slack, status, infeasible, viol = self.solve_joint(obs, self.zref, self.c, self.cw)
        if status == BRAKE:
            return -self.params.lambda1 * obs.state.v[i], status, True, viol, 0.0
        return z[i] + u0, status, infeasible, viol, float(slack[i])


class CCS2(JointHostFilter):
    """CCS2 (eq. rQPccs). Option ``others_wall`` (default True): include other agents' walls."""

    display_name = "CCS2"
    equation = "rQPccs"

    def __init__(
        self,
        params: ArenaParams | None = None,
        solver: str = "daqp",
        others_wall: bool = True,
        sensing_radius: float = math.inf,
    ):
        super().__init__(params, solver, sensing_radius)
        self.others_wall = bool(others_wall)

    def joint_ok(self) -> bool:
        return True

    def host_centres(
        self, state: PublicState, R: HostRows, own: IntArray, u0e: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """CCS2Agent.act for every host at once: zref = 0, c = 2 u_0i, cw = u_0i at (i, i)."""
        return np.zeros_like(u0e), 2.0 * u0e, u0e

    def host_controls(
        self, state: PublicState, R: HostRows, own: IntArray, u0e: FloatArray, ans: HostAnswers
    ) -> FloatArray:
        u = ans.z[own] + u0e[own]
        brake = ans.status == BRAKE
        u[brake] = -self.params.lambda1 * state.v[brake]
        return u

    def make_agent(self, i: int, n_agents: int) -> LocalAgent:
        return CCS2Agent(i, n_agents, self.params, self.solver, self.layout(i, n_agents))
