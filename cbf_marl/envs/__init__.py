"""Environments: the multi-agent arena (:mod:`cbf_marl.envs.arena`) and its rendering."""

from cbf_marl.envs.arena import ArenaEnv, env, parallel_env, raw_env

__all__ = ["ArenaEnv", "env", "parallel_env", "raw_env"]
