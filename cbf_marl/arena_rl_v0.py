"""The RL-ready arena, version 0: normalized actions, K-nearest observations, optional shield.

``parallel_env(shield="pcca", **kw)`` is a :class:`~cbf_marl.rl.env.SharedPolicyEnv`
(every agent: ``Box(-1, 1, (2,))`` actions scaled by ``accel_scale``, observations of the
K nearest others whose size does not grow with N, the same flat infos and cost as ``arena_v0``);
``shield="none"`` (the default, :data:`~cbf_marl.rl.env.DEFAULT_SHIELD`, the same as
``SharedPolicyEnv``'s and ``vector_env``'s) runs it unfiltered. ``env(**kw)`` is the AEC version;
``vector_env(num_envs=B, **kw)`` holds B of them as arrays
(:class:`cbf_marl.rl.vector.RLVectorEnv`). Rewards and observations: docs/env.md.
"""

from typing import Any

from pettingzoo import AECEnv

from cbf_marl.envs.arena import ArenaAEC, aec
from cbf_marl.rl.env import DEFAULT_SHIELD, SharedPolicyEnv
from cbf_marl.rl.vector import vector_env

__all__ = ["env", "parallel_env", "raw_env", "vector_env"]


def parallel_env(shield: str = DEFAULT_SHIELD, **kwargs: Any) -> SharedPolicyEnv:
    """The RL-ready arena as a ParallelEnv (keyword arguments of :class:`SharedPolicyEnv`)."""
    return SharedPolicyEnv(shield=shield, **kwargs)


def raw_env(shield: str = DEFAULT_SHIELD, **kwargs: Any) -> AECEnv:
    """The RL-ready arena as an AEC env, without wrappers."""
    return ArenaAEC(SharedPolicyEnv(shield=shield, **kwargs))


def env(shield: str = DEFAULT_SHIELD, **kwargs: Any) -> AECEnv:
    """The RL-ready arena as an AEC env with PettingZoo's OrderEnforcingWrapper."""
    return aec(SharedPolicyEnv(shield=shield, **kwargs))
