"""The arena: N circular double-integrator agents in a disc, as a PettingZoo ParallelEnv.

``parallel_env(**kw)`` is the :class:`ArenaEnv` itself; ``env(**kw)`` is its AEC conversion with
PettingZoo's ``OrderEnforcingWrapper``; ``raw_env(**kw)`` is the AEC conversion without it.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from numpy.typing import NDArray
from pettingzoo import AECEnv, ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec, parallel_to_aec_wrapper

from cbf_marl.dynamics import step as zoh_step
from cbf_marl.params import ArenaParams
from cbf_marl.scenarios import Scenario, check_fits, sample_scenario

FloatArray = NDArray[np.float64]

__all__ = ["ArenaEnv", "env", "parallel_env", "raw_env"]

_REWARD_KWARGS = (
    "reward_progress",
    "reward_collision",
    "reward_wall",
    "reward_arrival",
    "reward_effort",
)


class ArenaEnv(ParallelEnv):
    """N circular agents with double-integrator dynamics navigate to their goals in a disc.

    ## Description

    The multi-agent arena of Jankovic & Santillo (Sec. III and V): every agent is a disc of
    radius ``r0`` whose centre obeys the double integrator ``p'' = u`` (eq. agent_i), stepped
    exactly under a zero-order hold of the acceleration over ``dt``. A circle of radius ``R0``
    encloses the agents; it is a *soft* barrier of the controllers, not a physical wall: the
    environment does not stop an agent from leaving it (it only penalises it in the reward).
    Agents do not bounce off each other either: collisions are counted and penalised, never
    resolved. Keeping agents apart is the job of the safety filters (:mod:`cbf_marl.policies`).

    ## Action Space

    Each agent's action is its acceleration ``u_i = (u_x, u_y)``,
    ``Box(-max_accel, max_accel, (2,), float32)`` with ``params.max_accel`` (default 1e6, so
    that it changes none of the paper's Monte Carlo rows: the paper has no bound; RL adapters
    rescale). Out-of-box components are clipped (counted in
    ``infos[agent]["accel_clipped"]``); NaN/inf, a wrong shape, an unknown agent name or a
    missing live agent raise ``ValueError``.

    ## Observation Space

    Agent i observes a float32 vector of size ``6 + 6 (N - 1)``; the others ``j != i`` appear
    in ascending index order (m = N - 1):

    | Index                  | Observation                         | Min        | Max       |
    |------------------------|-------------------------------------|------------|-----------|
    | 0:2                    | own position p_i                    | -inf       | inf       |
    | 2:4                    | own velocity v_i                    | -inf       | inf       |
    | 4:6                    | own goal g_i                        | -(R0 - r0) | R0 - r0   |
    | 6 : 6+2m               | relative positions p_j - p_i        | -inf       | inf       |
    | 6+2m : 6+4m            | relative velocities v_j - v_i       | -inf       | inf       |
    | 6+4m : 6+6m            | others' last applied accel. a_j     | -max_accel | max_accel |

    Positions and velocities are unbounded because an arbitrary action sequence can leave the
    arena. ``a_j`` is the clipped acceleration applied on the previous step (zero at reset).

    The global ``state()`` (``state_space``, shape ``(8 N,)``, float32) concatenates over the
    agents ``(p_i, v_i, g_i, a_i)``.

    ## Rewards

    With ``d_i`` the distance of agent i to its goal, on each step k -> k+1:

    | Term      | Weight kwarg (default)      | Value                                          |
    |-----------|-----------------------------|------------------------------------------------|
    | progress  | ``reward_progress`` (1.0)   | ``d_i(k) - d_i(k+1)``                          |
    | collision | ``reward_collision`` (-10)  | 1 if touching another agent, ``|xi_ij| < 2 r0``|
    | wall      | ``reward_wall`` (-1.0)      | 1 if outside the arena, ``|p_i| > R0 - r0``    |
    | arrival   | ``reward_arrival`` (5.0)    | 1 on the first step the agent is converged     |
    | effort    | ``reward_effort`` (-0.001)  | ``|u_i|^2``, the applied (clipped) acceleration|

    ``r_i`` is the weighted sum. Contact and wall are evaluated at the new state.

    ## Starting State

    Starts and goals are drawn by :func:`cbf_marl.scenarios.sample_scenario` from
    ``self.np_random`` (uniform in ``|p| <= R0 - r0``, no overlaps), with zero velocity, unless a
    fixed ``scenario`` was given to the constructor or ``reset(options={"scenario": ...})``
    pins one (validated against the params). Other option keys are ignored.

    ## Episode End

    Agent i is *converged* when ``|p_i - g_i| < goal_pos_tol`` and ``|v_i| < goal_vel_tol``
    (paper: 0.1 and 0.1). All agents end together: ``terminations`` are all True on the step
    where every agent is converged at once, ``truncations`` are all True when ``num_steps``
    reaches ``max_cycles`` (default ``params.max_cycles``: 100 s / 50 ms = 2000). Then
    ``agents`` becomes ``[]``.

    ## Info

    ``infos[agent]``: ``h`` (current min over the agent's pairs of ``|xi|^2 - (2 r0)^2``, inf
    when alone), ``h_min`` (its minimum so far, including the initial state), ``min_distance``
    (current centre distance to the nearest other agent), ``collided`` (``h < 0`` at some
    instant of this episode), ``converged``, ``accel_clipped`` (cumulative clipped components)
    and ``filter`` (an empty dict: room for a safety filter's diagnostics).

    ## Arrays for controllers

    ``params``, ``p``, ``v``, ``a_prev``, ``goals``, ``starts`` (float64 ``(N, 2)``),
    ``scenario``, ``num_steps``, ``time``, ``converged``, ``h_min`` (float, over all pairs and
    all instants so far), and the per-agent info arrays ``h_agents``, ``h_min_agents``,
    ``min_distance``, ``collided``, ``accel_clipped``. Treat them as read-only: every step
    replaces them with new arrays. :meth:`step_accelerations` steps from an ``(N, 2)`` array
    without dicts.

    ## Arguments

    ``ArenaEnv(params=None, n_agents=None, max_cycles=None, render_mode=None, scenario=None,
    reward_progress=1.0, reward_collision=-10.0, reward_wall=-1.0, reward_arrival=5.0,
    reward_effort=-0.001)``. ``n_agents`` overrides ``params.n_agents``; when neither
    ``params`` nor ``n_agents`` is given, a fixed ``scenario`` sets the number of agents.

    ## Version History

    * v0: initial version.
    """

    metadata = {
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
        reward_progress: float = 1.0,
        reward_collision: float = -10.0,
        reward_wall: float = -1.0,
        reward_arrival: float = 5.0,
        reward_effort: float = -0.001,
    ) -> None:
        if params is not None and not isinstance(params, ArenaParams):
            raise ValueError(f"params must be an ArenaParams or None, got {type(params).__name__}")
        if scenario is not None and not isinstance(scenario, Scenario):
            raise ValueError(f"scenario must be a Scenario or None, got {type(scenario).__name__}")
        if n_agents is None and params is None and scenario is not None:
            n_agents = scenario.n_agents
        params = params or ArenaParams()
        if n_agents is not None:
            if isinstance(n_agents, bool) or not isinstance(n_agents, (int, np.integer)):
                raise ValueError(f"n_agents must be an integer, got {n_agents!r}")
            params = dataclasses.replace(params, n_agents=int(n_agents))
        check_fits(params.n_agents, params)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, "
                f"got {render_mode!r}"
            )
        if max_cycles is None:
            max_cycles = params.max_cycles
        if isinstance(max_cycles, bool) or not isinstance(max_cycles, (int, np.integer)):
            raise ValueError(f"max_cycles must be an integer, got {max_cycles!r}")
        if max_cycles < 1:
            raise ValueError(f"max_cycles must be >= 1, got {max_cycles!r}")
        if scenario is not None:
            self._check_scenario(scenario, params, "scenario")
        weights = dict(
            reward_progress=reward_progress,
            reward_collision=reward_collision,
            reward_wall=reward_wall,
            reward_arrival=reward_arrival,
            reward_effort=reward_effort,
        )
        for name, w in weights.items():
            if isinstance(w, bool) or not isinstance(w, (int, float, np.floating, np.integer)):
                raise ValueError(f"{name} must be a real number, got {w!r}")
            if not math.isfinite(w):
                raise ValueError(f"{name} must be finite, got {w!r}")
        self.reward_progress = float(reward_progress)
        self.reward_collision = float(reward_collision)
        self.reward_wall = float(reward_wall)
        self.reward_arrival = float(reward_arrival)
        self.reward_effort = float(reward_effort)

        self.params = params
        self.max_cycles = int(max_cycles)
        self.render_mode = render_mode
        self.fixed_scenario = scenario

        n = params.n_agents
        self.n = n
        self.possible_agents = [f"agent_{i}" for i in range(n)]
        self.agents: list[str] = []
        self._agent_index = {name: i for i, name in enumerate(self.possible_agents)}

        # spaces, built once
        m = n - 1
        obs_dim = 6 + 6 * m
        self.obs_dim = obs_dim
        a_max = np.float32(params.max_accel)
        # float32 rounding is monotone: float32(g) <= float32(R0 - r0 + tol) for valid goals
        g_max = np.float32(params.wall_radius + 1e-9)  # Scenario.validate's tolerance
        low = np.full(obs_dim, -np.inf, dtype=np.float32)
        high = np.full(obs_dim, np.inf, dtype=np.float32)
        low[4:6], high[4:6] = -g_max, g_max
        low[6 + 4 * m :], high[6 + 4 * m :] = -a_max, a_max
        # one space object per agent (each agent's space seeds independently)
        self.observation_spaces = {
            a: spaces.Box(low, high, (obs_dim,), np.float32) for a in self.possible_agents
        }
        self.action_spaces = {
            a: spaces.Box(-a_max, a_max, (2,), np.float32) for a in self.possible_agents
        }
        s_low = np.tile(np.array([-np.inf] * 4 + [-g_max] * 2 + [-a_max] * 2, np.float32), n)
        self.state_space = spaces.Box(s_low, -s_low, (8 * n,), np.float32)

        # precomputed indices: others[i] = [j != i, ascending]; flat index into an (N, N) grid
        others = np.array([[j for j in range(n) if j != i] for i in range(n)], dtype=np.intp)
        self._others = others.reshape(n, m)
        self._others_flat = (np.arange(n)[:, None] * n + self._others).ravel()
        self._diag = np.arange(n) * (n + 1)
        self._sl_rp = slice(6, 6 + 2 * m)
        self._sl_rv = slice(6 + 2 * m, 6 + 4 * m)
        self._sl_a = slice(6 + 4 * m, 6 + 6 * m)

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
        if not isinstance(scenario, Scenario):
            raise ValueError(f"{what} must be a Scenario, got {type(scenario).__name__}")
        if scenario.n_agents != params.n_agents:
            raise ValueError(
                f"{what} has {scenario.n_agents} agents but the env has n_agents={params.n_agents}"
            )
        try:
            scenario.validate(params)
        except ValueError as exc:
            raise ValueError(f"{what} does not fit the arena: {exc}") from None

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
        p, v = self.p, self.v
        n = self.n
        D = p[None, :, :] - p[:, None, :]  # D[i, j] = p_j - p_i
        self._D = D
        d2 = np.einsum("ijk,ijk->ij", D, D).ravel()
        d2[self._diag] = np.inf
        d2_min = d2.reshape(n, n).min(axis=1)
        self.h_agents = d2_min - self._true_r_sq
        self.min_distance = np.sqrt(d2_min)
        e = p - self.goals
        self._goal_d2 = np.einsum("ij,ij->i", e, e)
        self.converged = (self._goal_d2 < self._pos_tol_sq) & (
            np.einsum("ij,ij->i", v, v) < self._vel_tol_sq
        )

    def _observations_array(self) -> NDArray[np.float32]:
        """Every agent's observation, shape (N, 6 + 6 (N - 1)), float32 (class docstring)."""
        n = self.n
        obs = np.empty((n, self.obs_dim), dtype=np.float32)
        obs[:, 0:2] = self.p
        obs[:, 2:4] = self.v
        obs[:, 4:6] = self.goals
        if n > 1:
            idx = self._others_flat
            obs[:, self._sl_rp] = self._D.reshape(n * n, 2)[idx].reshape(n, -1)
            V = self.v[None, :, :] - self.v[:, None, :]
            obs[:, self._sl_rv] = V.reshape(n * n, 2)[idx].reshape(n, -1)
            obs[:, self._sl_a] = self.a_prev[self._others].reshape(n, -1)
        return obs

    def _infos(self) -> dict[str, dict[str, Any]]:
        h = self.h_agents.tolist()
        hm = self.h_min_agents.tolist()
        md = self.min_distance.tolist()
        col = self.collided.tolist()
        conv = self.converged.tolist()
        clip = self.accel_clipped.tolist()
        return {
            name: {
                "h": h[i],
                "h_min": hm[i],
                "min_distance": md[i],
                "collided": col[i],
                "converged": conv[i],
                "accel_clipped": clip[i],
                "filter": {},
            }
            for i, name in enumerate(self.possible_agents)
        }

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
        self._pos_tol_sq = params.goal_pos_tol**2
        self._vel_tol_sq = params.goal_vel_tol**2
        self._wall_r_sq = params.wall_radius**2
        self._max_accel = float(params.max_accel)
        self.starts = np.array(scenario.starts, dtype=np.float64)
        self.goals = np.array(scenario.goals, dtype=np.float64)
        self.p = self.starts.copy()
        self.v = np.array(scenario.velocities, dtype=np.float64)
        self.a_prev = np.zeros((n, 2))
        self.num_steps = 0
        self.accel_clipped = np.zeros(n, dtype=np.int64)
        self._measure()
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
        m = self._max_accel
        u_abs_max = np.abs(u).max()
        if not u_abs_max <= m:  # out of the box, or NaN: the slow path
            if not np.isfinite(u).all():
                bad = np.flatnonzero(~np.isfinite(u).all(axis=1))
                names = [self.possible_agents[i] for i in bad]
                raise ValueError(
                    f"actions of {names} are not finite (NaN or inf): {u[bad].tolist()}"
                )
            self.accel_clipped = self.accel_clipped + (np.abs(u) > m).sum(axis=1)
            np.clip(u, -m, m, out=u)
        return self._apply(u, observe)

    def _apply(self, u: FloatArray, observe: bool) -> tuple[Any, FloatArray, bool, bool]:
        """Advance the validated, clipped accelerations u (N, 2) by one ZOH step."""
        self.p, self.v = zoh_step(self.p, self.v, u, self.params.dt)
        self.a_prev = u
        self.num_steps += 1
        self._measure()
        self.h_min_agents = np.minimum(self.h_min_agents, self.h_agents)
        contact = self.h_agents < 0.0
        self.collided = self.collided | contact
        arrival = self.converged & ~self._arrived
        self._arrived = self._arrived | self.converged

        goal_d = np.sqrt(self._goal_d2)
        outside = np.einsum("ij,ij->i", self.p, self.p) > self._wall_r_sq
        rewards = (
            self.reward_progress * (self._goal_d - goal_d)
            + self.reward_collision * contact
            + self.reward_wall * outside
            + self.reward_arrival * arrival
            + self.reward_effort * np.einsum("ij,ij->i", u, u)
        )
        self._goal_d = goal_d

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
        if not isinstance(actions, dict):
            raise ValueError(
                f"actions must be a dict of agent name -> (2,) array, got {type(actions).__name__}"
            )
        n = self.n
        if len(actions) != n or any(a not in self._agent_index for a in actions):
            unknown = sorted(str(a) for a in actions if a not in self._agent_index)
            missing = [a for a in self.agents if a not in actions]
            parts = []
            if unknown:
                parts.append(f"unknown agents {unknown} (agents are {self.agents})")
            if missing:
                parts.append(f"no action for live agents {missing}")
            raise ValueError("bad actions dict: " + "; ".join(parts))
        u = np.empty((n, 2))
        for i, name in enumerate(self.possible_agents):
            a = actions[name]
            try:
                arr = np.asarray(a, dtype=np.float64)
            except (TypeError, ValueError):
                raise ValueError(
                    f"action of {name} must be a numeric array of shape (2,), got {a!r}"
                ) from None
            if arr.shape != (2,):
                raise ValueError(f"action of {name} must have shape (2,), got {arr.shape}")
            u[i] = arr
        return u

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
        names = self.possible_agents
        observations = dict(zip(names, obs, strict=True))
        rew = dict(zip(names, rewards.tolist(), strict=True))
        terms = dict.fromkeys(names, terminated)
        truncs = dict.fromkeys(names, truncated)
        return observations, rew, terms, truncs, self._infos()

    def state(self) -> NDArray[np.float32]:
        """Global state: (p_i, v_i, g_i, a_i) for every agent i, shape (8 N,), float32."""
        return np.hstack([self.p, self.v, self.goals, self.a_prev]).astype(np.float32).ravel()

    # ----- rendering ------------------------------------------------------------------------
    def trajectory(self) -> FloatArray:
        """Positions so far, shape (num_steps + 1, N, 2); recorded only when rendering."""
        if not self._history:
            raise RuntimeError("positions are recorded only when render_mode is set")
        return np.stack(self._history)

    def render(self) -> NDArray[np.uint8] | None:
        """``"rgb_array"``: a uint8 (H, W, 3) frame; ``"human"``: draw in a window, return None."""
        if self.render_mode is None:
            warnings.warn(
                "render() called without a render_mode; pass render_mode='rgb_array' or "
                "'human' to the constructor",
                stacklevel=2,
            )
            return None
        if not self._started:
            raise RuntimeError("call reset() before render()")
        from cbf_marl.envs.rendering import ArenaRenderer

        if self._renderer is None:
            self._renderer = ArenaRenderer(self.params, human=self.render_mode == "human")
        title = f"t = {self.time:.2f} s"
        if self.render_mode == "rgb_array":
            return self._renderer.frame(self.p, self.goals, self.starts, self._history, title)
        fps = self.metadata["render_fps"]
        shown = self._renderer.show(self.p, self.goals, self.starts, self._history, title, fps)
        if not shown and not self._warned_headless:
            self._warned_headless = True
            warnings.warn(
                "render_mode='human' needs an interactive matplotlib backend and a display; "
                "none is available, so nothing is shown (use render_mode='rgb_array')",
                stacklevel=2,
            )
        return None

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def parallel_env(**kwargs: Any) -> ArenaEnv:
    """The arena as a PettingZoo ParallelEnv (keyword arguments of :class:`ArenaEnv`)."""
    return ArenaEnv(**kwargs)


def raw_env(**kwargs: Any) -> AECEnv:
    """The arena as an AEC env, without wrappers."""
    return parallel_to_aec_wrapper(ArenaEnv(**kwargs))


def env(**kwargs: Any) -> AECEnv:
    """The arena as an AEC env with PettingZoo's OrderEnforcingWrapper.

    No ClipOutOfBounds / AssertOutOfBounds wrapper: the env clips actions itself and counts
    the clipping in ``infos[agent]["accel_clipped"]``.
    """
    return parallel_to_aec(ArenaEnv(**kwargs))
