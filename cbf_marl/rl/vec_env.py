"""SB3 VecEnvs of the arena's agents, truncation reported: over SuperSuit's vector env
(:class:`SuperSuitVecEnv`, with seeds and the final step's infos) and over the array vector env
(:class:`ArenaVecEnv`, what ``cbf-marl train`` uses).

PettingZoo's SB3 recipe is ``ss.concat_vec_envs_v1(ss.pettingzoo_env_to_vec_env_v1(env), k,
base_class="stable_baselines3")`` then ``PPO("MlpPolicy", venv)``. SuperSuit 3.11 gets three
things wrong there, and :class:`SuperSuitVecEnv` (wrapped around either SuperSuit base class)
fixes them::

    venv = ss.concat_vec_envs_v1(ss.pettingzoo_env_to_vec_env_v1(env), 8,
                                 base_class="stable_baselines3")
    model = PPO("MlpPolicy", SuperSuitVecEnv(venv), seed=0)

* **seed**: ``PPO(..., seed=0)`` calls ``venv.seed(0)``, which SuperSuit's SB3 wrapper forwards
  to its ``ConcatVecEnv``: ``AttributeError: 'ConcatVecEnv' object has no attribute 'seed'``;
  its ``reset`` drops SB3's seed too.
* **truncation**: it reports ``done = terminated or truncated`` without
  ``TimeLimit.truncated``, so SB3 treats the horizon as a terminal state (value 0).
* **final infos**: on the last step of an episode it auto-resets and merges the *next*
  episode's reset infos over the final step's (``{**final, **reset}``), so every key the env
  also returns at reset (``h_min``, ``collided``, ``episode_cost``, ...) reads the new
  episode's values (an episode with cost 29 reported 0).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env import VecEnv

__all__ = ["ArenaVecEnv", "SuperSuitVecEnv"]


def slot_indices(indices: Any, num_envs: int) -> list[int]:
    """SB3's ``indices`` argument (None: all, an int, or a sequence) as a list of slots."""
    if indices is None:
        return list(range(num_envs))
    if isinstance(indices, int):
        return [indices]
    return list(indices)


class _ResetInfosApart:
    """A PettingZoo ParallelEnv whose ``reset`` returns empty infos and keeps the real ones in
    ``last_reset_infos``: SuperSuit's merge then leaves the final step's infos as they are."""

    def __init__(self, env: Any) -> None:
        self.env = env
        self.last_reset_infos: dict[str, dict[str, Any]] = {}

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):  # noqa: D102
        obs, infos = self.env.reset(seed=seed, options=options)
        self.last_reset_infos = infos
        return obs, {agent: {} for agent in infos}

    def __getattr__(self, name: str) -> Any:  # step, agents, spaces, render, close, ...
        if name == "env":  # not set yet (unpickling): no recursion
            raise AttributeError(name)
        return getattr(self.env, name)


class SuperSuitVecEnv(VecEnv):
    """An SB3 VecEnv over SuperSuit's vector env of PettingZoo agents (module docstring).

    For every finished slot, ``infos[i]["TimeLimit.truncated"]`` is True exactly when
    truncation (not termination) ended the episode, ``infos[i]["terminal_observation"]`` (set by
    SuperSuit) holds the last observation, which SB3 bootstraps from, and the other keys are the
    final step's infos; the next episode's reset infos go to ``reset_infos[i]``, as SB3's own
    vector envs do. ``seed(s)`` takes effect at the next ``reset`` (arena k then gets ``s + k``).

    Args:
        venv: ``concat_vec_envs_v1(pettingzoo_env_to_vec_env_v1(env), n,
            base_class="gymnasium")`` or ``base_class="stable_baselines3"`` (in process, the
            default ``num_cpus=0``).
        n_agents: agents per arena (consecutive slots belong to one arena); default: the
            first arena's.
    """

    def __init__(self, venv: Any, n_agents: int | None = None) -> None:
        if not hasattr(venv, "vec_envs") and hasattr(venv, "venv"):  # SuperSuit's SB3 wrapper
            venv = venv.venv
        if not hasattr(venv, "vec_envs"):
            raise ValueError(
                "venv must be supersuit.concat_vec_envs_v1(...) with num_cpus=0 (in process), "
                f"got {type(venv).__name__}"
            )
        for sub in venv.vec_envs:  # keep the final step's infos apart from the reset's
            if not isinstance(sub.par_env, _ResetInfosApart):
                sub.par_env = _ResetInfosApart(sub.par_env)
        self.venv = venv
        self.n_agents = int(n_agents if n_agents is not None else venv.vec_envs[0].num_envs)
        if venv.num_envs % self.n_agents:
            raise ValueError(
                f"n_agents={n_agents} does not divide the {venv.num_envs} vector slots"
            )
        self._actions: np.ndarray | None = None
        super().__init__(venv.num_envs, venv.observation_space, venv.action_space)

    # the PettingZoo env behind each slot
    def _par_env(self, i: int) -> Any:
        return self.venv.vec_envs[i // self.n_agents].par_env.env

    def _reset_infos_of(self, arena: int) -> list[dict[str, Any]]:
        sub = self.venv.vec_envs[arena]
        infos = sub.par_env.last_reset_infos
        return [dict(infos.get(agent, {})) for agent in sub.par_env.possible_agents]

    def _indices(self, indices: Any) -> list[int]:
        return slot_indices(indices, self.num_envs)

    def reset(self) -> np.ndarray:
        seed, options = self._seeds[0], self._options[0] or None
        obs, _ = self.venv.reset(seed=seed, options=options)
        self._reset_seeds()
        self._reset_options()
        self.reset_infos = [
            info for k in range(len(self.venv.vec_envs)) for info in self._reset_infos_of(k)
        ]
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
            arena, slot = divmod(int(i), self.n_agents)
            self.reset_infos[i] = self._reset_infos_of(arena)[slot]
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
        return slot_indices(indices, self.num_envs)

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
