"""Predictor-Corrector for Collision Avoidance (paper eq. rQPp and hatwj).

Agent i decides everyone's control and corrects its copies u_ij by the estimated mismatch
w_hat_j between what agent j actually applied and what i computed for it:

    min_{u_i1..u_iN}  |u_ii - u_0i|^2 + sum_{j != i} |u_ij|^2 + rho sum_j s_j^2
    s.t.  a_ij + b_ij (u_ii - u_ij - w_hat_j) >= 0                      for j != i
          a_jk + b_jk (u_ij + w_hat_j - u_ik - w_hat_k) >= 0            for j, k != i
          wall rows (soft) and static-obstacle rows (hard) on u_ii and on u_ij + w_hat_j

    w_hat_j = u_j - u*_ij                                               (eq. hatwj)

and agent i applies u_i = u_ii*. The static loop between the QP and eq. hatwj is broken by
either

* ``lowpass_tau=None`` (``pcca``): the previous sample, w_hat_j(k) = u_j(k-1) - u*_ij(k-1); or
* ``lowpass_tau=0.2`` (``pcca_lpf``): a first-order low-pass filter with time constant tau,
  discretised exactly (zero-order hold) at dt: w(k) = w(k-1) + alpha (e(k-1) - w(k-1)),
  alpha = 1 - exp(-dt / tau), where e(k-1) = u_j(k-1) - u*_ij(k-1).

Filter start (``lowpass_init``): at k = 0 nothing has been measured and w_hat = 0 for both.
``"first"`` (default) seeds the filter state with the first measured error, w(1) = e(0), then
filters; ``"zero"`` starts the filter from w(0) = 0, so it needs ~tau to catch up with the large
initial mismatch of the first samples (agents accelerate hard at t = 0). docs/deviations.md
measures both.

Wall rows: as for CCS2, ``others_wall=True`` (default) keeps the other agents' wall rows in the
copies, this package's choice beyond eq. rQPp (agent-agent rows only). Measured on Table I
(100 trials, seed 0; ``python scripts/deviations.py``, docs/results/deviations.md, variant
``own_wall_only``): h_min -0.066 with them vs -0.287 without for PCCA, -0.164 vs -1.299 for
PCCA_0.2 (t_max 23.85 s vs 27.25 s for PCCA); ``others_wall=False`` drops them.
The others' applied accelerations u_j(k-1) come from the public state (``a_prev``): PCCA
assumes they are measured (paper Sec. V). ``accel_source="velocity_diff"`` instead estimates
them from the agent's own velocity measurements, (v_j(k) - v_j(k-1)) / dt, optionally
low-pass filtered with time constant ``accel_tau`` (the paper's suggestion: "differentiation
or lead filtering"); with noisy sensing (``make_policy(..., vel_noise=...)``) this degrades.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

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


class PCCAAgent(JointAgent):
    def __init__(
        self,
        i: int,
        n_agents: int,
        params: ArenaParams,
        solver: str,
        lowpass_tau: float | None,
        lowpass_init: str,
        layout: JointLayout,
        accel_source: str = "measured",
        accel_tau: float | None = None,
    ):
        super().__init__(i, n_agents, params, solver, layout)
        self.accel_source = accel_source
        self.beta = None if accel_tau is None else 1.0 - math.exp(-params.dt / accel_tau)
        self.v_prev: FloatArray | None = None
        self.a_est = np.zeros((n_agents, 2))
        self.alpha = None if lowpass_tau is None else 1.0 - math.exp(-params.dt / lowpass_tau)
        self.lowpass_init = lowpass_init
        self.zref = np.zeros((n_agents, 2))
        self.w_hat = np.zeros((n_agents, 2))  # w_hat_j; row i stays 0
        self.u_star = np.zeros((n_agents, 2))  # u*_ij of the previous sample
        self.k = 0  # samples seen
        self.lambda1 = params.lambda1

    #: the filter's memory of every host when it solves them together (PCCA.host_centres)
    bank: HostBank | None = None

    def prediction(self, j: int) -> tuple[FloatArray, FloatArray]:
        """What this host believes of agent j after its last solve: its copy u*_ij and the
        correction w_hat_j (eq. hatwj); u*_ij + w_hat_j is the acceleration it predicts j applies
        (read it from ``run_trial(..., on_step=...)``, ``info.filter.agents[i]``)."""
        if self.bank is not None:
            return self.bank.prediction(self.i, j)
        return self.u_star[j].copy(), self.w_hat[j].copy()

    def act(self, obs: LocalObservation) -> tuple[FloatArray, int, bool, float, float]:
        i = self.i
        if self.accel_source == "measured":
            a_meas = obs.state.a_prev  # the paper assumes the others' accelerations are measured
        else:  # differentiate the (possibly noisy) velocities: exact under ZOH without noise
            v = obs.state.v
            if self.v_prev is not None:
                a_raw = (v - self.v_prev) / self.params.dt
                if self.beta is None or self.k == 1:
                    self.a_est[:] = a_raw
                else:
                    self.a_est += self.beta * (a_raw - self.a_est)
            self.v_prev = v.copy()
            a_meas = self.a_est
        if self.k > 0:
            e = a_meas - self.u_star  # eq. hatwj, one sample late
            if self.alpha is None or (self.k == 1 and self.lowpass_init == "first"):
                self.w_hat[:] = e
            else:
                self.w_hat += self.alpha * (e - self.w_hat)
            self.w_hat[i] = 0.0
        self.k += 1
        self.zref[i] = obs.u0_i
        z, slack, status, infeasible, viol = self.solve_joint(
            obs, self.zref, self.w_hat, self.w_hat
        )
        if status == BRAKE:
            self.u_star[:] = -self.lambda1 * obs.state.v
            return self.u_star[i].copy(), status, True, viol, 0.0
        self.u_star[:] = z
        return z[i].copy(), status, infeasible, viol, float(slack[i])


class HostBank:
    """Every PCCA host's memory when the filter solves all hosts together: u*_ij and w_hat_j
    (eq. hatwj) at the entries (i, j) of the last sample, keyed i N + j (sorted). Outside its
    entries host i's copy is its cost centre, u*_ij = 0 (as ``PCCAAgent``'s dense arrays), and
    a host that braked holds u*_i. = -lambda1 v (every j)."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.k = 0
        empty = np.zeros((0, 2))
        self.keys, self.u_star, self.w_hat = np.zeros(0, dtype=np.int64), empty, empty
        self.brake: dict[int, FloatArray] = {}
        self.a_meas = np.zeros((n, 2))
        self.before: tuple[NDArray[np.int64], FloatArray, dict[int, FloatArray]] = (
            self.keys, empty, {}
        )

    @staticmethod
    def lookup(
        keys: NDArray[np.int64],
        held: NDArray[np.int64],
        values: FloatArray,
        brake: dict[int, FloatArray],
        n: int,
    ) -> FloatArray:
        """Values at ``keys`` (i N + j) from the sorted ``held`` ones; 0 elsewhere, a braked
        host's row everywhere."""
        out = np.zeros((keys.size, 2))
        if held.size:
            idx = np.minimum(np.searchsorted(held, keys), held.size - 1)
            hit = held[idx] == keys
            out[hit] = values[idx[hit]]
        for h, row in brake.items():
            sel = keys // n == h
            out[sel] = row[keys[sel] % n]
        return out

    def prediction(self, i: int, j: int) -> tuple[FloatArray, FloatArray]:
        key = np.array([i * self.n + j], dtype=np.int64)
        u = self.lookup(key, self.keys, self.u_star, self.brake, self.n)[0]
        w = self.lookup(key, self.keys, self.w_hat, {}, self.n)[0]
        if not np.isin(key, self.keys)[0] and self.k > 1 and i != j:  # not a neighbour of i:
            held, before, brake = self.before  # w_hat_j = a_j - u*_ij(k-1), one sample late
            w = self.a_meas[j] - self.lookup(key, held, before, brake, self.n)[0]
        return u, w


class PCCA(JointHostFilter):
    """PCCA with a one-sample delay (``lowpass_tau=None``) or a low-pass filter."""

    display_name = "PCCA"
    equation = "rQPp"
    default_tau: float | None = None

    def __init__(
        self,
        params: ArenaParams | None = None,
        solver: str = "daqp",
        lowpass_tau: float | None = "default",  # type: ignore[assignment]
        lowpass_init: str = "first",
        others_wall: bool = True,
        accel_source: str = "measured",
        accel_tau: float | None = None,
        sensing_radius: float = math.inf,
    ):
        super().__init__(params, solver, sensing_radius)
        if accel_source not in ("measured", "velocity_diff"):
            raise ValueError(
                f"accel_source must be 'measured' or 'velocity_diff', got {accel_source!r}"
            )
        if accel_tau is not None and not (isinstance(accel_tau, (int, float)) and accel_tau > 0):
            raise ValueError(f"accel_tau must be None or > 0 seconds, got {accel_tau!r}")
        self.accel_source = accel_source
        self.accel_tau = accel_tau
        tau = self.default_tau if lowpass_tau == "default" else lowpass_tau
        if tau is not None and (not isinstance(tau, (int, float)) or not tau > 0):
            raise ValueError(f"lowpass_tau must be None or > 0 seconds, got {tau!r}")
        if lowpass_init not in ("first", "zero"):
            raise ValueError(f"lowpass_init must be 'first' or 'zero', got {lowpass_init!r}")
        self.lowpass_tau = tau
        self.lowpass_init = lowpass_init
        self.others_wall = bool(others_wall)

    def joint_ok(self) -> bool:
        # the joint path keeps each host's memory at its entries only: the low-pass filter's
        # state outside them needs every (i, j), so with a radius it keeps the per-host loop
        return self.accel_source == "measured" and (self.lowpass_tau is None or not self.local)

    def reset(self, n_agents: int) -> None:
        super().reset(n_agents)
        self._bank = HostBank(n_agents)

    def host_centres(
        self, state: PublicState, R: HostRows, own: IntArray, u0e: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """PCCAAgent.act for every host at once: zref = u_0i at (i, i), 0 elsewhere; c = cw =
        w_hat (eq. hatwj, one sample late; the same floats as the per-host loop)."""
        B, tau = self._bank, self.lowpass_tau
        if B.k == 0:  # the agents answer prediction() from the filter's memory now
            for a in self.agents:
                if isinstance(a, PCCAAgent):
                    a.bank = B
        keys = R.ent_host.astype(np.int64) * B.n + R.ent_agent
        a_meas = state.a_prev  # the paper assumes the others' accelerations are measured
        if B.k == 0:
            w = np.zeros((keys.size, 2))
        else:
            e = a_meas[R.ent_agent] - B.lookup(keys, B.keys, B.u_star, B.brake, B.n)
            alpha = None if tau is None else 1.0 - math.exp(-self.params.dt / tau)  # as PCCAAgent
            if alpha is None or (B.k == 1 and self.lowpass_init == "first"):
                w = e
            else:  # all pairs: every (i, j) is an entry at every sample
                w = B.lookup(keys, B.keys, B.w_hat, {}, B.n)
                w += alpha * (e - w)
            w[own] = 0.0
        B.k += 1
        B.before = (B.keys, B.u_star, B.brake)
        B.keys, B.w_hat, B.a_meas = keys, w, np.array(a_meas, dtype=float)
        return u0e, w, w

    def host_controls(
        self, state: PublicState, R: HostRows, own: IntArray, u0e: FloatArray, ans: HostAnswers
    ) -> FloatArray:
        B = self._bank
        B.u_star, B.brake = ans.z, {}
        u = ans.z[own].copy()
        for h in np.flatnonzero(ans.status == BRAKE).tolist():
            B.brake[h] = -self.params.lambda1 * state.v
            u[h] = B.brake[h][h]
        return u

    def make_agent(self, i: int, n_agents: int) -> LocalAgent:
        return PCCAAgent(
            i,
            n_agents,
            self.params,
            self.solver,
            self.lowpass_tau,
            self.lowpass_init,
            self.layout(i, n_agents),
            self.accel_source,
            self.accel_tau,
        )


class PCCALowPass(PCCA):
    """PCCA_0.2: w_hat low-pass filtered with time constant 0.2 s."""

    display_name = "PCCA_0.2"
    default_tau = 0.2
