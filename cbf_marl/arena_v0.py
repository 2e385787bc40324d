"""The arena environment, version 0 (see :class:`cbf_marl.envs.arena.ArenaEnv`)."""

from cbf_marl.envs.arena import env, parallel_env, raw_env

__all__ = ["env", "parallel_env", "raw_env"]
