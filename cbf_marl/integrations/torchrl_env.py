"""The RL-ready arena as a native batched TorchRL env (B arenas, one ``"agents"`` group).

:class:`ArenaTorchRLEnv` holds ``arena_rl_v0.vector_env(num_envs=B, shield=...)`` (B arenas as
arrays, the shield batched) and exposes it as TorchRL expects a vectorised multi-agent env,
with the layout of VMAS's ``VmasEnv``:

* ``batch_size = [B]``; every per-agent entry is under the ``"agents"`` group, shape (B, N, ...):
  ``("agents", "observation")`` (B, N, obs_dim) in the env's box, ``("agents", "action")``
  (B, N, 2) in [-1, 1], ``("agents", "reward")`` (B, N, 1), ``("agents", "info", key)`` one entry
  per numeric info of the vector env (``cost``, ``episode_cost``, ``converged``, ``h_min``, ...;
  float32, int64 or bool);
* ``"state"`` (B, state_dim), when the vector env has ``state()``; ``arena_rl_v0``'s has none:
  a centralised critic (MAPPO) reads every agent's observation, each normalised to the box;
* ``"done"``, ``"terminated"``, ``"truncated"`` (B, 1) at the root: arena b is done when every
  agent is terminated or truncated (its episode is over); ``terminated`` when every agent is
  terminated (all home), ``truncated`` otherwise (the ``max_cycles`` horizon).

Resets follow TorchRL: ``reset()`` resets every arena, a ``"_reset"`` mask (B, 1) only the
masked ones. The vector env's own autoreset (Gymnasium 1.x) is used in either mode:
same-step (the finished step's observation and infos come from ``infos["final_obs"]`` /
``infos["final_info"]``, the fresh episode's are kept for the ``_reset`` that follows) or
next-step (the masked arenas are reset with ``reset(options={"reset_mask": mask})`` before the
next step, so no action is ever dropped). ``set_seed(s)`` seeds the next full reset (arena b
then starts as ``parallel_env`` reset with seed ``s + b``).

Example::

    from torchrl.envs.utils import check_env_specs
    env = ArenaTorchRLEnv(num_envs=32, shield="pcca", n_agents=5)
    check_env_specs(env)
    td = env.rollout(400)  # td["next", "agents", "info", "cost"]: (32, 400, 5)
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from cbf_marl import arena_rl_v0

__all__ = [
    "GROUP",
    "ArenaTorchRLEnv",
    "Curve",
    "Evaluation",
    "episode_metrics",
    "first_episode_metrics",
    "info_arrays",
]

#: the group of every agent (VMAS's and BenchMARL's name)
GROUP = "agents"

#: keys of a Gymnasium vector env's infos that are not per-agent data
_FINAL_KEYS = ("final_obs", "final_info", "final_observation")


def info_arrays(infos: Mapping[str, Any], batch: tuple[int, int]) -> dict[str, NDArray[Any]]:
    """The numeric per-agent entries of a vector env's infos (leading shape ``batch`` = (B, N)).

    Gymnasium's ``_key`` masks and the ``final_*`` entries are left out; so is anything that is
    not a numeric array of leading shape (B, N).
    """
    out: dict[str, NDArray[Any]] = {}
    for key, value in infos.items():
        if key.startswith("_") or key in _FINAL_KEYS:
            continue
        arr = np.asarray(value)
        if arr.dtype.kind not in "biuf" or arr.shape[:2] != batch:
            continue
        out[key] = arr
    return out


def _torch_dtype(arr: NDArray[Any]) -> torch.dtype:
    if arr.dtype.kind == "b":
        return torch.bool
    if arr.dtype.kind in "iu":
        return torch.int64
    return torch.float32


def _leaf_spec(arr: NDArray[Any], device: torch.device) -> Any:
    dtype = _torch_dtype(arr)
    if dtype is torch.bool:
        return Categorical(2, shape=arr.shape, dtype=torch.bool, device=device)
    return Unbounded(shape=arr.shape, dtype=dtype, device=device)


def _box_spec(space: Any, shape: tuple[int, ...], device: torch.device) -> Any:
    """A Bounded spec of ``shape`` from a gymnasium Box (broadcast), else Unbounded."""
    low, high = getattr(space, "low", None), getattr(space, "high", None)
    if low is None or high is None or not (np.isfinite(low).all() and np.isfinite(high).all()):
        return Unbounded(shape=shape, dtype=torch.float32, device=device)
    low = torch.as_tensor(np.broadcast_to(low, shape).copy(), dtype=torch.float32)
    high = torch.as_tensor(np.broadcast_to(high, shape).copy(), dtype=torch.float32)
    return Bounded(low=low, high=high, shape=shape, dtype=torch.float32, device=device)


class ArenaTorchRLEnv(EnvBase):
    """``arena_rl_v0.vector_env`` as a batched TorchRL ``EnvBase`` (module docstring).

    Args:
        num_envs: B, the number of arenas stepped together.
        shield: a CBF policy key (``"pcca"``, ``"centralized"``, ...) or None (no filter).
        env: an existing vector env to wrap instead of building one (then ``num_envs``,
            ``shield`` and ``kwargs`` must be left at their defaults).
        device: the torch device of the tensordicts (the arenas run on numpy).
        seed: seeds the first reset (``set_seed``).
        **kwargs: passed to ``arena_rl_v0.vector_env`` (``n_agents``, ``max_cycles``, reward
            weights, ...).
    """

    batch_locked = True

    def __init__(
        self,
        num_envs: int = 32,
        shield: str | None = None,
        *,
        env: Any = None,
        device: str | torch.device = "cpu",
        seed: int | None = None,
        **kwargs: Any,
    ) -> None:
        if env is None:
            if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
                raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
            env = arena_rl_v0.vector_env(  # type: ignore[attr-defined]
                num_envs=num_envs, shield="none" if shield is None else shield, **kwargs
            )
        elif kwargs or shield is not None:
            raise ValueError("pass either env= or the vector env's arguments, not both")
        self.vec = env
        self.num_envs = int(env.num_envs)
        super().__init__(device=torch.device(device), batch_size=torch.Size([self.num_envs]))
        obs, infos = env.reset(seed=0)
        obs = np.asarray(obs, dtype=np.float32)
        if obs.ndim != 3 or obs.shape[0] != self.num_envs:
            raise ValueError(f"the vector env's observations must be (B, N, dim), got {obs.shape}")
        self.n_agents = int(obs.shape[1])
        self.agent_names = [f"agent_{i}" for i in range(self.n_agents)]
        self.group_map = {GROUP: self.agent_names}
        self._bn = (self.num_envs, self.n_agents)
        self._info_keys = sorted(info_arrays(infos, self._bn))
        self._has_state = callable(getattr(env, "state", None))
        # Gymnasium's AutoresetMode.SAME_STEP ("SameStep"), or a plain "same_step"
        mode = "".join(ch for ch in str(self._autoreset_mode()).lower() if ch.isalpha())
        self._same_step = mode.endswith("samestep")
        self._make_specs(obs, infos)
        self._seed: int | None = seed
        self._obs = obs
        self._infos = info_arrays(infos, self._bn)
        # same-step autoreset: the fresh episodes' observations/infos, for the _reset that follows
        self._pending: NDArray[np.bool_] = np.zeros(self.num_envs, dtype=bool)

    # ----- specs ---------------------------------------------------------------------------
    def _autoreset_mode(self) -> Any:
        mode = getattr(self.vec, "autoreset_mode", None)
        if mode is None:
            mode = (getattr(self.vec, "metadata", None) or {}).get("autoreset_mode", "next_step")
        return getattr(mode, "value", mode)

    def _make_specs(self, obs: NDArray[np.float32], infos: Mapping[str, Any]) -> None:
        B, N = self._bn
        dev = self.device
        obs_space = getattr(self.vec, "single_observation_space", None)
        act_space = getattr(self.vec, "single_action_space", None)
        info = Composite(
            {k: _leaf_spec(v, dev) for k, v in info_arrays(infos, self._bn).items()},
            shape=(B, N),
            device=dev,
        )
        group_obs = Composite(
            observation=_box_spec(obs_space, (B, N, obs.shape[2]), dev),
            info=info,
            shape=(B, N),
            device=dev,
        )
        spec: dict[str, Any] = {GROUP: group_obs}
        if self._has_state:
            dim = int(np.asarray(self.vec.state()).reshape(B, -1).shape[1])
            spec["state"] = Unbounded(shape=(B, dim), dtype=torch.float32, device=dev)
        self.observation_spec = Composite(spec, shape=(B,), device=dev)
        if act_space is None:
            act_space = type("Box", (), {"low": -1.0, "high": 1.0})()
        self.action_spec = Composite(
            {GROUP: Composite(action=_box_spec(act_space, (B, N, 2), dev), shape=(B, N))},
            shape=(B,),
            device=dev,
        )
        self.reward_spec = Composite(
            {GROUP: Composite(reward=Unbounded(shape=(B, N, 1), device=dev), shape=(B, N))},
            shape=(B,),
            device=dev,
        )
        flag = Categorical(2, shape=(B, 1), dtype=torch.bool, device=dev)
        self.done_spec = Composite(
            done=flag.clone(), terminated=flag.clone(), truncated=flag.clone(), shape=(B,),
            device=dev,
        )  # fmt: skip

    # ----- tensordicts ---------------------------------------------------------------------
    def _group_td(self, obs: NDArray[np.float32], infos: Mapping[str, NDArray[Any]]) -> TensorDict:
        dev = self.device
        info = TensorDict(
            {
                k: torch.as_tensor(np.asarray(infos[k]), dtype=_torch_dtype(np.asarray(infos[k])))
                if k in infos
                else self.observation_spec[GROUP, "info", k].zero()
                for k in self._info_keys
            },
            batch_size=self._bn,
            device=dev,
        )
        return TensorDict(
            {"observation": torch.as_tensor(obs, dtype=torch.float32), "info": info},
            batch_size=self._bn,
            device=dev,
        )

    def _root_td(
        self,
        obs: NDArray[np.float32],
        infos: Mapping[str, NDArray[Any]],
        done: NDArray[np.bool_],
        terminated: NDArray[np.bool_],
    ) -> TensorDict:
        td = TensorDict(
            {
                GROUP: self._group_td(obs, infos),
                "done": torch.as_tensor(done).reshape(-1, 1),
                "terminated": torch.as_tensor(terminated).reshape(-1, 1),
                "truncated": torch.as_tensor(done & ~terminated).reshape(-1, 1),
            },
            batch_size=self.batch_size,
            device=self.device,
        )
        if self._has_state:
            state = np.asarray(self.vec.state(), dtype=np.float32).reshape(self.num_envs, -1)
            td["state"] = torch.as_tensor(state)
        return td

    # ----- EnvBase -------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(self.num_envs).cpu().numpy().astype(bool)
            if mask.all():
                mask = None
        if mask is None:
            obs, infos = self.vec.reset(seed=self._seed)
            self._seed = None
            self._obs = np.asarray(obs, dtype=np.float32)
            self._infos = info_arrays(infos, self._bn)
            self._pending[:] = False
        elif self._same_step:
            if not self._pending[mask].all():
                raise RuntimeError("a same-step vector env can only reset arenas that finished")
            self._pending[mask] = False  # their fresh episodes are in self._obs already
        else:
            obs, infos = self.vec.reset(options={"reset_mask": mask})
            obs = np.asarray(obs, dtype=np.float32)
            self._obs[mask] = obs[mask]
            for k, v in info_arrays(infos, self._bn).items():
                if k in self._infos:
                    self._infos[k][mask] = v[mask]
        false = np.zeros(self.num_envs, dtype=bool)
        return self._root_td(self._obs, self._infos, false, false)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get((GROUP, "action")).detach().cpu().numpy().astype(np.float32)
        obs, rewards, terms, truncs, infos = self.vec.step(action)
        obs = np.asarray(obs, dtype=np.float32)
        terms = np.asarray(terms, dtype=bool).reshape(self._bn)
        truncs = np.asarray(truncs, dtype=bool).reshape(self._bn)
        done = (terms | truncs).all(axis=1)
        step_infos = info_arrays(infos, self._bn)
        out_obs, out_infos = obs, step_infos
        if self._same_step and done.any():
            final_obs = infos.get("final_obs", infos.get("final_observation"))
            final_info = info_arrays(infos.get("final_info", {}), self._bn)
            out_obs = obs.copy()
            out_obs[done] = np.asarray(final_obs, dtype=np.float32)[done]
            out_infos = {k: v.copy() for k, v in step_infos.items()}
            for k, v in final_info.items():
                if k in out_infos:
                    out_infos[k][done] = v[done]
            self._pending |= done
        self._obs, self._infos = obs, step_infos  # what a following _reset returns
        td = self._root_td(out_obs, out_infos, done, terms.all(axis=1) & done)
        td[GROUP, "reward"] = torch.as_tensor(
            np.asarray(rewards, dtype=np.float32).reshape(*self._bn, 1)
        )
        return td

    def _set_seed(self, seed: int | None) -> None:
        self._seed = None if seed is None else int(seed)

    def close(self, *, raise_if_closed: bool = True) -> None:
        close = getattr(self.vec, "close", None)
        if callable(close):
            close()
        super().close()


def episode_metrics(td: TensorDictBase) -> dict[str, float]:
    """Means over the episodes that end in a rollout ``td`` of :class:`ArenaTorchRLEnv`.

    ``td`` has the batch dims (..., T) of ``env.rollout`` or a collector's batch. Returns
    ``episodes`` (the count), ``success`` (fraction of agents ``converged`` at their goal on the
    episode's last step), ``cost`` (``episode_cost`` summed over the agents), ``h_min`` (the
    episode's smallest pairwise barrier value, over agents) and, when a ``RewardSum`` transform
    wrote ``("agents", "episode_reward")``, ``return`` (per agent, mean over agents); NaN when
    no episode ends in ``td``.
    """
    done = td.get(("next", "done")).squeeze(-1)
    n = int(done.sum())
    out = {"episodes": float(n)}
    info = td.get(("next", GROUP, "info"))
    for name, key in (("success", "converged"), ("cost", "episode_cost"), ("h_min", "h_min")):
        if key not in info.keys():
            continue
        value = info.get(key)[done].float()  # (episodes, N)
        if name == "success":
            out[name] = float(value.mean()) if n else float("nan")
        elif name == "cost":
            out[name] = float(value.sum(-1).mean()) if n else float("nan")
        else:
            out[name] = float(value.min(-1).values.mean()) if n else float("nan")
    ret = td.get(("next", GROUP, "episode_reward"), None)
    if ret is not None:
        out["return"] = float(ret[done].mean()) if n else float("nan")
    return out


def first_episode_metrics(td: TensorDictBase) -> dict[str, float]:
    """Means over every arena's *first* episode in a rollout ``td`` (B, T) that starts at a reset.

    The keys of :func:`episode_metrics` (``episodes``, ``success``, ``cost``, ``h_min``,
    ``return``), each arena's first episode counted once whatever the arena does after its
    autoreset; ``return`` is summed from ``("next", "agents", "reward")`` up to that episode's
    last step (per agent, mean over agents). Arenas whose first episode does not end within T
    steps are left out (``episodes`` counts the others); NaN when none ends.
    """
    done = td.get(("next", "done")).squeeze(-1)  # (B, T)
    if done.ndim != 2:
        raise ValueError(f"td must have the rollout's batch dims (B, T), got {tuple(done.shape)}")
    ended = done.any(-1)
    last = done.float().argmax(-1)  # the first done step of each arena
    n = int(ended.sum())
    out = {"episodes": float(n)}
    if n == 0:
        return {**out, "success": float("nan"), "cost": float("nan"), "h_min": float("nan"),
                "return": float("nan")}  # fmt: skip
    rows = torch.arange(done.shape[0])[ended]
    at = last[ended]
    info = td.get(("next", GROUP, "info"))
    out["success"] = float(info.get("converged")[rows, at].float().mean())
    out["cost"] = float(info.get("episode_cost")[rows, at].float().sum(-1).mean())
    out["h_min"] = float(info.get("h_min")[rows, at].float().min(-1).values.mean())
    reward = td.get(("next", GROUP, "reward"))[..., 0]  # (B, T, N)
    upto = torch.arange(done.shape[1])[None, :] <= last[:, None]  # (B, T)
    ret = (reward * upto[..., None]).sum(1)  # (B, N)
    out["return"] = float(ret[ended].mean())
    return out


class Evaluation:
    """Deterministic evaluation episodes on fixed seeds, for learning curves.

    Every call resets ``num_envs`` arenas as ``parallel_env`` reset with seeds ``seed``, ...,
    ``seed + num_envs - 1`` (the same arenas on every call), runs ``policy`` with TorchRL's
    ``ExplorationType.DETERMINISTIC`` (a ``TanhNormal`` actor plays its mode, as BenchMARL's
    evaluation does) for one episode (``max_cycles`` steps) and returns
    :func:`first_episode_metrics`. Keep ``seed`` apart from the training seeds.

    Args:
        num_envs: the number of evaluation episodes (arenas stepped together).
        shield: as :class:`ArenaTorchRLEnv` (evaluate behind the training shield).
        seed: the first arena's seed.
        max_cycles: the episode length.
        **kwargs: further arguments of ``arena_rl_v0.vector_env``.
    """

    def __init__(
        self,
        num_envs: int = 30,
        shield: str | None = None,
        seed: int = 1000,
        max_cycles: int = 200,
        **kwargs: Any,
    ) -> None:
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ValueError(f"seed must be a non-negative int, got {seed!r}")
        self.seed, self.max_cycles = seed, int(max_cycles)
        self.env = ArenaTorchRLEnv(num_envs, shield, max_cycles=max_cycles, **kwargs)

    def __call__(self, policy: Any) -> dict[str, float]:
        from torchrl.envs.utils import ExplorationType, set_exploration_type  # integrations extra

        self.env.set_seed(self.seed)
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            td = self.env.rollout(self.max_cycles, policy, break_when_any_done=False)
        return first_episode_metrics(td)


class Curve:
    """A learning curve, one point per collected batch, for the examples and the baselines page.

    Call :meth:`collected` with each collected batch and :meth:`trained` with the policy once
    the batch's update is done. Each point holds ``frames`` (arena steps so far), the
    :func:`episode_metrics` of the training episodes that ended in the batch (the stochastic
    policy), every ``eval_every`` batches the ``eval_*`` keys of ``evaluation(policy)``
    (:class:`Evaluation`: deterministic, fixed seeds), the wall times ``collect_s``, ``train_s``
    and ``eval_s``, and ``tags``; it is printed and, with ``log``, appended to that file as one
    JSON line.
    """

    def __init__(
        self,
        evaluation: Evaluation | None = None,
        log: str | None = None,
        eval_every: int = 1,
        **tags: Any,
    ) -> None:
        if isinstance(eval_every, bool) or not isinstance(eval_every, int) or eval_every < 1:
            raise ValueError(f"eval_every must be a positive int, got {eval_every!r}")
        self.evaluation, self.log, self.eval_every, self.tags = evaluation, log, eval_every, tags
        self.frames, self.batches = 0, 0
        self.point: dict[str, Any] = {}
        self.t0 = time.perf_counter()

    def collected(self, batch: TensorDictBase) -> None:
        now = time.perf_counter()
        self.frames += batch.numel()
        self.batches += 1
        self.point = {"frames": self.frames, **episode_metrics(batch), "collect_s": now - self.t0}
        self.t0 = now

    def trained(self, policy: Any) -> dict[str, Any]:
        now = time.perf_counter()
        m = {**self.point, "train_s": now - self.t0}
        if self.evaluation is not None and self.batches % self.eval_every == 0:
            m.update({f"eval_{k}": v for k, v in self.evaluation(policy).items()})
            m["eval_s"] = time.perf_counter() - now
        m.update(self.tags)
        ret = m.get("return", float("nan"))
        line = (f"frames {m['frames']}: {m['episodes']:.0f} episodes, success {m['success']:.2f}, "
                f"episode cost {m['cost']:.2f}, return {ret:.1f}")  # fmt: skip
        if "eval_success" in m:
            line += (f"; deterministic on {m['eval_episodes']:.0f} evaluation arenas: success "
                     f"{m['eval_success']:.2f}, episode cost {m['eval_cost']:.2f}, return "
                     f"{m['eval_return']:.1f}")  # fmt: skip
        print(f"{line} (collect {m['collect_s']:.1f} s, train {m['train_s']:.1f} s)", flush=True)
        if self.log:
            with open(self.log, "a") as f:
                f.write(json.dumps(m) + "\n")
        self.point, self.t0 = {}, time.perf_counter()
        return m
