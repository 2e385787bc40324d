"""The arena as a shared-policy RL environment: features in, normalized actions out, CBF shield
in the loop.

:class:`SharedPolicyEnv` is a PettingZoo ParallelEnv over :class:`cbf_marl.shield.SafetyShield`
(itself over :class:`cbf_marl.envs.arena.ArenaEnv`). Every agent has the same spaces, so one
policy can drive all of them (parameter sharing):

* observation: :func:`cbf_marl.rl.features.rl_features` (goal-relative, the K nearest others
  sorted by distance, wall distance), ``Box(-clip, clip, (13 + 6 K,), float32)``;
* action: a normalized ``a_i`` in ``Box(-1, 1, (2,), float32)``; the nominal acceleration is
  ``accel_scale * clip(a_i, -1, 1)``. The shield filters the nominal with the chosen CBF policy
  (``shield="none"``: no filter) and the arena steps with the *filtered* accelerations;
* terminations (all agents converged at once), truncations (``max_cycles``) and infos: those
  of the arena and the shield's flat ``filter_*`` keys (docs/env.md), the safety cost
  included. Agents never leave mid-episode.

Rewards: the arena's terms (progress, collision, wall, arrival, effort; weights
``reward_progress`` ... ``reward_effort``, see :class:`ArenaEnv`) plus two terms of the
shared-policy task, added to every agent i:

| Term         | Weight kwarg (default)          | Value                                        |
|--------------|---------------------------------|----------------------------------------------|
| success      | ``reward_success`` (0.0)        | 1 on the step every agent has converged      |
| intervention | ``reward_intervention`` (0.0)   | ``|u_i - u_0i|^2 / INTERVENTION_SCALE^2``,   |
|              |                                 | how much the shield (and the env's clip)     |
|              |                                 | changed u_0i (fixed 5 m/s^2, not the action  |
|              |                                 | scale: a residual's small scale would blow   |
|              |                                 | up the shield's clipping of the LQR part)    |
| proximity    | ``reward_proximity`` (0.0)      | ``max(0, 1 - gap_i / proximity_margin)``,    |
|              |                                 | gap_i = min_j |xi_ij| - 2 r0 (at the new state)|
| time         | ``reward_time`` (0.0)           | 1 on every step (a team clock: the episode,   |
|              |                                 | and the clock, stop when all have converged)  |
| overlap      | ``reward_overlap`` (0.0)        | ``max(0, -h_i)``, the depth of agent i's worst |
|              |                                 | overlap in barrier units (m^2), the h_min metric|
| cost         | ``reward_cost`` (0.0)           | ``c_i = infos[agent]["cost"]``, the safety cost |
|              |                                 | (fixed: cost penalty; -lambda: PPO-Lagrangian)  |

The success term is a team reward: an agent alone at its goal earns the arena's one-off arrival
bonus, but the episode (and the paper's success criterion) needs all of them there at once. The
intervention term teaches the nominal not to lean on the shield (pushing against a neighbour
keeps the pair at h ~ 0, where discrete-time filters let |xi| dip just below 2 r0); the
proximity term, graded over the last ``proximity_margin`` (1 m) before contact, does the same
before the shield even acts, where the binary collision term gives no gradient.

``reset`` returns the same flat infos as ``step`` (the arena's and the shield's ``filter_*``
keys, docs/env.md), the cost included. ``reset_infos=False`` returns empty ones instead, for
SuperSuit's vector env, which merges the reset infos of the next episode into the final step's
infos (they would overwrite the final ``h_min``, ``collided``, ``episode_cost`` ...).

Example::

    env = SharedPolicyEnv(shield="pcca", max_cycles=400)
    obs, _ = env.reset(seed=0)
    while env.agents:
        obs, rew, term, trunc, infos = env.step({a: policy(obs[a]) for a in env.agents})
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray
from pettingzoo import ParallelEnv

from cbf_marl.envs.arena import ArenaEnv
from cbf_marl.params import ArenaParams
from cbf_marl.rl.features import RLSpec, nominal_accel, rl_features
from cbf_marl.scenarios import Scenario
from cbf_marl.shield import SafetyShield

#: the training horizon: 400 steps = 20 s, ample for LQR-like agents to converge (~15 s)
DEFAULT_MAX_CYCLES = 400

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
)


def task_rewards(
    w: Any,
    a_prev: NDArray[np.float64],
    u_nom: NDArray[np.float64],
    h_agents: NDArray[np.float64],
    min_distance: NDArray[np.float64],
    cost: NDArray[np.float64],
    terminated: NDArray[np.bool_],
) -> NDArray[np.float64] | None:
    """The shared-policy task's terms added to the arena's rewards (module docstring), or None
    when every weight is 0: arrays (..., N) (or (..., N, 2)) after the step, ``terminated``
    (...,) the team's end; ``w`` has the weights (a SharedPolicyEnv, or the vector env). One
    function for the single env and the vector env (leading batch axes, the same floats)."""
    if not any(getattr(w, name) for name in TASK_REWARDS):
        return None
    du = (a_prev - u_nom) / INTERVENTION_SCALE  # a_prev: what was applied
    extra = w.reward_intervention * np.einsum("...j,...j->...", du, du)
    extra = extra + w.reward_overlap * np.maximum(-h_agents, 0.0)
    extra = extra + w.reward_cost * cost + w.reward_time
    if w.reward_proximity and a_prev.shape[-2] > 1:
        gap = min_distance - 2.0 * w.params.agent_radius
        extra = extra + w.reward_proximity * np.clip(1.0 - gap / w.proximity_margin, 0.0, 1.0)
    return np.where(terminated[..., None], extra + w.reward_success, extra)


class SharedPolicyEnv(ParallelEnv):
    """The shielded arena with the shared policy's observations and actions (module docstring).

    Args:
        shield: a policy registry key (``"centralized"``, ``"pcca"``, ...) or ``"none"``; a
            comma list (``"pcca,centralized"``) cycles through them, one per episode, starting
            at ``seed % len`` on a seeded reset (so arena k of a vector env starts at shield k).
        spec: the observation/action interface (:class:`RLSpec`).
        params: arena parameters (paper defaults); ``n_agents`` overrides its agent count.
        n_agents: number of agents.
        max_cycles: episode length in steps (default 400 = 20 s).
        render_mode: passed to the arena.
        scenario: a fixed scenario for every episode (default: random ones).
        policy_options: options of the shield's policy (e.g. ``{"lowpass_tau": 0.1}``).
        reward_success: weight of the team success term (module docstring).
        reward_intervention: weight of the shield-intervention term (module docstring).
        reward_proximity: weight of the proximity term (module docstring).
        proximity_margin: the gap (m) below which the proximity term starts.
        reward_overlap: weight of the overlap-depth term (module docstring).
        reward_cost: weight of the safety cost c_i (module docstring).
        reward_time: weight of the per-step team clock (module docstring).
        max_accel: the arena's per-component action bound (None: its default).
        reset_infos: return the infos at reset too (module docstring).
        arena_radius: R0 (default: the paper's, scaled with ``n_agents``; see ArenaEnv).
        **reward_weights: the arena's ``reward_progress``, ``reward_collision``, ...
    """

    metadata = {
        "render_modes": ["human", "rgb_array"],
        "name": "arena_rl_v0",
        "is_parallelizable": True,
        "render_fps": 20,
    }

    def __init__(
        self,
        shield: str = "centralized",
        spec: RLSpec | None = None,
        params: ArenaParams | None = None,
        n_agents: int | None = None,
        max_cycles: int = DEFAULT_MAX_CYCLES,
        render_mode: str | None = None,
        scenario: Scenario | None = None,
        policy_options: dict[str, Any] | None = None,
        reward_success: float = 0.0,
        reward_intervention: float = 0.0,
        reward_proximity: float = 0.0,
        proximity_margin: float = 1.0,
        reward_overlap: float = 0.0,
        reward_cost: float = 0.0,
        reward_time: float = 0.0,
        reset_infos: bool = True,
        arena_radius: float | None = None,
        max_accel: float | None = None,
        **reward_weights: float,
    ) -> None:
        self.spec = spec or RLSpec()
        if not isinstance(self.spec, RLSpec):
            raise ValueError(f"spec must be an RLSpec, got {type(self.spec).__name__}")
        self.arena = ArenaEnv(
            params,
            n_agents=n_agents,
            max_cycles=max_cycles,
            render_mode=render_mode,
            scenario=scenario,
            arena_radius=arena_radius,
            max_accel=max_accel,
            observed_obstacles=None,  # the default: a fixed scenario's obstacles
            **reward_weights,
        )
        self.reset_infos = bool(reset_infos)
        weights = {
            "reward_success": reward_success,
            "reward_intervention": reward_intervention,
            "reward_proximity": reward_proximity,
            "proximity_margin": proximity_margin,
            "reward_overlap": reward_overlap,
            "reward_cost": reward_cost,
            "reward_time": reward_time,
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
        self.agents: list[str] = []
        c = np.float32(self.spec.clip)
        self.observation_spaces = {
            a: spaces.Box(-c, c, (self.spec.dim,), np.float32) for a in self.possible_agents
        }
        self.action_spaces = {
            a: spaces.Box(-1.0, 1.0, (2,), np.float32) for a in self.possible_agents
        }

    def observation_space(self, agent: str) -> spaces.Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        return self.action_spaces[agent]

    def features(self) -> NDArray[np.float32]:
        """Every agent's observation at the current state, shape (N, spec.dim)."""
        a = self.arena
        return rl_features(a.p, a.v, a.goals, a.a_prev, a.params, self.spec)

    def _obs_dict(self) -> dict[str, NDArray[np.float32]]:
        return dict(zip(self.possible_agents, self.features(), strict=True))

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, NDArray[np.float32]], dict[str, dict[str, Any]]]:
        if seed is not None:
            self._episode = seed
        k = self._episode % len(self.shields)
        self.shield, self.shield_name = self.shields[k], self.shield_names[k]
        self._episode += 1
        _, infos = self.shield.reset(seed=seed, options=options)
        self.agents = list(self.arena.agents)
        return self._obs_dict(), infos if self.reset_infos else {a: {} for a in self.agents}

    def step(self, actions: dict[str, Any]):  # type: ignore[override]
        a = self.arena
        if not a.agents:
            raise RuntimeError("the episode is over (all agents are done); call reset()")
        names = self.possible_agents
        u_nom = nominal_accel(
            a.actions_to_array(actions), a.p, a.v, a.goals, self.spec, a.params
        )
        _, rew, term, trunc, infos = self.shield.step(dict(zip(names, u_nom, strict=True)))
        self.agents = list(a.agents)
        cost = np.array([infos[name]["cost"] for name in names], dtype=np.float64)
        extra = task_rewards(
            self, a.a_prev, u_nom, a.h_agents, a.min_distance, cost, np.asarray(term[names[0]])
        )
        if extra is not None:
            rew = {name: rew[name] + float(extra[i]) for i, name in enumerate(names)}
        return self._obs_dict(), rew, term, trunc, infos

    def state(self) -> NDArray[np.float32]:
        return self.arena.state()

    def render(self) -> Any:
        return self.arena.render()

    def close(self) -> None:
        self.arena.close()
