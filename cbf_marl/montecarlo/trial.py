"""Trials: one closed-loop simulation of a policy on a scenario (paper Sec. V).

``run_trial`` is a lean array loop (no PettingZoo dicts) over the very same pieces the env uses:
:func:`cbf_marl.dynamics.step`, the env's acceleration clipping, and
:func:`cbf_marl.metrics.agents_converged`. ``tests/test_shield.py`` checks that it produces
the same trajectory as stepping the env through the shield.

``on_step`` sees every filter call (:class:`StepInfo`: the public state, the nominal controls,
the filter's result and the wall time of the call) without wrapping the filter.

Trial semantics: up to ``params.horizon`` seconds; converged when every agent is within
``goal_pos_tol`` of its goal with speed below ``goal_vel_tol``, and the trial stops there.
``h_min`` is min over pairs and samples of |xi_ij|^2 - (2 r0)^2, the initial instant included;
``h_obs_min`` the same over agents and static obstacles of |p_i - c_k|^2 - (r0 + rho_k)^2 (+inf
without obstacles).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray
from threadpoolctl import threadpool_limits

from cbf_marl.barriers import obstacle_h, pair_h
from cbf_marl.dynamics import clip_accel
from cbf_marl.dynamics import step as zoh_step
from cbf_marl.metrics import agents_converged
from cbf_marl.montecarlo.outcomes import trajectory_extras
from cbf_marl.neighbors import min_pair_h_below
from cbf_marl.params import ArenaParams
from cbf_marl.policies import SafetyFilter, make_policy
from cbf_marl.policies.base import LEAST_INFEASIBLE, NOMINAL, FilterResult, PublicState
from cbf_marl.policies.nominal import NominalController, make_nominal, reset_nominal
from cbf_marl.scenarios import Scenario

FloatArray = NDArray[np.float64]


class StepInfo(NamedTuple):
    """What ``run_trial(..., on_step=f)`` hands ``f`` after every filter call.

    Attributes:
        state: the public state the filter saw (``state.step`` is the sample index k).
        u_nominal: every agent's nominal control u_0, shape (n_agents, 2).
        result: the filter's output (before the env's acceleration clip).
        filter: the filter itself (its agents' memory after this call).
        seconds: wall time of the filter call.
    """

    state: PublicState
    u_nominal: FloatArray
    result: FilterResult
    filter: SafetyFilter
    seconds: float


#: fields of a result dict (:func:`result_dict`; the cache stores these per trial)
RESULT_FIELDS: tuple[str, ...] = (
    "converge_time",
    "h_min",
    "infeasible",
    "steps",
    "n_infeasible_steps",
    "n_least_infeasible",
    "collided",
    "n_clipped",
    "max_accel_used",
    "max_wall_slack",
    "infeasible_per_agent",
    "time_to_goal",
    "path_length",
    "h_min_after_start",
    "h_obs_min",
    "n_deadlock_active",
    "pair_h_min",
    "final_speed",
    "final_dist",
)


#: the type of ``run_trial``'s ``on_step`` hook
StepHook = Callable[[StepInfo], None]


@dataclass
class TrialResult:
    """Outcome of one trial.

    Attributes:
        policy: registry key of the filter.
        converge_time: seconds until every agent converged, or None (not within the horizon).
        h_min: min over pairs and time of |xi_ij|^2 - (2 r0)^2 (true size, initial instant in).
        infeasible: any QP of the trial infeasible (any agent, any sample).
        steps: samples simulated.
        n_infeasible_steps: samples at which at least one agent's QP was infeasible.
        n_least_infeasible: agent-samples that applied a least-infeasible or braking control.
        infeasible_per_agent: per agent, the number of samples its QP was infeasible.
        h_min_after_start: h_min over the samples after the initial instant (t > 0).
        collided: h_min < 0.
        n_clipped: agent-samples whose control exceeded ``max_accel`` and was clipped.
        max_accel_used: largest |u| component the filter asked for.
        max_wall_slack: largest wall slack s_i over the trial.
        h_obs_min: min over time, agents and obstacles k of |p_i - c_k|^2 - (r0 + rho_k)^2
            (+inf when the scenario has no obstacles).
        n_deadlock_active: agent-samples at which the filter's deadlock resolution rotated the
            nominal (0 without ``deadlock_resolution``).
        time_to_goal: per agent, first time it was converged (None if never), shape (n_agents,).
        path_length: per agent distance travelled, shape (n_agents,).
        p, v, u: trajectory (steps+1, N, 2), (steps+1, N, 2), (steps, N, 2) when recorded.
    """

    policy: str
    converge_time: float | None
    h_min: float
    infeasible: bool
    steps: int
    n_infeasible_steps: int = 0
    n_least_infeasible: int = 0
    infeasible_per_agent: list[int] = field(default_factory=list)
    h_min_after_start: float = float("inf")
    collided: bool = False
    n_clipped: int = 0
    max_accel_used: float = 0.0
    max_wall_slack: float = 0.0
    h_obs_min: float = float("inf")
    n_deadlock_active: int = 0
    time_to_goal: list[float | None] = field(default_factory=list)
    path_length: list[float] = field(default_factory=list)
    scenario: Scenario | None = None
    p: FloatArray | None = None
    v: FloatArray | None = None
    u: FloatArray | None = None

    @property
    def converged(self) -> bool:
        return self.converge_time is not None

    def trajectory(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(p, v, u) of a recorded trial; ValueError when it was run with ``record=False``."""
        if self.p is None or self.v is None or self.u is None:
            raise ValueError("the trial was not recorded: run_trial(..., record=True)")
        return self.p, self.v, self.u

    def summary(self) -> dict[str, Any]:
        """The scalar fields, for tables and records."""
        return {
            "policy": self.policy,
            "converge_time": self.converge_time,
            "h_min": self.h_min,
            "infeasible": self.infeasible,
            "steps": self.steps,
            "n_infeasible_steps": self.n_infeasible_steps,
            "collided": self.collided,
            "n_clipped": self.n_clipped,
            "max_accel_used": self.max_accel_used,
            "max_wall_slack": self.max_wall_slack,
        }


def _single_threaded_blas() -> threadpool_limits:
    """A context with BLAS limited to one thread.

    The per-sample linear algebra is tiny; idle OpenBLAS threads that spin after a call compete
    with the simulation for the cores (measured: about 2x slower wall time on 2 cores).
    """
    return threadpool_limits(limits=1, user_api="blas")


def run_trial(
    policy: str | SafetyFilter,
    scenario: Scenario,
    params: ArenaParams | None = None,
    nominal: str | NominalController = "lqr",
    record: bool = True,
    max_steps: int | None = None,
    on_step: StepHook | None = None,
    **policy_options: Any,
) -> TrialResult:
    """Simulate one trial of ``policy`` on ``scenario``.

    Args:
        policy: a registry key (``"centralized"``, ``"df"``, ``"dr"``, ``"ccs2"``, ``"pcca"``,
            ``"pcca_lpf"``, or ``"none"`` for no filter) or a SafetyFilter instance.
        scenario: starts and goals; the number of agents comes from it.
        params: arena/controller parameters (default: the paper's with the scenario's arena,
            :meth:`Scenario.default_params`); ``n_agents`` is overridden by the scenario's.
        nominal: ``"lqr"``, ``"path"``, ``"orca"``, ``"rl:PATH"`` (a trained SB3 model) or a
            NominalController (:func:`cbf_marl.policies.nominal.make_nominal`).
        record: keep the trajectory (p, v, u).
        max_steps: stop after this many samples (default: the horizon, ``params.max_cycles``).
        on_step: called with a :class:`StepInfo` after every filter call (diagnostics,
            timing); it must not change the arrays it is given.
        **policy_options: passed to the policy, e.g. ``lowpass_tau=0.1``.
    """
    if not isinstance(scenario, Scenario):
        raise ValueError(f"scenario must be a cbf_marl.scenarios.Scenario, got {type(scenario)}")
    if params is None:
        params = scenario.default_params()
    n = scenario.n_agents
    if params.n_agents != n:
        params = replace(params, n_agents=n)
    scenario.validate(params)
    if isinstance(policy, SafetyFilter):
        if policy_options:
            raise ValueError("policy_options are only accepted with a policy name")
        filt = policy
    else:
        filt = make_policy(policy, params, **policy_options)
    nom = make_nominal(nominal, params)
    horizon = params.max_cycles if max_steps is None else int(max_steps)
    if horizon < 0:
        raise ValueError(f"max_steps must be >= 0, got {max_steps!r}")

    with _single_threaded_blas():
        return _simulate(filt, nom, scenario, params, horizon, record, on_step)


def _simulate(
    filt: SafetyFilter,
    nom: NominalController,
    scenario: Scenario,
    params: ArenaParams,
    horizon: int,
    record: bool,
    on_step: StepHook | None = None,
) -> TrialResult:
    n = scenario.n_agents
    goals = scenario.goals
    p = scenario.starts.copy()
    v = scenario.velocities.copy()
    a_prev = np.zeros((n, 2))
    filt.reset(n)
    set_goals = getattr(filt.deadlock, "set_goals", None)
    if set_goals is not None:  # the bottleneck protocol: agent i's own goal (row i only)
        set_goals(goals)
    reset_nominal(nom, goals, scenario.obstacles)
    dt, umax, true_r_sq = params.dt, params.max_accel, params.true_r_sq

    h_min = float(np.min(pair_h(p, true_r_sq))) if n > 1 else float("inf")
    obstacles = scenario.obstacles
    r0 = params.agent_radius
    h_obs = float(obstacle_h(p, obstacles, r0).min()) if len(obstacles) else float("inf")
    h_after = float("inf")
    ps: list[FloatArray] = [p]  # the trajectory, kept when ``record``
    vs: list[FloatArray] = [v]
    us: list[FloatArray] = []
    t_goal = np.full(n, np.nan)
    path = np.zeros(n)
    n_inf_steps = n_li = n_clip = 0
    inf_agent = np.zeros(n, dtype=int)
    u_max_used = slack_max = 0.0
    any_inf = False
    converge_time: float | None = None
    k = 0
    while True:
        conv = agents_converged(p, v, goals, params)
        newly = conv & np.isnan(t_goal)
        if newly.any():
            t_goal[newly] = k * dt
        if conv.all():
            converge_time = k * dt
            break
        if k >= horizon:
            break
        u0 = nom(p, v, a_prev)
        if on_step is None:
            res = filt(PublicState(p, v, a_prev, k, obstacles), u0)
        else:
            state = PublicState(p, v, a_prev, k, obstacles)
            t0 = time.perf_counter()
            res = filt(state, u0)
            on_step(StepInfo(state, u0, res, filt, time.perf_counter() - t0))
        st = res.status.max()
        if st >= LEAST_INFEASIBLE:
            n_li += int(np.count_nonzero(res.status >= LEAST_INFEASIBLE))
            if res.infeasible.any():
                any_inf = True
                n_inf_steps += 1
                inf_agent += res.infeasible
        if st > NOMINAL:  # a QP was solved: the wall slack may be non-zero
            slack_max = max(slack_max, float(res.wall_slack.max()))
        u = res.u
        u_abs = float(np.abs(u).max())
        if u_abs > u_max_used:
            u_max_used = u_abs
        if u_abs > umax:  # the env's action box (same clipping as ArenaEnv)
            u, clipped = clip_accel(u, umax)
            n_clip += int(clipped.sum())
        p_next, v = zoh_step(p, v, u, dt)
        dp = p_next - p
        path += np.sqrt(np.add.reduce(dp * dp, axis=1))
        p = p_next
        a_prev = u
        if n > 1:
            # only a pair below the running minimum can change it (exact; a k-d tree at large N)
            h = min_pair_h_below(p, true_r_sq, h_after)
            if h < h_after:
                h_after = h
                if h < h_min:
                    h_min = h
        if len(obstacles):
            h_obs = min(h_obs, float(obstacle_h(p, obstacles, r0).min()))
        k += 1
        if record:
            ps.append(p)
            vs.append(v)
            us.append(u)

    return TrialResult(
        policy=filt.name,
        converge_time=converge_time,
        h_min=h_min,
        infeasible=any_inf,
        steps=k,
        n_infeasible_steps=n_inf_steps,
        n_least_infeasible=n_li,
        infeasible_per_agent=inf_agent.tolist(),
        h_min_after_start=h_after,
        collided=h_min < 0.0,
        n_clipped=n_clip,
        max_accel_used=u_max_used,
        max_wall_slack=slack_max,
        h_obs_min=h_obs,
        n_deadlock_active=0 if filt.deadlock is None else filt.deadlock.n_active,
        time_to_goal=[None if np.isnan(t) else float(t) for t in t_goal],
        path_length=path.tolist(),
        scenario=scenario,
        p=np.array(ps) if record else None,
        v=np.array(vs) if record else None,
        u=np.array(us).reshape(-1, n, 2) if record else None,
    )


def result_dict(res: TrialResult, true_r_sq: float | None = None) -> dict[str, Any]:
    """The cached fields (:data:`RESULT_FIELDS`) of a :class:`TrialResult`, as plain Python.

    The trajectory (``record=True``) is reduced to per-pair minima of the barrier against
    ``true_r_sq`` = (2 r0)^2 (default: the paper's r0) and final speeds and distances.
    """
    s = res.summary()
    out = {
        "converge_time": None if s["converge_time"] is None else float(s["converge_time"]),
        "h_min": float(s["h_min"]),
        "infeasible": bool(s["infeasible"]),
        "steps": int(s["steps"]),
        "n_infeasible_steps": int(s["n_infeasible_steps"]),
        "n_least_infeasible": int(res.n_least_infeasible),
        "collided": bool(s["collided"]),
        "n_clipped": int(s["n_clipped"]),
        "max_accel_used": float(s["max_accel_used"]),
        "max_wall_slack": float(s["max_wall_slack"]),
        "infeasible_per_agent": [int(x) for x in res.infeasible_per_agent],
        "time_to_goal": [None if t is None else float(t) for t in res.time_to_goal],
        "path_length": [float(x) for x in res.path_length],
        "h_min_after_start": float(res.h_min_after_start),
        # None without obstacles (JSON has no inf)
        "h_obs_min": float(res.h_obs_min) if math.isfinite(res.h_obs_min) else None,
        "n_deadlock_active": int(res.n_deadlock_active),
    }
    if res.p is None or res.v is None or res.scenario is None:
        raise ValueError("result_dict needs a recorded trial (run_trial(..., record=True))")
    r_sq = ArenaParams().true_r_sq if true_r_sq is None else true_r_sq
    out.update(trajectory_extras(res.p, res.v, res.scenario.goals, r_sq))
    if tuple(out) != RESULT_FIELDS:  # pragma: no cover - a field added in one place only
        raise RuntimeError("result_dict and RESULT_FIELDS disagree")
    return out
