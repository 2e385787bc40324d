"""The arena as a shared-policy RL environment (``arena_rl_v0``): features in, normalized actions
out, optional CBF shield in the loop.

:class:`SharedPolicyEnv` is a PettingZoo ParallelEnv over :class:`cbf_marl.shield.SafetyShield`
(itself over :class:`cbf_marl.envs.arena.ArenaEnv`). Every agent has the same spaces, so one
policy can drive all of them (parameter sharing):

* observation: :func:`cbf_marl.rl.features.rl_features` (goal-relative, the K nearest others
  sorted by distance, wall distance), ``Box(-clip, clip, (13 + 6 K,), float32)``;
  ``state()`` / ``state_space``: :func:`cbf_marl.rl.features.rl_state`, normalised alike,
  ``Box(-clip, clip, (8 N,), float32)``;
* action: a normalized ``a_i`` in ``Box(-1, 1, (2,), float32)``; the nominal acceleration is
  ``accel_scale * clip(a_i, -1, 1)`` (components outside [-1, 1] are counted in
  ``infos[agent]["action_clipped"]``). The shield filters the nominal with the chosen CBF
  policy (``shield="none"``, the default: no filter) and the arena steps with the *filtered*
  accelerations;
* terminations (all agents converged at once, or with ``terminate_on_arrival`` per agent),
  truncations (``max_cycles``) and infos: those of the arena and the shield's flat ``filter_*``
  keys (docs/env.md) plus ``action_clipped``, the safety cost included.

Rewards (docs/env.md, "Rewards of arena_rl_v0"): the arena's terms (progress, collision, wall,
arrival, effort; weights ``reward_progress`` ... ``reward_effort``, see :class:`ArenaEnv`) plus
the terms of the shared-policy task (:func:`task_rewards`), added to every
agent i. Default weights: :data:`cbf_marl.rl.rewards.ARENA_RL_REWARDS`.

| Term         | Weight kwarg                    | Value                                        |
|--------------|---------------------------------|----------------------------------------------|
| success      | ``reward_success``              | 1 on the step the episode terminates          |
| intervention | ``reward_intervention``         | ``|u_i - u_0i|^2 / INTERVENTION_SCALE^2``,   |
|              |                                 | how much the shield (and the env's clip)     |
|              |                                 | changed u_0i (fixed 5 m/s^2, not the action  |
|              |                                 | scale: a residual's small scale would blow   |
|              |                                 | up the shield's clipping of the LQR part)    |
| proximity    | ``reward_proximity``            | ``max(0, 1 - gap_i / proximity_margin)``,    |
|              |                                 | gap_i = min_j |xi_ij| - 2 r0 (at the new state)|
| time         | ``reward_time``                 | 1 on every step (a team clock: the episode,   |
|              |                                 | and the clock, stop when all have converged)  |
| overlap      | ``reward_overlap``              | ``max(0, -h_i)``, the depth of agent i's worst |
|              |                                 | overlap in barrier units (m^2), the h_min metric|
| cost         | ``reward_cost``                 | ``c_i = infos[agent]["cost"]``, the safety cost |
|              |                                 | (fixed: cost penalty; -lambda: PPO-Lagrangian)  |
| distance     | ``reward_distance``             | ``d_i = |g_i - p_i|`` (m)                       |
| goal         | ``reward_goal``                 | 1 on every step agent i is converged            |

The success term is a team reward: an agent alone at its goal earns the arena's one-off arrival
bonus, but the episode (and the paper's success criterion) needs all of them there at once. The
intervention term teaches the nominal not to lean on the shield (pushing against a neighbour
keeps the pair at h ~ 0, where discrete-time filters let |xi| dip just below 2 r0); the
proximity term, graded over the last ``proximity_margin`` (1 m) before contact, does the same
before the shield even acts, where the binary collision term gives no gradient.

Per-agent termination (``terminate_on_arrival=True``): on the step agent i is first converged
it is terminated (``terminations[i]`` True, its last observation, reward and infos returned)
and leaves ``agents``; afterwards it is absent from every dict and takes no action, but it stays
in the arena, where the others (and the shield) still see it, holding its goal with the arena's
LQR (``params.lqr_q``) as its nominal. The episode ends when every agent has terminated (or at
``max_cycles``, truncating the live ones). Default off: SuperSuit's vector env needs every agent
alive (use ``supersuit.black_death_v3`` with the option).

``reset`` returns the same flat infos as ``step`` (the arena's, the shield's ``filter_*`` keys
and ``action_clipped``, docs/env.md), the cost included. ``reset_infos=False`` returns empty
ones instead: SuperSuit's vector env merges the reset infos of the next episode into the final
step's infos (they would overwrite the final ``h_min``, ``collided``, ``episode_cost`` ...);
:class:`cbf_marl.rl.vec_env.SuperSuitVecEnv` keeps them apart without it.

Example::

    env = SharedPolicyEnv(shield="pcca", max_cycles=400)
    obs, _ = env.reset(seed=0)
    while env.agents:
        obs, rew, term, trunc, infos = env.step({a: policy(obs[a]) for a in env.agents})
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray
from pettingzoo import ParallelEnv

from cbf_marl.envs.arena import ArenaEnv
from cbf_marl.envs.infos import RL_INFO_KEYS
from cbf_marl.params import ArenaParams
from cbf_marl.policies.nominal import PathNominal, reset_nominal
from cbf_marl.rl.features import (
    RLSpec,
    count_clipped,
    lqr_axis_gains,
    nominal_accel,
    rl_features,
    rl_state,
)
from cbf_marl.rl.rewards import ARENA_REWARD_KEYS, ARENA_RL_REWARDS
from cbf_marl.scenarios import Scenario
from cbf_marl.scenes import SCENES, named_scenario
from cbf_marl.shield import SafetyShield

__all__ = [
    "DEFAULT_BARRIER_MARGIN",
    "DEFAULT_MAX_CYCLES",
    "DEFAULT_SHIELD",
    "INTERVENTION_SCALE",
    "TASK_REWARDS",
    "SharedPolicyEnv",
    "task_rewards",
]

#: the training horizon: 400 steps = 20 s, ample for LQR-like agents to converge (~15 s)
DEFAULT_MAX_CYCLES = 400

#: m (m^2) of the shields' barrier r^2 = (2 r0)^2 + m (eq. h_ij) when ``params`` is not given: the
#: paper's Table II method (m = the measured |h_min| without a margin) applied to SB3 PPO's default
#: policy behind PCCA, whose h_min was -0.07 to -0.19 over its 500k-1M checkpoints (docs/env.md,
#: "Shield margin"); h_min is always measured against the true 2 r0
DEFAULT_BARRIER_MARGIN = 0.2

#: normalisation of the intervention term (m/s^2): the plain policy's default action scale, fixed so
#: that a residual with a small scale is not punished more for the shield clipping its LQR part
INTERVENTION_SCALE = 5.0

#: the shared-policy task's reward weights (module docstring), attributes of SharedPolicyEnv
TASK_REWARDS = (
    "reward_success",
    "reward_intervention",
    "reward_proximity",
    "reward_overlap",
    "reward_cost",
    "reward_time",
    "reward_distance",
    "reward_goal",
)


def task_rewards(
    w: Any,
    a_prev: NDArray[np.float64],
    u_nom: NDArray[np.float64],
    h_agents: NDArray[np.float64],
    min_distance: NDArray[np.float64],
    cost: NDArray[np.float64],
    terminated: NDArray[np.bool_],
    goal_distance: NDArray[np.float64] | None = None,
    converged: NDArray[np.bool_] | None = None,
) -> NDArray[np.float64] | None:
    """The shared-policy task's terms added to the arena's rewards (module docstring), or None
    when every weight is 0: arrays (..., N) (or (..., N, 2)) after the step, ``terminated``
    (...,) the team's end, ``goal_distance`` d_i = |g_i - p_i| and ``converged`` (..., N)
    (needed by the distance and goal terms); ``w`` has the weights (a SharedPolicyEnv, or the
    vector env). One function for the single env and the vector env (leading batch axes, the
    same floats)."""
    if not any(getattr(w, name) for name in TASK_REWARDS):
        return None
    du = (a_prev - u_nom) / INTERVENTION_SCALE  # a_prev: what was applied
    extra = w.reward_intervention * np.einsum("...j,...j->...", du, du)
    extra = extra + w.reward_overlap * np.maximum(-h_agents, 0.0)
    extra = extra + w.reward_cost * cost + w.reward_time
    if w.reward_proximity and a_prev.shape[-2] > 1:
        gap = min_distance - 2.0 * w.params.agent_radius
        extra = extra + w.reward_proximity * np.clip(1.0 - gap / w.proximity_margin, 0.0, 1.0)
    extra = np.where(terminated[..., None], extra + w.reward_success, extra)
    if w.reward_distance or w.reward_goal:
        if goal_distance is None or converged is None:
            raise ValueError("reward_distance and reward_goal need goal_distance and converged")
        extra = extra + w.reward_distance * goal_distance
        extra = extra + w.reward_goal * converged
    return extra


#: the default shield of ``arena_rl_v0`` and :class:`SharedPolicyEnv`: none (the task as it is;
#: ``shield="pcca"`` etc. put a CBF filter in the loop; ``cbf-marl train`` passes its own)
DEFAULT_SHIELD = "none"


def parse_scenes(scenes: str | Sequence[str] | None) -> tuple[str, ...]:
    """Scene names of ``scenes=`` / ``--scene`` (a comma string or a sequence), checked."""
    if scenes is None:
        return ()
    names = scenes.split(",") if isinstance(scenes, str) else list(scenes)
    out = tuple(str(x).strip() for x in names if str(x).strip())
    for name in out:
        if name not in SCENES:
            raise ValueError(f"unknown scene {name!r}; known scenes: {', '.join(SCENES)}")
    return out


class SharedPolicyEnv(ParallelEnv):
    """The shielded arena with the shared policy's observations and actions (module docstring).

    Args:
        shield: a policy registry key (``"centralized"``, ``"pcca"``, ...) or ``"none"`` (the
            default, :data:`DEFAULT_SHIELD`); a comma list (``"pcca,centralized"``) cycles
            through them, one per episode, starting at ``seed % len`` on a seeded reset (so
            arena k of a vector env starts at shield k).
        spec: the observation/action interface (:class:`RLSpec`).
        params: arena parameters (paper defaults); ``n_agents`` overrides its agent count.
        n_agents: number of agents.
        max_cycles: episode length in steps (default 400 = 20 s).
        render_mode: passed to the arena.
        scenario: a fixed scenario for every episode (default: random ones).
        scenes: benchmark scenes (:data:`cbf_marl.scenes.SCENES` names, a comma string or a
            sequence) drawn instead: episode k is ``named_scenario(scenes[k % len], N,
            params, seed=s_k)`` with s_k from the env's own generator (seeded by
            ``reset(seed)``, which also sets k = seed, as for the shields: arena k of a vector
            env starts at scene k), a mix of layouts; the obstacles are the scene's.
        barrier_margin: m >= 0 of the shield's barrier r^2 = (2 r0)^2 + m (eq. h_ij; the
            arena measures contact, cost and h_min against the true 2 r0). None (default):
            ``params.barrier_margin`` when ``params`` is given, else
            :data:`DEFAULT_BARRIER_MARGIN`.
        policy_options: options of the shield's policy (e.g. ``{"lowpass_tau": 0.1}``).
        reward_success: weight of the team success term (module docstring).
        reward_intervention: weight of the shield-intervention term (module docstring).
        reward_proximity: weight of the proximity term (module docstring).
        proximity_margin: the gap (m) below which the proximity term starts.
        reward_overlap: weight of the overlap-depth term (module docstring).
        reward_cost: weight of the safety cost c_i (module docstring).
        reward_time: weight of the per-step team clock (module docstring).
        reward_distance: weight of the distance to the goal, per step (module docstring).
        reward_goal: weight of the per-step at-goal term (module docstring).
        terminate_on_arrival: per-agent termination: an agent that converges is terminated
            and leaves ``agents`` (module docstring, "Per-agent termination").
        max_accel: the arena's per-component action bound (None: its default).
        reset_infos: return the infos at reset too (module docstring).
        arena_radius: R0 (default: the paper's, scaled with ``n_agents``; see ArenaEnv).
        **reward_weights: the arena's ``reward_progress``, ``reward_collision``, ...
            (defaults: :data:`cbf_marl.rl.rewards.ARENA_RL_REWARDS`).
    """

    metadata = {
        "render_modes": ["human", "rgb_array"],
        "name": "arena_rl_v0",
        "is_parallelizable": True,
        "render_fps": 20,
    }

    def __init__(
        self,
        shield: str = DEFAULT_SHIELD,
        spec: RLSpec | None = None,
        params: ArenaParams | None = None,
        n_agents: int | None = None,
        max_cycles: int = DEFAULT_MAX_CYCLES,
        render_mode: str | None = None,
        scenario: Scenario | None = None,
        policy_options: dict[str, Any] | None = None,
        reward_success: float = ARENA_RL_REWARDS["reward_success"],
        reward_intervention: float = ARENA_RL_REWARDS["reward_intervention"],
        reward_proximity: float = ARENA_RL_REWARDS["reward_proximity"],
        proximity_margin: float = 1.0,
        reward_overlap: float = ARENA_RL_REWARDS["reward_overlap"],
        reward_cost: float = ARENA_RL_REWARDS["reward_cost"],
        reward_time: float = ARENA_RL_REWARDS["reward_time"],
        reward_distance: float = ARENA_RL_REWARDS["reward_distance"],
        reward_goal: float = ARENA_RL_REWARDS["reward_goal"],
        terminate_on_arrival: bool = False,
        reset_infos: bool = True,
        arena_radius: float | None = None,
        max_accel: float | None = None,
        scenes: str | Sequence[str] | None = None,
        barrier_margin: float | None = None,
        **reward_weights: float,
    ) -> None:
        self.spec = spec or RLSpec()
        if not isinstance(self.spec, RLSpec):
            raise ValueError(f"spec must be an RLSpec, got {type(self.spec).__name__}")
        if not isinstance(shield, str) or not shield.strip():
            raise ValueError(f"shield must be a policy name or 'none', got {shield!r}")
        if not isinstance(terminate_on_arrival, (bool, np.bool_)):
            raise ValueError(
                f"terminate_on_arrival must be True or False, got {terminate_on_arrival!r}"
            )
        if params is None and n_agents is None and isinstance(scenario, Scenario):
            n_agents = scenario.n_agents  # as ArenaEnv without params
        if barrier_margin is None:
            barrier_margin = DEFAULT_BARRIER_MARGIN if params is None else params.barrier_margin
        elif isinstance(barrier_margin, bool) or not isinstance(barrier_margin, (int, float)):
            raise ValueError(
                f"barrier_margin must be a number >= 0 or None, got {barrier_margin!r}"
            )
        # r^2 = (2 r0)^2 + m (eq. h_ij); ArenaParams rejects m < 0 and non-finite m by name
        params = dataclasses.replace(params or ArenaParams(), barrier_margin=float(barrier_margin))
        arena_weights = {k: ARENA_RL_REWARDS[k] for k in ARENA_REWARD_KEYS}
        arena_weights.update(reward_weights)  # unknown names: ArenaEnv's TypeError
        self.arena = ArenaEnv(
            params,
            n_agents=n_agents,
            max_cycles=max_cycles,
            render_mode=render_mode,
            scenario=scenario,
            arena_radius=arena_radius,
            max_accel=max_accel,
            observed_obstacles=None,  # the default: a fixed scenario's obstacles
            **arena_weights,
        )
        self.reset_infos = bool(reset_infos)
        self.terminate_on_arrival = bool(terminate_on_arrival)
        weights = {
            "reward_success": reward_success,
            "reward_intervention": reward_intervention,
            "reward_proximity": reward_proximity,
            "proximity_margin": proximity_margin,
            "reward_overlap": reward_overlap,
            "reward_cost": reward_cost,
            "reward_time": reward_time,
            "reward_distance": reward_distance,
            "reward_goal": reward_goal,
        }
        for name, w in weights.items():
            if isinstance(w, bool) or not isinstance(w, (int, float)) or not np.isfinite(w):
                raise ValueError(f"{name} must be a finite number, got {w!r}")
        if proximity_margin <= 0:
            raise ValueError(f"proximity_margin must be > 0, got {proximity_margin!r}")
        self.reward_success = float(reward_success)
        self.reward_intervention = float(reward_intervention)
        self.reward_proximity = float(reward_proximity)
        self.proximity_margin = float(proximity_margin)
        self.reward_overlap = float(reward_overlap)
        self.reward_cost = float(reward_cost)  # written by LagrangianCallback every rollout
        self.reward_time = float(reward_time)
        self.reward_distance = float(reward_distance)
        self.reward_goal = float(reward_goal)
        # a comma list cycles the shields over episodes (arena k of a vector env starts at k)
        self.shield_names = tuple(name.strip() for name in shield.split(","))
        self.shields = [
            SafetyShield(self.arena, name, **dict(policy_options or {}))
            for name in self.shield_names
        ]
        self.shield = self.shields[0]
        self.shield_name = self.shield_names[0]
        self._episode = 0
        self.params = self.arena.params
        self.render_mode = render_mode
        self.possible_agents = list(self.arena.possible_agents)
        self._index = {name: i for i, name in enumerate(self.possible_agents)}
        self.agents: list[str] = []
        n = len(self.possible_agents)
        self.action_clipped = np.zeros(n, dtype=np.int64)
        self.live = np.zeros(n, dtype=bool)
        self._hold_gains = lqr_axis_gains(self.params.lqr_q)
        self.scenes = parse_scenes(scenes)
        if self.scenes and scenario is not None:
            raise ValueError("scenes and scenario exclude each other")
        for name in self.scenes:  # the scene must fit this arena: fail now, not at reset
            named_scenario(name, n, self.params, seed=0)
        self._scene_rng = np.random.default_rng(0)
        #: the residual's base nominal when it is the path nominal (spec.residual_base)
        self.base: PathNominal | None = (
            PathNominal(self.params) if self.spec.residual_base == "path" else None
        )
        c = np.float32(self.spec.clip)
        self.observation_spaces = {
            a: spaces.Box(-c, c, (self.spec.dim,), np.float32) for a in self.possible_agents
        }
        self.action_spaces = {
            a: spaces.Box(-1.0, 1.0, (2,), np.float32) for a in self.possible_agents
        }
        self.state_space = spaces.Box(-c, c, (8 * n,), np.float32)

    def observation_space(self, agent: str) -> spaces.Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        return self.action_spaces[agent]

    @property
    def reward_weights(self) -> dict[str, float]:
        """Every reward weight in force (the arena's and the task's), by kwarg name."""
        w = self.arena.reward_weights
        return {
            **{k: getattr(w, k) for k in ARENA_REWARD_KEYS},
            **{k: getattr(self, k) for k in TASK_REWARDS},
        }

    def features(self) -> NDArray[np.float32]:
        """Every agent's observation at the current state, shape (N, spec.dim)."""
        a = self.arena
        return rl_features(a.p, a.v, a.goals, a.a_prev, a.params, self.spec, a.scenario.obstacles)

    def _obs_dict(self, names: list[str]) -> dict[str, NDArray[np.float32]]:
        f = self.features()
        return {name: f[self._index[name]] for name in names}

    def _add_infos(self, infos: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
        for name, info in infos.items():
            info[RL_INFO_KEYS[0]] = int(self.action_clipped[self._index[name]])
        return infos

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, NDArray[np.float32]], dict[str, dict[str, Any]]]:
        if seed is not None:
            self._episode = seed
        k = self._episode % len(self.shields)
        self.shield, self.shield_name = self.shields[k], self.shield_names[k]
        self._episode += 1
        if self.scenes and not (options and options.get("scenario") is not None):
            if seed is not None:
                self._scene_rng = np.random.default_rng(seed)
            name = self.scenes[(self._episode - 1) % len(self.scenes)]
            sc = named_scenario(name, len(self.possible_agents), self.params,
                                seed=int(self._scene_rng.integers(2**31)))
            options = {**(options or {}), "scenario": sc}
        _, infos = self.shield.reset(seed=seed, options=options)
        if self.base is not None:
            reset_nominal(self.base, self.arena.goals, self.arena.scenario.obstacles)
        self.agents = list(self.arena.agents)
        self.live = np.ones(len(self.possible_agents), dtype=bool)
        self.action_clipped = np.zeros(len(self.possible_agents), dtype=np.int64)
        if not self.reset_infos:
            return self._obs_dict(self.agents), {a: {} for a in self.agents}
        return self._obs_dict(self.agents), self._add_infos(infos)

    def _actions_array(self, actions: dict[str, Any]) -> NDArray[np.float64]:
        """The normalized actions (N, 2) of a dict over the live agents (zeros elsewhere)."""
        a = self.arena
        if self.live.all():
            return a.actions_to_array(actions)
        dead = sorted(str(k) for k in actions if k in self._index and not self.live[self._index[k]])
        if dead:
            raise ValueError(f"bad actions dict: agents {dead} are terminated (agents are "
                             f"{self.agents})")
        full = {name: actions[name] if name in actions or self.live[i] else np.zeros(2)
                for i, name in enumerate(self.possible_agents)}
        unknown = sorted(str(k) for k in actions if k not in self._index)
        if unknown:
            raise ValueError(f"bad actions dict: unknown agents {unknown} (agents are "
                             f"{self.agents})")
        missing = [name for name in self.agents if name not in actions]
        if missing:
            raise ValueError(f"bad actions dict: no action for live agents {missing}")
        return a.actions_to_array(full)

    def step(self, actions: dict[str, Any]):  # type: ignore[override]
        a = self.arena
        if not self.agents:
            raise RuntimeError("the episode is over (all agents are done); call reset()")
        names = self.possible_agents
        act = self._actions_array(actions)
        self.action_clipped = self.action_clipped + count_clipped(act) * self.live
        u_base = None if self.base is None else self.base(a.p, a.v, a.a_prev)
        u_nom = nominal_accel(act, a.p, a.v, a.goals, self.spec, a.params, u_base)
        if not self.live.all():  # terminated agents hold their goal with the arena's LQR
            kp, kv = self._hold_gains
            hold = kp * (a.goals - a.p) - kv * a.v
            u_nom = np.where(self.live[:, None], u_nom, hold)
        _, rew, term, trunc, infos = self.shield.step(dict(zip(names, u_nom, strict=True)))
        if self.terminate_on_arrival:
            done_now = self.live & a.converged
            terminated = bool(term[names[0]]) or bool(np.all(~self.live | a.converged))
        else:
            terminated = bool(term[names[0]])
            done_now = np.full(len(names), terminated)
        truncated = bool(trunc[names[0]])
        cost = np.array([infos[name]["cost"] for name in names], dtype=np.float64)
        extra = task_rewards(
            self,
            a.a_prev,
            u_nom,
            a.h_agents,
            a.min_distance,
            cost,
            np.asarray(terminated),
            np.sqrt(a._goal_d2),
            a.converged,
        )
        if extra is not None:
            rew = {name: rew[name] + float(extra[i]) for i, name in enumerate(names)}
        live_names = [name for i, name in enumerate(names) if self.live[i]]
        obs = self._obs_dict(live_names)
        rewards = {name: rew[name] for name in live_names}
        terms = {name: bool(done_now[self._index[name]]) or terminated for name in live_names}
        truncs = {name: truncated for name in live_names}
        infos = self._add_infos({name: infos[name] for name in live_names})
        self.live = self.live & ~done_now
        if terminated or truncated:
            self.live[:] = False
        self.agents = [name for i, name in enumerate(names) if self.live[i]]
        return obs, rewards, terms, truncs, infos

    def state(self) -> NDArray[np.float32]:
        """The global state normalised like the observations (:func:`rl_state`), (8 N,)."""
        a = self.arena
        return rl_state(a.p, a.v, a.goals, a.a_prev, self.spec)

    def render(self) -> Any:
        return self.arena.render()

    def close(self) -> None:
        self.arena.close()
