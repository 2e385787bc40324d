"""SB3 VecEnvs of the arena's agents, truncation reported: over SuperSuit's vector env
(:class:`SuperSuitVecEnv`) and over the array vector env (:class:`ArenaVecEnv`, what
``cbf-marl train`` uses)."""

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


class ArenaVecEnv(VecEnv):
    """An SB3 VecEnv over the B x N agents of a vector env (shared policy): slot ``b N + i``
    is agent i of arena b, so SB3 sees ``num_envs = B N``.

    Built on :class:`cbf_marl.envs.vector.ArenaVectorEnv` (or its RL form
    :class:`cbf_marl.rl.vector.RLVectorEnv`), which holds the arenas as arrays and autoresets
    them (SAME_STEP). For every finished slot ``infos[k]`` is the *final* step's per-agent info
    (the vector env's ``final_info``), with ``terminal_observation`` (the final observation,
    which SB3 bootstraps from) and ``TimeLimit.truncated`` (True exactly when truncation, not
    termination, ended the episode); the returned observation is the next episode's first.
    ``seed(s)`` takes effect at the next ``reset`` (arena b then gets ``s + b``, as with
    :class:`SuperSuitVecEnv`). ``get_attr`` / ``set_attr`` / ``env_method`` act on the vector
    env itself (one value for every slot, e.g. ``set_attr("reward_cost", w)``).
    """

    def __init__(self, venv: Any) -> None:
        self.venv = venv
        self.n_agents = venv.n
        self._actions: np.ndarray | None = None
        super().__init__(
            venv.num_envs * venv.n, venv.single_observation_space, venv.single_action_space
        )

    def _slot_infos(self, infos: dict[str, Any]) -> list[dict[str, Any]]:
        keys = list(self.venv.info_keys)
        n_slots = self.num_envs
        cols = [
            infos[k].reshape(n_slots, -1) if infos[k].ndim > 2 else infos[k].reshape(-1).tolist()
            for k in keys
        ]
        return [dict(zip(keys, row, strict=True)) for row in zip(*cols, strict=True)]

    def reset(self) -> np.ndarray:
        seed, options = self._seeds[0], self._options[0] or None
        obs, infos = self.venv.reset(seed=seed, options=options)
        self._reset_seeds()
        self._reset_options()
        self.reset_infos = self._slot_infos(infos)
        return obs.reshape(self.num_envs, -1)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        venv = self.venv
        act = np.asarray(self._actions).reshape(venv.num_envs, venv.n, -1)
        obs, rewards, terms, truncs, infos = venv.step(act)
        dones = (terms | truncs).reshape(-1)
        slot_infos = self._slot_infos(infos)
        if dones.any():
            final = self._slot_infos(infos["final_info"])
            final_obs = infos["final_obs"].reshape(self.num_envs, -1)
            trunc_only = (truncs & ~terms).reshape(-1)
            for k in np.flatnonzero(dones):
                info = final[k]
                info["terminal_observation"] = final_obs[k]
                info["TimeLimit.truncated"] = bool(trunc_only[k])
                slot_infos[k] = info
        return (
            obs.reshape(self.num_envs, -1),
            rewards.reshape(-1).astype(np.float32),
            dones,
            slot_infos,
        )

    def close(self) -> None:
        self.venv.close()

    def _indices(self, indices: Any) -> list[int]:
        if indices is None:
            return list(range(self.num_envs))
        if isinstance(indices, int):
            return [indices]
        return list(indices)

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        if attr_name == "render_mode":
            return [None for _ in self._indices(indices)]
        return [getattr(self.venv, attr_name) for _ in self._indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        if indices is not None and len(self._indices(indices)) != self.num_envs:
            raise ValueError("set_attr acts on the whole vector env (indices=None)")
        setattr(self.venv, attr_name, value)

    def env_method(self, method_name: str, *args: Any, indices: Any = None, **kw: Any) -> list:
        result = getattr(self.venv, method_name)(*args, **kw)
        return [result for _ in self._indices(indices)]

    def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
        return [False for _ in self._indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        return [None for _ in range(self.venv.num_envs)]
