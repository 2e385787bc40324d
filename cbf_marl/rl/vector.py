"""The RL-ready arena vectorised: ``cbf_marl.arena_rl_v0.vector_env(num_envs=B, ...)``.

:class:`RLVectorEnv` is :class:`cbf_marl.envs.vector.ArenaVectorEnv` with the shared policy's
interface of :class:`cbf_marl.rl.env.SharedPolicyEnv`: observations
:func:`~cbf_marl.rl.features.rl_features` (B, N, 13 + 6 K), normalised actions in [-1, 1]
turned into nominal accelerations by :func:`~cbf_marl.rl.features.nominal_accel`, the shield
(always one, ``"none"`` a passthrough, as in SharedPolicyEnv) and the task's reward terms
(:func:`~cbf_marl.rl.env.task_rewards`). Every one of these is the single env's own array
function, broadcast over the batch axis, so sub-env b after ``reset(seed=s)`` equals
``arena_rl_v0.parallel_env(**kwargs)`` reset with ``s + b`` bit for bit until its first
autoreset (``tests/test_vector_env.py``). Autoreset, infos and errors: ArenaVectorEnv's
(``AutoresetMode.SAME_STEP``, ``final_obs`` / ``final_info``).

Scenes (``scenes="doorway,obstacles,crossing"``, SharedPolicyEnv's): every sub-env draws its
own benchmark scene per episode, map included (ArenaVectorEnv's per-sub-env maps), exactly as
``arena_rl_v0.parallel_env(scenes=...)`` reset with ``s + b`` does, episode after episode
(autoresets included: sub-env b keeps its own scene counter and generator); tested bit for bit
in ``tests/test_vector_scenes.py``. The residual on the path nominal
(``RLSpec.residual_base="path"``) is not vectorised: use SharedPolicyEnv.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from cbf_marl.envs.infos import RL_INFO_KEYS
from cbf_marl.envs.vector import (
    ArenaVectorEnv,
    BoolArray,
    FloatArray,
    check_actions,
    check_num_envs,
)
from cbf_marl.rl.env import DEFAULT_SHIELD, TASK_REWARDS, SharedPolicyEnv, task_rewards
from cbf_marl.rl.features import count_clipped, nominal_accel, rl_features
from cbf_marl.scenarios import Scenario
from cbf_marl.scenes import named_scenario

__all__ = ["RLVectorEnv", "vector_env"]


class RLVectorEnv(ArenaVectorEnv):
    """B shared-policy arenas (module docstring); arguments of :class:`SharedPolicyEnv`.

    ``single_observation_space`` is ``Box(-clip, clip, (13 + 6 K,))``, ``single_action_space``
    ``Box(-1, 1, (2,))`` (float32); ``observation_space`` / ``action_space`` add (B, N) in front.
    One shield key per vector env (no comma list of shields cycling over episodes).
    """

    metadata = {**ArenaVectorEnv.metadata, "name": "arena_rl_v0"}

    def __init__(
        self,
        num_envs: int = 1,
        shield: str = DEFAULT_SHIELD,
        batch_solver: str = "loop",
        **kwargs: Any,
    ) -> None:
        if not isinstance(shield, str) or "," in shield:
            raise ValueError(
                f"shield must be one policy key for the vector env (no comma list), got {shield!r}"
            )
        if kwargs.get("render_mode") is not None:
            raise ValueError("render_mode is not supported by the vector env (use parallel_env)")
        template = SharedPolicyEnv(shield=shield, **kwargs)  # validates; the task's weights
        a = template.arena
        self.spec = template.spec
        if template.terminate_on_arrival:
            raise ValueError("terminate_on_arrival is not supported by the vector env")
        if self.spec.residual_base != "lqr":
            raise ValueError(
                f"spec.residual_base {self.spec.residual_base!r} is not supported by the vector "
                "env (only the LQR base); use SharedPolicyEnv"
            )
        self.scenes: tuple[str, ...] = template.scenes
        self._scene_episode = [0] * check_num_envs(num_envs)  # SharedPolicyEnv._episode
        self._scene_rngs = [np.random.default_rng(0) for _ in self._scene_episode]
        for name in (*TASK_REWARDS, "proximity_margin"):
            setattr(self, name, getattr(template, name))
        super().__init__(
            num_envs,
            shield,
            kwargs.get("policy_options"),
            batch_solver,
            params=a.params,
            max_cycles=a.max_cycles,
            scenario=a.fixed_scenario,
            max_accel=a.max_accel,
            maps=bool(self.scenes),
            **dataclasses.asdict(a.reward_weights),
        )
        B, n = self.num_envs, self.n
        self.single_observation_space = template.observation_space(template.possible_agents[0])
        self.single_action_space = template.action_space(template.possible_agents[0])
        c = np.float32(self.spec.clip)
        self.obs_dim = self.spec.dim
        self.observation_space = spaces.Box(-c, c, (B, n, self.obs_dim), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (B, n, 2), np.float32)
        self.info_keys = self.info_keys + RL_INFO_KEYS
        self.action_clipped = np.zeros((B, n), dtype=np.int64)

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        """ArenaVectorEnv's reset; with scenes, sub-env b's scene counter and generator
        restart at ``seed + b`` (SharedPolicyEnv.reset's)."""
        if seed is not None and not isinstance(seed, bool) and isinstance(seed, (int, np.integer)):
            self._scene_episode = [int(seed) + b for b in range(self.num_envs)]
            if self.scenes:
                self._scene_rngs = [
                    np.random.default_rng(int(seed) + b) for b in range(self.num_envs)
                ]
        return super().reset(seed=seed, options=options)

    def _scenario_of(self, b: int, options: dict[str, Any] | None) -> Scenario:
        self._scene_episode[b] += 1
        if self.scenes and not (options and options.get("scenario") is not None):
            name = self.scenes[(self._scene_episode[b] - 1) % len(self.scenes)]
            seed = int(self._scene_rngs[b].integers(2**31))
            return named_scenario(name, self.n, self.params, seed=seed)
        return super()._scenario_of(b, options)

    def reset_at(self, mask: BoolArray, options: dict[str, Any] | None = None) -> None:
        super().reset_at(mask, options)
        if hasattr(self, "action_clipped"):  # not yet during the base constructor
            self.action_clipped[np.flatnonzero(mask)] = 0

    def _infos(self) -> dict[str, Any]:
        infos = super()._infos()
        infos[RL_INFO_KEYS[0]] = self.action_clipped.copy()  # SharedPolicyEnv's
        return infos

    def _observations(self) -> NDArray[np.float32]:
        if self._shared_map:
            return rl_features(
                self.p, self.v, self.goals, self.a_prev, self.params, self.spec, self._maps[0]
            )
        return np.stack([
            rl_features(
                self.p[b], self.v[b], self.goals[b], self.a_prev[b], self.params, self.spec,
                self._maps[b],
            )
            for b in range(self.num_envs)
        ])

    def step(
        self, actions: Any
    ) -> tuple[NDArray[np.float32], FloatArray, BoolArray, BoolArray, dict[str, Any]]:
        """Step every sub-env with normalised actions (B, N, 2) (clipped to [-1, 1] by
        :func:`nominal_accel`); finished sub-envs autoreset (SAME_STEP)."""
        if not self._started:
            raise RuntimeError("call reset() before step()")
        act = check_actions(actions, (self.num_envs, self.n, 2))
        self.action_clipped = self.action_clipped + count_clipped(act)
        u_nom = nominal_accel(act, self.p, self.v, self.goals, self.spec, self.params)
        rewards, terminated, truncated = self._advance(u_nom)
        extra = task_rewards(
            self, self.a_prev, u_nom, self.h_agents, self.min_distance, self.violations.cost,
            terminated, np.sqrt(self._goal_d2), self.converged,
        )
        if extra is not None:
            rewards = rewards + extra
        return self._finish(rewards, terminated, truncated)


def vector_env(
    num_envs: int = 1, shield: str = DEFAULT_SHIELD, batch_solver: str = "loop", **kwargs: Any
) -> RLVectorEnv:
    """B RL-ready arenas as one :class:`RLVectorEnv` (keyword arguments of ``parallel_env``;
    ``batch_solver`` as in :func:`cbf_marl.envs.vector.vector_env`)."""
    return RLVectorEnv(num_envs, shield, batch_solver, **kwargs)
