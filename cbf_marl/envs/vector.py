"""The arena vectorised: B arenas held as arrays (B, N, ...), from the physics up.

``cbf_marl.arena_v0.vector_env(num_envs=B, shield=None | policy key, **parallel_env kwargs)``
is an :class:`ArenaVectorEnv`. Sub-env b after ``reset(seed=s)`` is, step for step and bit for
bit, ``arena_v0.parallel_env(**kwargs)`` (with ``shield=``:
``cbf_marl.shield.shielded_env(shield, policy_options=..., **kwargs)``) reset with seed
``s + b``, until its first autoreset (``tests/test_vector_env.py``). The physics, measures,
observations and rewards are the single env's own array functions
(:func:`cbf_marl.envs.arena.measure`, :func:`~cbf_marl.envs.arena.observations`,
:meth:`RewardWeights.rewards`, :func:`cbf_marl.metrics.safety_violations`), which broadcast
over the leading batch axis. The shield runs the lock-step batched filter of
:mod:`cbf_marl.policies.batch` over all B sub-envs where it has one (the paper's six policies
at their defaults, no obstacles, no finite sensing radius) and B per-sub-env filters
otherwise; both give the single-env shield's floats.

Per-sub-env maps: ``vector_env(..., scenarios=[sc_0, ..., sc_{B-1}])`` gives sub-env b its own
fixed scenario (its map included): sub-env b is ``parallel_env(scenario=sc_b,
observed_obstacles=K)`` bit for bit. The maps are held as padded arrays ``obstacles``
(B, M, 3) with ``n_obstacles`` (B,) (rows k >= n_obstacles[b] are zero padding); while every
sub-env has the same map the measures and observations broadcast over the batch as before,
otherwise they are computed per sub-env with the single env's functions (the same floats).
The RL vector env draws benchmark scenes per episode this way (``arena_rl_v0.vector_env(...,
scenes=...)``, :mod:`cbf_marl.rl.vector`).

Autoreset: Gymnasium 1.x ``AutoresetMode.SAME_STEP`` (``metadata["autoreset_mode"]``). When
sub-env b terminates or truncates at a step, that step returns its rewards, terminations and
truncations, but the observation and infos of the *next* episode's reset (drawn from the
sub-env's own generator, as ``parallel_env.reset()`` without a seed would); the final
observation is in ``infos["final_obs"]`` (B, N, obs_dim) and the final step's infos in
``infos["final_info"]`` (a dict with the same keys), valid where the masks
``infos["_final_obs"]`` / ``infos["_final_info"]`` (B,) bool are True (other rows: the
current values). No ``final_*`` keys on steps where no sub-env finished. Reset and autoreset
share one path, :meth:`ArenaVectorEnv.reset_at`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode
from numpy.typing import NDArray

from cbf_marl.envs.arena import ArenaEnv, Measures, advance, measure, observations
from cbf_marl.envs.infos import ARENA_INFO_KEYS, SHIELD_INFO_KEYS, STATUS_RESET
from cbf_marl.envs.setup import MAX_NOMINAL
from cbf_marl.metrics import SafetyViolations
from cbf_marl.policies import PublicState, SafetyFilter, make_policy
from cbf_marl.policies.base import NOMINAL
from cbf_marl.policies.batch import BatchFilter, BatchStep, batch_filter
from cbf_marl.policies.batch_base import pair_differences
from cbf_marl.policies.passthrough import Passthrough
from cbf_marl.qp_batch import check_batch_solver
from cbf_marl.scenarios import Scenario, sample_scenario

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

__all__ = ["ArenaVectorEnv", "VectorShield", "check_actions", "vector_env"]


def check_num_envs(num_envs: object) -> int:
    if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
        raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
    return int(num_envs)


def check_actions(actions: object, shape: tuple[int, ...], name: str = "actions") -> FloatArray:
    """``actions`` as a float64 array of ``shape`` (a private copy), or a ValueError naming
    ``name`` (wrong shape, not numeric, NaN or inf)."""
    if np.iscomplexobj(actions):  # type: ignore[arg-type]  # float64 would drop the imaginary part
        raise ValueError(f"{name} must be real, got a complex array")
    try:
        u = np.array(actions, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a numeric array of shape {shape}") from None
    if u.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {u.shape}")
    finite = np.isfinite(u).all(axis=-1)
    if not finite.all():
        bad = np.argwhere(~finite)[:8].tolist()
        raise ValueError(f"{name} are not finite (NaN or inf) at [sub-env, agent] {bad}")
    return u


class VectorShield:
    """One CBF policy for B sub-envs: the batched filter where there is one, else B filters.

    ``__call__(p, v, a_prev, k, u_nom, obstacles)`` (``obstacles``: one (M_b, 3) array per
    sub-env) returns a :class:`BatchStep` with the single-env shield's floats;
    ``reset_at(mask)`` restarts the filters of the sub-envs ``mask`` (as
    :meth:`SafetyShield.reset` does). ``batched`` says which path runs (``maps=True``: the
    sub-envs may have obstacles, so one filter per sub-env).
    """

    def __init__(
        self,
        policy: str,
        arena: ArenaEnv,
        num_envs: int,
        policy_options: dict[str, Any] | None = None,
        batch_solver: str = "loop",
        maps: bool = False,
    ) -> None:
        opts = dict(policy_options or {})
        if math.isfinite(arena.sensing_radius):  # as SafetyShield: the env's radius, unless given
            opts.setdefault("sensing_radius", arena.sensing_radius)
        self.n, self.num_envs = arena.n, num_envs
        filt = make_policy(policy, arena.params, **opts)
        self.name = filt.display_name or filt.name
        self.passthrough = type(filt) is Passthrough
        obstacles = maps or (
            arena.fixed_scenario is not None and arena.fixed_scenario.n_obstacles > 0
        )
        self.bf: BatchFilter | None = None
        self.filters: list[SafetyFilter] = []
        if not self.passthrough:
            self.bf = None if obstacles else batch_filter(filt, arena.n, batch_solver)
            if self.bf is not None:
                self.bf.reset(num_envs)
            else:
                self.filters = [filt] + [
                    make_policy(policy, arena.params, **opts) for _ in range(num_envs - 1)
                ]

    @property
    def batched(self) -> bool:
        """True when one lock-step batched filter (or the passthrough) serves all sub-envs."""
        return not self.filters

    def reset_at(self, mask: BoolArray) -> None:
        if self.bf is not None:
            self.bf.reset_at(mask)
        for b in np.flatnonzero(mask):
            if self.filters:
                self.filters[b].reset(self.n)

    def __call__(
        self,
        p: FloatArray,
        v: FloatArray,
        a_prev: FloatArray,
        k: NDArray[np.int64],
        u_nom: FloatArray,
        obstacles: Sequence[FloatArray],
    ) -> BatchStep:
        B, n = u_nom.shape[:2]
        if self.passthrough:  # Passthrough.__call__: u = u_nom, status NOMINAL
            z = np.zeros((B, n))
            return BatchStep(
                u_nom.copy(), np.full((B, n), NOMINAL, np.int8), np.zeros((B, n), bool), z, z
            )
        if self.bf is not None:
            X, xx = pair_differences(p, v)
            return self.bf.step(p, v, a_prev, u_nom, k, X, xx)
        u = np.empty((B, n, 2))
        status = np.empty((B, n), np.int8)
        infeasible = np.empty((B, n), bool)
        slack = np.empty((B, n))
        viol = np.empty((B, n))
        for b, filt in enumerate(self.filters):
            res = filt(PublicState(p[b], v[b], a_prev[b], int(k[b]), obstacles[b]), u_nom[b])
            u[b], status[b], infeasible[b] = res.u, res.status, res.infeasible
            slack[b], viol[b] = res.wall_slack, res.violation
        return BatchStep(u, status, infeasible, slack, viol)


class ArenaVectorEnv:
    """B arenas of :class:`~cbf_marl.envs.arena.ArenaEnv` stepped together as arrays.

    Spaces: ``single_observation_space`` / ``single_action_space`` are one agent's (those of
    ``parallel_env``); ``observation_space`` is ``Box((B, N, obs_dim))`` float32 and
    ``action_space`` ``Box(-max_accel, max_accel, (B, N, 2))`` float32.

    * ``reset(seed=s)`` -> ``(obs (B, N, obs_dim) float32, infos)``; sub-env b is seeded with
      ``s + b`` (``seed=None``: fresh entropy on the first reset, then each sub-env's generator
      continues). ``options={"scenario": sc}`` pins every sub-env's scenario for this reset.
    * ``step(actions (B, N, 2))`` -> ``(obs, rewards (B, N) float64, terminations (B, N) bool,
      truncations (B, N) bool, infos)``. Out-of-box components are clipped and counted in
      ``infos["accel_clipped"]``; a wrong shape, NaN or inf raise a ValueError naming
      ``actions``. With a shield, ``actions`` are the nominal accelerations (the filter's
      output is clipped, as :class:`cbf_marl.shield.SafetyShield` does).
    * ``infos``: a dict of plain numeric arrays, the keys of ``parallel_env``'s per-agent infos
      (:data:`cbf_marl.envs.infos.ARENA_INFO_KEYS`, ``cost`` included, plus the shield's
      ``SHIELD_INFO_KEYS`` with a shield), each (B, N) (float64, int64 or bool;
      ``filter_u_nominal`` and ``filter_u_safe`` (B, N, 2)).
    * Autoreset: ``AutoresetMode.SAME_STEP``; final observations and infos in
      ``infos["final_obs"]`` / ``infos["final_info"]`` with masks ``_final_obs`` /
      ``_final_info`` (module docstring, docs/env.md "Vectorised env").

    State arrays (read-only, replaced or updated every step): ``p``, ``v``, ``a_prev``,
    ``goals``, ``starts`` (B, N, 2), ``num_steps`` (B,), the maps ``obstacles`` (B, M, 3)
    (rows (c_x, c_y, rho), zero padding from ``n_obstacles[b]`` on) and ``n_obstacles``
    (B,) int, and the per-agent info arrays.

    Args:
        num_envs: B, the number of arenas.
        shield: None (no filter) or a policy registry key (``"pcca"``, ``"centralized"``,
            ``"none"``: passthrough with the ``filter_*`` infos).
        policy_options: options of the shield's policy (``shielded_env``'s).
        scenarios: one fixed scenario per sub-env (B of them; excludes ``scenario``): sub-env b
            is ``parallel_env(scenario=scenarios[b], observed_obstacles=K)``, K the given
            ``observed_obstacles`` (default: min(4, the most obstacles of a scenario)).
        **env_kwargs: ``arena_v0.parallel_env``'s keyword arguments (no ``render_mode``).
    """

    metadata: dict[str, Any] = {
        "name": "arena_v0",
        "autoreset_mode": AutoresetMode.SAME_STEP,
    }

    def __init__(
        self,
        num_envs: int = 1,
        shield: str | None = None,
        policy_options: dict[str, Any] | None = None,
        batch_solver: str = "loop",
        scenarios: Sequence[Scenario] | None = None,
        maps: bool = False,
        **env_kwargs: Any,
    ) -> None:
        self.num_envs = check_num_envs(num_envs)
        check_batch_solver(batch_solver)
        if env_kwargs.get("render_mode") is not None:
            raise ValueError("render_mode is not supported by the vector env (use parallel_env)")
        if shield is not None and not isinstance(shield, str):
            raise ValueError(f"shield must be None or a policy key, got {shield!r}")
        if policy_options and shield is None:
            raise ValueError("policy_options need a shield")
        self._fixed_scenarios: list[Scenario] | None = None
        if scenarios is not None:
            scenarios = list(scenarios)
            if env_kwargs.get("scenario") is not None:
                raise ValueError("scenarios and scenario exclude each other")
            if len(scenarios) != self.num_envs or not all(
                isinstance(sc, Scenario) for sc in scenarios
            ):
                raise ValueError(
                    f"scenarios must be a sequence of num_envs = {self.num_envs} Scenario "
                    f"objects, got {len(scenarios)} items"
                )
            if env_kwargs.get("observed_obstacles") is None:
                env_kwargs["observed_obstacles"] = min(4, max(sc.n_obstacles for sc in scenarios))
            env_kwargs.setdefault("n_agents", scenarios[0].n_agents)
            self._fixed_scenarios = scenarios
            maps = True
        self.arena = ArenaEnv(**env_kwargs)  # validates the arguments; the per-env constants
        a = self.arena
        for b, sc in enumerate(self._fixed_scenarios or ()):
            a._check_scenario(sc, a.params, f"scenarios[{b}]")
        self.params, self.n = a.params, a.n
        self.max_cycles, self.max_accel = a.max_cycles, a.max_accel
        self.reward_weights = a.reward_weights
        self.obs_dim, self.observed_obstacles = a.obs_dim, a.observed_obstacles
        self.fixed_scenario = a.fixed_scenario
        self.possible_agents = list(a.possible_agents)
        self.single_observation_space = a.observation_space(a.possible_agents[0])
        self.single_action_space = a.action_space(a.possible_agents[0])
        B, n = self.num_envs, self.n
        so, sa = self.single_observation_space, self.single_action_space
        self.observation_space = spaces.Box(
            np.broadcast_to(so.low, (B, n, self.obs_dim)),
            np.broadcast_to(so.high, (B, n, self.obs_dim)),
            dtype=np.float32,
        )
        self.action_space = spaces.Box(
            np.broadcast_to(sa.low, (B, n, 2)),
            np.broadcast_to(sa.high, (B, n, 2)),
            dtype=np.float32,
        )
        self.shield = (
            None
            if shield is None
            else VectorShield(shield, a, B, policy_options, batch_solver, maps=maps)
        )
        self.info_keys = ARENA_INFO_KEYS + (() if self.shield is None else SHIELD_INFO_KEYS)
        self._arena_info_keys = self.info_keys  # those of _infos (a subclass may add keys)
        self._others = a._others
        self._gens: list[np.random.Generator] | None = None
        self._scenarios: list[Scenario] = []
        self._started = False
        self._init_arrays()

    # ----- state ----------------------------------------------------------------------------
    def _init_arrays(self) -> None:
        B, n = self.num_envs, self.n
        self.p = np.zeros((B, n, 2))
        self.v = np.zeros((B, n, 2))
        self.goals = np.zeros((B, n, 2))
        self.starts = np.zeros((B, n, 2))
        self.a_prev = np.zeros((B, n, 2))
        self.num_steps = np.zeros(B, dtype=np.int64)
        self.accel_clipped = np.zeros((B, n), dtype=np.int64)
        obst = (
            self.fixed_scenario.obstacles if self.fixed_scenario is not None else np.zeros((0, 3))
        )
        self._maps: list[FloatArray] = (  # sub-env b's obstacles (M_b, 3)
            [sc.obstacles for sc in self._fixed_scenarios]
            if self._fixed_scenarios is not None
            else [obst] * B
        )
        m0 = self._maps[0]  # every sub-env has the map self._maps[0]:
        self._shared_map = all(o is m0 or np.array_equal(o, m0) for o in self._maps)
        self._pad_maps()
        if self.shield is not None:
            self.u_nominal = np.zeros((B, n, 2))
            self.filter_result = BatchStep(
                np.zeros((B, n, 2)),
                np.full((B, n), STATUS_RESET, np.int8),
                np.zeros((B, n), bool),
                np.zeros((B, n)),
                np.zeros((B, n)),
            )
            self.n_infeasible = np.zeros((B, n), dtype=np.int64)

    def _pad_maps(self) -> None:
        """``obstacles`` (B, M, 3), zero padded, and ``n_obstacles`` (B,) from ``_maps``."""
        self.n_obstacles = np.array([len(o) for o in self._maps], dtype=np.int64)
        self.obstacles = np.zeros((self.num_envs, int(self.n_obstacles.max(initial=0)), 3))
        for b, o in enumerate(self._maps):
            self.obstacles[b, : len(o)] = o

    def _measure_rows(self, rows: NDArray[np.intp]) -> Measures:
        """:func:`measure` of the sub-envs ``rows``: one call over the batch while the map is
        shared, else one call per sub-env with its own map (the single env's floats)."""
        if self._shared_map:
            return measure(self.p[rows], self.v[rows], self.goals[rows], self.params,
                           self._maps[0])
        ms = [
            measure(self.p[b], self.v[b], self.goals[b], self.params, self._maps[b]) for b in rows
        ]
        vi = SafetyViolations(*(np.stack(x) for x in zip(*(m.violations for m in ms), strict=True)))
        return Measures(
            np.stack([m.D for m in ms]), vi,
            *(np.stack(x) for x in zip(*(m[2:] for m in ms), strict=True)),
        )

    def _set_measures(self, m: Measures, rows: Any = slice(None)) -> None:
        if isinstance(rows, slice):
            self._D, self.violations = m.D, m.violations
            self.h_agents, self.min_distance = m.h_agents, m.min_distance
            self._goal_d2, self.converged = m.goal_d2, m.converged
            return
        self._D[rows] = m.D
        for old, new in zip(self.violations, m.violations, strict=True):
            old[rows] = new
        self.h_agents[rows], self.min_distance[rows] = m.h_agents, m.min_distance
        self._goal_d2[rows], self.converged[rows] = m.goal_d2, m.converged

    def _scenario_of(self, b: int, options: dict[str, Any] | None) -> Scenario:
        scenario = None if options is None else options.get("scenario")
        if scenario is not None:
            self.arena._check_scenario(scenario, self.params, "options['scenario']")
            return scenario
        if self.fixed_scenario is not None:
            return self.fixed_scenario
        if self._fixed_scenarios is not None:
            return self._fixed_scenarios[b]
        assert self._gens is not None
        return sample_scenario(self._gens[b], self.params)

    def reset_at(self, mask: BoolArray, options: dict[str, Any] | None = None) -> None:
        """Start new episodes in the sub-envs ``mask`` (B,) bool: scenarios from each
        sub-env's generator, state, counters, measures and the shield's memory, exactly as
        ``parallel_env.reset()`` (and ``SafetyShield.reset``) set them. Reset and autoreset
        both come here."""
        rows = np.flatnonzero(mask)
        if rows.size == 0:
            return
        for b in rows:
            sc = self._scenario_of(int(b), options)
            self.starts[b] = sc.starts
            self.goals[b] = sc.goals
            self.v[b] = sc.velocities
            self._maps[b] = sc.obstacles
        m0 = self._maps[0]
        self._shared_map = all(o is m0 or np.array_equal(o, m0) for o in self._maps)
        self._pad_maps()
        self.p[rows] = self.starts[rows]
        self.a_prev[rows] = 0.0
        self.num_steps[rows] = 0
        self.accel_clipped[rows] = 0
        m = self._measure_rows(rows)
        if rows.size == self.num_envs:  # reset(): every sub-env (the first call included)
            self._set_measures(m)
            self.episode_cost = m.violations.cost.copy()
            self.h_min_agents = m.h_agents.copy()
            self.collided = m.h_agents < 0.0
            self._arrived = m.converged.copy()
            self._goal_d = np.sqrt(m.goal_d2)
        else:
            self._set_measures(m, rows)
            self.episode_cost[rows] = m.violations.cost
            self.h_min_agents[rows] = m.h_agents
            self.collided[rows] = m.h_agents < 0.0
            self._arrived[rows] = m.converged
            self._goal_d[rows] = np.sqrt(m.goal_d2)
        if self.shield is not None:
            self.shield.reset_at(mask)
            self.n_infeasible[rows] = 0
            self.u_nominal[rows] = 0.0
            r = self.filter_result
            r.u[rows], r.status[rows], r.infeasible[rows] = 0.0, STATUS_RESET, False
            r.wall_slack[rows], r.violation[rows] = 0.0, 0.0
        self._started = True

    # ----- vector API -----------------------------------------------------------------------
    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        """Reset every sub-env (sub-env b seeded with ``seed + b``); returns (obs, infos)."""
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer))):
            raise ValueError(f"seed must be an integer or None, got {seed!r}")
        if seed is not None or self._gens is None:
            self._gens = [
                seeding.np_random(None if seed is None else int(seed) + b)[0]
                for b in range(self.num_envs)
            ]
        self.reset_at(np.ones(self.num_envs, bool), options)
        return self._observations(), self._infos()

    def step(
        self, actions: Any
    ) -> tuple[NDArray[np.float32], FloatArray, BoolArray, BoolArray, dict[str, Any]]:
        """Step every sub-env (class docstring); finished sub-envs autoreset (SAME_STEP)."""
        if not self._started:
            raise RuntimeError("call reset() before step()")
        u = check_actions(actions, (self.num_envs, self.n, 2))
        if self.shield is not None:
            big = (np.abs(u) > MAX_NOMINAL).any(axis=-1)
            if big.any():
                raise ValueError(
                    f"nominal actions exceed {MAX_NOMINAL:g} m/s^2 at [sub-env, agent] "
                    f"{np.argwhere(big)[:8].tolist()} (the CBF QP is meaningless at that "
                    "scale); give nominals within the action box"
                )
        return self._finish(*self._advance(u))

    def _advance(self, u: FloatArray) -> tuple[FloatArray, BoolArray, BoolArray]:
        """Filter (with a shield), clip and apply the validated accelerations u (B, N, 2);
        returns (rewards, terminated (B,), truncated (B,)), before any autoreset."""
        if self.shield is not None:
            res = self.shield(self.p, self.v, self.a_prev, self.num_steps, u, self._maps)
            self.filter_result, self.u_nominal = res, u
            self.n_infeasible = self.n_infeasible + res.infeasible
            u = np.array(res.u, dtype=np.float64)
        m = self.max_accel
        over = np.abs(u) > m  # dynamics.clip_accel, per sub-env
        if over.any():
            self.accel_clipped = self.accel_clipped + np.count_nonzero(over, axis=-1)
            u = np.clip(u, -m, m)  # the identity on the components inside the box
        return self._apply(u)

    def _finish(
        self, rewards: FloatArray, terminated: BoolArray, truncated: BoolArray
    ) -> tuple[NDArray[np.float32], FloatArray, BoolArray, BoolArray, dict[str, Any]]:
        """Observations and infos, then the autoreset of the finished sub-envs (SAME_STEP)."""
        n = self.n
        obs = self._observations()
        infos = self._infos()
        done = terminated | truncated
        if done.any():
            infos["final_obs"], infos["_final_obs"] = obs, done.copy()
            infos["final_info"], infos["_final_info"] = dict(infos), done.copy()
            del infos["final_info"]["final_obs"], infos["final_info"]["_final_obs"]
            self.reset_at(done)
            obs = self._observations()
            infos.update(self._infos())
        terms = np.repeat(terminated[:, None], n, axis=1)
        truncs = np.repeat(truncated[:, None], n, axis=1)
        return obs, rewards, terms, truncs, infos

    def _apply(self, u: FloatArray) -> tuple[FloatArray, BoolArray, BoolArray]:
        """ArenaEnv._apply on every sub-env: ZOH step, measures, cost, rewards, the end."""
        rewards = advance(self, u)
        terminated = np.asarray(self.converged.all(axis=1))
        truncated = np.asarray(self.num_steps >= self.max_cycles)
        return rewards, terminated, truncated

    def _measure(self) -> None:
        self._set_measures(self._measure_rows(np.arange(self.num_envs)))

    def _observations(self) -> NDArray[np.float32]:
        if self._shared_map:
            return observations(
                self.p, self.v, self.goals, self.a_prev, self._others, self.obs_dim,
                self.observed_obstacles, self._maps[0],
            )
        return np.stack([
            observations(
                self.p[b], self.v[b], self.goals[b], self.a_prev[b], self._others, self.obs_dim,
                self.observed_obstacles, self._maps[b],
            )
            for b in range(self.num_envs)
        ])

    def _infos(self) -> dict[str, Any]:
        """The per-agent infos as (B, N) arrays (``arena_infos`` / ``shield_infos`` keys)."""
        vi = self.violations
        cols: tuple[Any, ...] = (
            self.h_agents,
            self.h_min_agents,
            self.min_distance,
            self.collided,
            self.converged,
            self.accel_clipped,
            vi.n_contacts,
            vi.outside,
            vi.cost,
            vi.depth,
            self.episode_cost,
            vi.n_obstacle_contacts,
        )
        if self.shield is not None:
            r = self.filter_result
            cols += (
                r.status.astype(np.int64),
                r.infeasible,
                r.violation,
                r.wall_slack,
                self.u_nominal,
                r.u,
                self.n_infeasible,
            )
        return {k: np.array(c) for k, c in zip(self._arena_info_keys, cols, strict=True)}

    def close(self) -> None:
        """Nothing to release (no renderer)."""


def vector_env(
    num_envs: int = 1,
    shield: str | None = None,
    *,
    policy_options: dict[str, Any] | None = None,
    batch_solver: str = "loop",
    scenarios: Sequence[Scenario] | None = None,
    **env_kwargs: Any,
) -> ArenaVectorEnv:
    """B arenas as one :class:`ArenaVectorEnv` (keyword arguments of ``parallel_env``).

    ``batch_solver`` (:data:`cbf_marl.qp_batch.BATCH_SOLVERS`): how the batched shield solves
    its QPs: ``"loop"`` (default) the filter's own solver per QP, the single-env shield's
    floats bit for bit; ``"pdas"`` all QPs of a step at once (:mod:`cbf_marl.qp_batch`), the
    same optimum to solver tolerance (not the same floats), 2-3x faster (docs/scale.md,
    "Batched shield"). Infeasible QPs take the shield's fallback either way. ``scenarios``:
    one fixed scenario (map) per sub-env (:class:`ArenaVectorEnv`)."""
    return ArenaVectorEnv(
        num_envs, shield, policy_options, batch_solver, scenarios=scenarios, **env_kwargs
    )
