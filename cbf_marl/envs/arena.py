"""The arena: N circular double-integrator agents in a disc, as a PettingZoo ParallelEnv.

``parallel_env(**kw)`` is the :class:`ArenaEnv` itself; ``env(**kw)`` is its AEC conversion with
PettingZoo's ``OrderEnforcingWrapper``; ``raw_env(**kw)`` is the AEC conversion without it.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from numpy.typing import NDArray
from pettingzoo import AECEnv, ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec_wrapper
from pettingzoo.utils.wrappers import OrderEnforcingWrapper

from cbf_marl.barriers import nearest_obstacles
from cbf_marl.dynamics import clip_accel
from cbf_marl.dynamics import step as zoh_step
from cbf_marl.envs.infos import arena_infos
from cbf_marl.envs.rewards import RewardWeights
from cbf_marl.envs.setup import (
    DEFAULT_MAX_ACCEL,
    actions_to_array,
    build_spaces,
    check_max_accel,
    check_max_cycles,
    check_random_fits,
    check_scenario,
    env_params,
)
from cbf_marl.envs.viewing import RenderMixin
from cbf_marl.metrics import SafetyViolations, agents_converged, safety_violations
from cbf_marl.neighbors import check_sensing_radius
from cbf_marl.params import ArenaParams
from cbf_marl.scenarios import Scenario, sample_scenario

FloatArray = NDArray[np.float64]

__all__ = [
    "DEFAULT_MAX_ACCEL",
    "ArenaEnv",
    "advance",
    "env",
    "measure",
    "observations",
    "parallel_env",
    "raw_env",
]


class ArenaEnv(RenderMixin, ParallelEnv):
    """N circular agents with double-integrator dynamics navigate to their goals in a disc.

    The multi-agent arena of Jankovic & Santillo (Sec. III and V): every agent is a disc of
    radius ``r0`` whose centre obeys the double integrator ``p'' = u`` (eq. agent_i), stepped
    exactly under a zero-order hold of the acceleration over ``dt``. The circle of radius ``R0``
    is a *soft* barrier of the controllers, not a physical wall, and agents do not bounce off
    each other: contact and leaving the arena are counted (the safety cost) and penalised, never
    resolved. Keeping agents apart is the job of the safety filters (:mod:`cbf_marl.policies`).
    The full reference (spaces, rewards, every info key, the cost) is docs/env.md.

    * **Actions**: agent i's acceleration ``u_i``, ``Box(-max_accel, max_accel, (2,),
      float32)``, ``max_accel`` = :data:`DEFAULT_MAX_ACCEL` unless given. Out-of-box components
      are clipped (counted in ``infos[agent]["accel_clipped"]``); NaN/inf, a wrong shape, an
      unknown agent name or a missing live agent raise ``ValueError``.
    * **Observations**: float32 ``(p_i, v_i, g_i, p_j - p_i, v_j - v_i, a_j)`` over the others j
      in ascending order, size ``6 + 6 (N - 1)``, then, with ``observed_obstacles`` = K > 0,
      ``(c_k - p_i, rho_k)`` of agent i's K nearest static obstacles (nearest surface first;
      zeros, i.e. radius 0, where the scene has fewer): size ``6 + 6 (N - 1) + 3 K``;
      ``state()`` is ``(p_i, v_i, g_i, a_i)`` over all agents, ``(8 N,)``.
    * **Obstacles**: the scenario's static circular obstacles (``Scenario.obstacles``), drawn
      by ``render()``, part of the cost, passed to a shield's filter.
    * **Rewards**: :class:`cbf_marl.envs.rewards.RewardWeights` (``reward_*`` kwargs).
    * **Cost**: ``infos[agent]["cost"]``, 1.0 per violated safety constraint
      (:func:`cbf_marl.metrics.safety_violations`); ``episode_cost`` sums it over the episode.
    * **Start**: starts and goals from :func:`cbf_marl.scenarios.sample_scenario` with
      ``self.np_random``, or a fixed ``scenario`` (constructor or ``reset(options=
      {"scenario": ...})``).
    * **End**: all agents together: terminated when every agent is converged at once
      (``|p_i - g_i| < 0.1``, ``|v_i| < 0.1``), truncated after ``max_cycles`` steps.

    Arrays for controllers (read-only; every step replaces them): ``params``, ``p``, ``v``,
    ``a_prev``, ``goals``, ``starts`` (float64 ``(N, 2)``), ``scenario``, ``num_steps``,
    ``time``, ``converged``, ``h_min`` and the per-agent info arrays ``h_agents``,
    ``h_min_agents``, ``min_distance``, ``collided``, ``accel_clipped``, ``violations``,
    ``episode_cost``. :meth:`step_accelerations` steps from an ``(N, 2)`` array without dicts.

    Args:
        params: arena parameters (paper Sec. V defaults).
        n_agents: number of agents; when given, the arena is scaled from ``params`` to keep the
            paper's density (:func:`cbf_marl.params.scaled_params`) unless
            ``arena_radius`` is given. Without it, ``params`` (or a fixed ``scenario``) decide.
        max_cycles: steps before truncation (default ``params.max_cycles`` = 2000).
        render_mode: ``None``, ``"rgb_array"`` or ``"human"``.
        scenario: a fixed :class:`Scenario` for every reset.
        arena_radius: R0, overrides the (scaled) arena radius.
        max_accel: the per-component action bound (default :data:`DEFAULT_MAX_ACCEL`).
        observed_obstacles: K, the nearest obstacles in each observation (default: those of a
            fixed ``scenario``, at most 4; 0 without one, the paper's observation).
        sensing_radius: how far an agent senses the others (default inf, the paper's); the
            default ``sensing_radius`` of a safety filter wrapped around this env
            (:class:`cbf_marl.shield.SafetyShield`), see :mod:`cbf_marl.neighbors`.
        **reward weights: ``reward_progress``, ``reward_collision``, ``reward_wall``,
            ``reward_arrival``, ``reward_effort`` (:class:`RewardWeights`).
    """

    metadata: dict[str, Any] = {
        "render_modes": ["human", "rgb_array"],
        "name": "arena_v0",
        "is_parallelizable": True,
        "render_fps": 20,
    }

    def __init__(
        self,
        params: ArenaParams | None = None,
        n_agents: int | None = None,
        max_cycles: int | None = None,
        render_mode: str | None = None,
        scenario: Scenario | None = None,
        arena_radius: float | None = None,
        max_accel: float | None = None,
        observed_obstacles: int | None = None,
        sensing_radius: float = math.inf,
        **reward_weights: float,
    ) -> None:
        unknown = sorted(set(reward_weights) - set(RewardWeights.names()))
        if unknown:
            raise TypeError(f"ArenaEnv() got unexpected keyword arguments {unknown}")
        self.reward_weights = RewardWeights(**reward_weights)
        params = env_params(params, n_agents, scenario, arena_radius)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, "
                f"got {render_mode!r}"
            )
        self.max_cycles = check_max_cycles(params.max_cycles if max_cycles is None else max_cycles)
        self.max_accel = check_max_accel(max_accel)
        self.sensing_radius = check_sensing_radius(sensing_radius)
        if scenario is not None:
            self._check_scenario(scenario, params, "scenario")
        elif params.n_agents > 1:
            check_random_fits(params)

        self.params = params
        self.render_mode = render_mode
        self.fixed_scenario = scenario
        if observed_obstacles is None:
            observed_obstacles = 0 if scenario is None else min(scenario.n_obstacles, 4)
        if (
            isinstance(observed_obstacles, bool)
            or not isinstance(observed_obstacles, int)
            or (observed_obstacles < 0)
        ):
            raise ValueError(
                f"observed_obstacles must be an integer >= 0, got {observed_obstacles!r}"
            )
        self.observed_obstacles = observed_obstacles
        #: the label render() puts in front of the time (a shield sets its filter's name)
        self.render_label = "no filter"

        n = params.n_agents
        self.n = n
        self.possible_agents = [f"agent_{i}" for i in range(n)]
        self.agents: list[str] = []
        self._agent_index = {name: i for i, name in enumerate(self.possible_agents)}

        self.obs_dim, obs_space, self.action_spaces, self.state_space = build_spaces(
            params, self.max_accel, observed_obstacles, self.possible_agents
        )
        self.observation_spaces = obs_space

        self._others = others_index(n)

        self.np_random: np.random.Generator | None = None
        self._np_random_seed: int | None = None
        self._started = False
        self._history: list[FloatArray] = []
        self._renderer: Any = None
        self._warned_headless = False

    # ----- spaces ---------------------------------------------------------------------------
    def observation_space(self, agent: str) -> spaces.Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        return self.action_spaces[agent]

    # ----- helpers --------------------------------------------------------------------------
    def _check_scenario(self, scenario: Scenario, params: ArenaParams, what: str) -> None:
        check_scenario(scenario, params, what)

    @property
    def time(self) -> float:
        """Simulated time in seconds, ``num_steps * dt``."""
        return self.num_steps * self.params.dt

    @property
    def h_min(self) -> float:
        """min over all pairs and all instants so far of ``|xi_ij|^2 - (2 r0)^2`` (+inf alone)."""
        return float(self.h_min_agents.min())

    def _measure(self) -> None:
        """Pair distances, per-agent h and convergence at the current state."""
        m = measure(self.p, self.v, self.goals, self.params, self.scenario.obstacles)
        self._D, self.violations, self.h_agents, self.min_distance, self._goal_d2 = m[:5]
        self.converged = m.converged

    def _observations_array(self) -> NDArray[np.float32]:
        """Every agent's observation, shape (N, 6 + 6 (N - 1)), float32 (class docstring)."""
        return observations(
            self.p, self.v, self.goals, self.a_prev, self._others, self.obs_dim,
            self.observed_obstacles, self.scenario.obstacles,
        )

    def _infos(self) -> dict[str, dict[str, Any]]:
        return arena_infos(self)

    # ----- PettingZoo API -------------------------------------------------------------------
    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, NDArray[np.float32]], dict[str, dict[str, Any]]]:
        """Start a trial; returns (observations, infos).

        ``options={"scenario": Scenario(...)}`` pins starts, goals and initial velocities.
        """
        if seed is not None or self.np_random is None:
            self.np_random, self._np_random_seed = seeding.np_random(seed)
        params = self.params
        scenario = None if options is None else options.get("scenario")
        if scenario is not None:
            self._check_scenario(scenario, params, "options['scenario']")
        elif self.fixed_scenario is not None:
            scenario = self.fixed_scenario
        else:
            scenario = sample_scenario(self.np_random, params)
        self.scenario = scenario

        n = self.n
        self._true_r_sq = params.true_r_sq
        self.starts = np.array(scenario.starts, dtype=np.float64)
        self.goals = np.array(scenario.goals, dtype=np.float64)
        self.p = self.starts.copy()
        self.v = np.array(scenario.velocities, dtype=np.float64)
        self.a_prev = np.zeros((n, 2))
        self.num_steps = 0
        self.accel_clipped = np.zeros(n, dtype=np.int64)
        self._measure()
        self.episode_cost = self.violations.cost.copy()
        self.h_min_agents = self.h_agents.copy()
        self.collided = self.h_agents < 0.0
        self._arrived = self.converged.copy()
        self._goal_d = np.sqrt(self._goal_d2)
        self.agents = self.possible_agents[:]
        self._started = True
        self._history = [self.p] if self.render_mode is not None else []

        obs = self._observations_array()
        observations = dict(zip(self.possible_agents, obs, strict=True))
        infos = self._infos()
        if self.render_mode == "human":
            self.render()
        return observations, infos

    def step_accelerations(
        self, u: FloatArray, observe: bool = True
    ) -> tuple[NDArray[np.float32] | None, FloatArray, bool, bool]:
        """Step every agent from an acceleration array, without dicts.

        Args:
            u: accelerations, shape (n_agents, 2); components outside ``±max_accel`` are
                clipped (and counted in ``accel_clipped``).
            observe: build the observation array (skip it when only ``p, v`` are needed).

        Returns:
            ``(observations (N, obs_dim) float32 or None, rewards (N,), terminated,
            truncated)``; per-agent infos are the env's arrays (class docstring). When
            terminated or truncated, ``agents`` becomes ``[]``.
        """
        if not self._started:
            raise RuntimeError("call reset() before step()")
        if not self.agents:
            raise RuntimeError("the episode is over (all agents are done); call reset()")
        n = self.n
        u = np.array(u, dtype=np.float64)  # a private copy: becomes a_prev
        if u.shape != (n, 2):
            raise ValueError(f"u must have shape ({n}, 2), got {u.shape}")
        m = self.max_accel
        u_abs_max = np.abs(u).max()
        if not u_abs_max <= m:  # out of the box, or NaN: the slow path
            if not np.isfinite(u).all():
                bad = np.flatnonzero(~np.isfinite(u).all(axis=1))
                names = [self.possible_agents[i] for i in bad]
                raise ValueError(
                    f"actions of {names} are not finite (NaN or inf): {u[bad].tolist()}"
                )
            u, clipped = clip_accel(u, m)  # the same box as run_trial's
            self.accel_clipped = self.accel_clipped + clipped
        return self._apply(u, observe)

    def _apply(self, u: FloatArray, observe: bool) -> tuple[Any, FloatArray, bool, bool]:
        """Advance the validated, clipped accelerations u (N, 2) by one ZOH step."""
        rewards = advance(self, u)
        terminated = bool(self.converged.all())
        truncated = self.num_steps >= self.max_cycles
        if self.render_mode is not None:
            self._history.append(self.p)
        if terminated or truncated:
            self.agents = []
        obs = self._observations_array() if observe else None
        if self.render_mode == "human":
            self.render()
        return obs, rewards, terminated, truncated

    def actions_to_array(self, actions: dict[str, Any]) -> FloatArray:
        """Validate an actions dict (agent name -> (2,) acceleration) into an (N, 2) array.

        Raises ValueError naming unknown or missing agents and malformed actions; values are
        not clipped here (``step_accelerations`` does that).
        """
        return actions_to_array(actions, self.possible_agents, self.agents, self._agent_index)

    def step(
        self, actions: dict[str, Any]
    ) -> tuple[
        dict[str, NDArray[np.float32]],
        dict[str, float],
        dict[str, bool],
        dict[str, bool],
        dict[str, dict[str, Any]],
    ]:
        """Step every live agent; ``actions`` maps each agent name to its acceleration (2,)."""
        if not self._started:
            raise RuntimeError("call reset() before step()")
        if not self.agents:
            raise RuntimeError("the episode is over (all agents are done); call reset()")
        u = self.actions_to_array(actions)
        obs, rewards, terminated, truncated = self.step_accelerations(u)
        if obs is None:  # pragma: no cover - observe=True always builds them
            raise RuntimeError("step_accelerations returned no observations")
        names = self.possible_agents
        observations = dict(zip(names, obs, strict=True))
        rew = dict(zip(names, rewards.tolist(), strict=True))
        terms = dict.fromkeys(names, terminated)
        truncs = dict.fromkeys(names, truncated)
        return observations, rew, terms, truncs, self._infos()

    def state(self) -> NDArray[np.float32]:
        """Global state: (p_i, v_i, g_i, a_i) for every agent i, shape (8 N,), float32."""
        return np.hstack([self.p, self.v, self.goals, self.a_prev]).astype(np.float32).ravel()


def advance(env: Any, u: FloatArray) -> FloatArray:
    """One ZOH step of the clipped accelerations u (..., N, 2) and the bookkeeping after it
    (``env._measure()``, episode cost, h_min, collided, arrival, progress); returns the rewards
    (..., N). Shared by :class:`ArenaEnv` and the vector env (arrays with a batch axis)."""
    env.p, env.v = zoh_step(env.p, env.v, u, env.params.dt)
    env.a_prev = u
    env.num_steps = env.num_steps + 1
    env._measure()
    env.episode_cost = env.episode_cost + env.violations.cost
    env.h_min_agents = np.minimum(env.h_min_agents, env.h_agents)
    contact = env.h_agents < 0.0
    env.collided = env.collided | contact
    arrival = env.converged & ~env._arrived
    env._arrived = env._arrived | env.converged
    goal_d = np.sqrt(env._goal_d2)
    rewards: FloatArray = env.reward_weights.rewards(
        env._goal_d - goal_d, contact, env.violations.outside, arrival, u
    )
    env._goal_d = goal_d
    return rewards


class Measures(NamedTuple):
    """What the arena measures at a state (:func:`measure`); arrays (..., N, ...)."""

    D: FloatArray  # D[..., i, j] = p_j - p_i
    violations: SafetyViolations
    h_agents: FloatArray  # min_j |xi_ij|^2 - (2 r0)^2
    min_distance: FloatArray
    goal_d2: FloatArray  # |p_i - g_i|^2
    converged: NDArray[np.bool_]


def measure(
    p: FloatArray, v: FloatArray, goals: FloatArray, params: ArenaParams, obstacles: FloatArray
) -> Measures:
    """Pair offsets, safety violations, per-agent h, nearest distance, goal distance and
    convergence of positions p (..., N, 2): the arena's and the vector env's (leading batch
    axes broadcast, the same floats)."""
    n = p.shape[-2]
    D = p[..., None, :, :] - p[..., :, None, :]  # D[i, j] = p_j - p_i
    d2 = np.einsum("...ijk,...ijk->...ij", D, D)
    violations = safety_violations(p, params, d2, obstacles)
    diag = np.arange(n)
    d2[..., diag, diag] = np.inf
    d2_min = d2.min(axis=-1)
    e = p - goals
    goal_d2 = np.einsum("...j,...j->...", e, e)
    converged = agents_converged(p, v, goals, params)  # as in run_trial
    return Measures(
        D, violations, d2_min - params.true_r_sq, np.sqrt(d2_min), goal_d2, converged
    )


def others_index(n: int) -> NDArray[np.intp]:
    """others[i] = the agents j != i in ascending order, shape (N, N - 1)."""
    return np.array(
        [[j for j in range(n) if j != i] for i in range(n)], dtype=np.intp
    ).reshape(n, n - 1)


def observations(
    p: FloatArray,
    v: FloatArray,
    goals: FloatArray,
    a_prev: FloatArray,
    others: NDArray[np.intp],
    obs_dim: int,
    observed_obstacles: int,
    obstacles: FloatArray,
) -> NDArray[np.float32]:
    """Every agent's observation (ArenaEnv's docstring), float32 (..., N, obs_dim), from the
    state arrays (..., N, 2) and ``others`` of :func:`others_index`."""
    n = p.shape[-2]
    m = n - 1
    lead = p.shape[:-2]
    parts = [p, v, goals]
    if n > 1:  # p_j - p_i, v_j - v_i (the floats of D of measure), a_j, over others[i]
        rel_p = np.take(p, others, axis=-2) - p[..., :, None, :]
        rel_v = np.take(v, others, axis=-2) - v[..., :, None, :]
        a_j = np.take(a_prev, others, axis=-2)
        parts += [x.reshape(*lead, n, 2 * m) for x in (rel_p, rel_v, a_j)]
    if observed_obstacles:
        near = nearest_obstacles(p.reshape(-1, 2), obstacles, observed_obstacles)
        parts.append(near.reshape(*lead, n, 3 * observed_obstacles))
    obs = np.concatenate(parts, axis=-1, dtype=np.float32)
    assert obs.shape[-1] == obs_dim
    return obs


def parallel_env(**kwargs: Any) -> ArenaEnv:
    """The arena as a PettingZoo ParallelEnv (keyword arguments of :class:`ArenaEnv`)."""
    return ArenaEnv(**kwargs)


class ArenaAEC(parallel_to_aec_wrapper):
    """PettingZoo's parallel-to-AEC conversion, with a ValueError naming the agent (instead of
    a bare AssertionError) when a done agent is stepped with an action other than None."""

    def step(self, action: Any) -> None:
        agent = self.agent_selection
        if action is not None and (self.terminations.get(agent) or self.truncations.get(agent)):
            raise ValueError(
                f"{agent} is done (terminated or truncated): step it with None (PettingZoo's "
                "convention for done agents) or call reset()"
            )
        super().step(action)


def aec(par_env: Any) -> AECEnv:
    """``par_env`` as an AEC env with PettingZoo's OrderEnforcingWrapper (:class:`ArenaAEC`)."""
    return OrderEnforcingWrapper(ArenaAEC(par_env))


def raw_env(**kwargs: Any) -> AECEnv:
    """The arena as an AEC env, without wrappers."""
    return ArenaAEC(ArenaEnv(**kwargs))


def env(**kwargs: Any) -> AECEnv:
    """The arena as an AEC env with PettingZoo's OrderEnforcingWrapper.

    No ClipOutOfBounds / AssertOutOfBounds wrapper: the env clips actions itself and counts
    the clipping in ``infos[agent]["accel_clipped"]``.
    """
    return aec(ArenaEnv(**kwargs))
