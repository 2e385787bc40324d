"""The arena environment, version 0 (see :class:`cbf_marl.envs.arena.ArenaEnv`); ``vector_env``
holds B arenas as arrays (:class:`cbf_marl.envs.vector.ArenaVectorEnv`)."""

from cbf_marl.envs.arena import env, parallel_env, raw_env
from cbf_marl.envs.vector import vector_env

__all__ = ["env", "parallel_env", "raw_env", "vector_env"]
