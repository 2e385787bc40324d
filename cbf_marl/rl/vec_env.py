"""SuperSuit's vector env of PettingZoo agents as an SB3 VecEnv, with truncation reported."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env import VecEnv


class SuperSuitVecEnv(VecEnv):
    """An SB3 VecEnv over SuperSuit's gymnasium vector env of PettingZoo agents.

    SuperSuit's own SB3 wrapper drops the seed and reports ``done = terminated or truncated``
    without ``TimeLimit.truncated``, so SB3 would treat the 20 s horizon as a terminal state.
    Here, for every finished slot, ``infos[i]["TimeLimit.truncated"]`` is True exactly when
    truncation (not termination) ended the episode, and ``infos[i]["terminal_observation"]``
    (set by SuperSuit) holds the last observation, which SB3 bootstraps from. ``seed(s)`` takes
    effect at the next ``reset`` (arena k then gets ``s + k``).

    Args:
        venv: ``concat_vec_envs_v1(pettingzoo_env_to_vec_env_v1(env), n, base_class="gymnasium")``.
        n_agents: agents per arena (consecutive slots belong to one arena).
    """

    def __init__(self, venv: Any, n_agents: int) -> None:
        self.venv = venv
        self.n_agents = n_agents
        self._actions: np.ndarray | None = None
        super().__init__(venv.num_envs, venv.observation_space, venv.action_space)

    # the PettingZoo env behind each slot
    def _par_env(self, i: int) -> Any:
        return self.venv.vec_envs[i // self.n_agents].par_env

    def _indices(self, indices: Any) -> list[int]:
        if indices is None:
            return list(range(self.num_envs))
        if isinstance(indices, int):
            return [indices]
        return list(indices)

    def reset(self) -> np.ndarray:
        seed, options = self._seeds[0], self._options[0] or None
        obs, infos = self.venv.reset(seed=seed, options=options)
        self._reset_seeds()
        self._reset_options()
        self.reset_infos = list(infos)
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        obs, rewards, terms, truncs, infos = self.venv.step(self._actions)
        terms = np.asarray(terms, dtype=bool)
        truncs = np.asarray(truncs, dtype=bool)
        dones = terms | truncs
        infos = list(infos)
        for i in np.flatnonzero(dones):
            info = dict(infos[i])
            if "terminal_observation" not in info:  # pragma: no cover - SuperSuit sets it
                raise RuntimeError("the vector env did not report a terminal_observation")
            info["TimeLimit.truncated"] = bool(truncs[i] and not terms[i])
            infos[i] = info
        return obs, np.asarray(rewards, dtype=np.float32), dones, infos

    def close(self) -> None:
        self.venv.close()

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        if attr_name == "render_mode":
            return [self.venv.render_mode for _ in self._indices(indices)]
        return [getattr(self._par_env(i), attr_name) for i in self._indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        for i in self._indices(indices):
            setattr(self._par_env(i), attr_name, value)

    def env_method(self, method_name: str, *args: Any, indices: Any = None, **kw: Any) -> list:
        return [getattr(self._par_env(i), method_name)(*args, **kw) for i in self._indices(indices)]

    def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
        return [False for _ in self._indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        return [self._par_env(i).render() for i in range(0, self.num_envs, self.n_agents)]
