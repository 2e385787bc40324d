"""The default reward weights of ``arena_rl_v0`` (:class:`cbf_marl.rl.env.SharedPolicyEnv`).

The reward of agent i on a step is the arena's terms
(:meth:`cbf_marl.envs.rewards.RewardWeights.rewards`: progress, collision, wall, arrival,
effort) plus the task terms of :func:`cbf_marl.rl.env.task_rewards` (success, intervention,
overlap, cost, time, proximity, distance, goal). Both take arrays of shape (..., N) (vectors
(..., N, 2)), so one arena and B arenas held as arrays (``arena_rl_v0.vector_env``) compute
the same floats.

:data:`ARENA_RL_REWARDS` are the defaults of ``arena_rl_v0.parallel_env()`` (docs/env.md,
"Rewards of arena_rl_v0", says why each); ``cbf-marl train`` passes its own
(:data:`cbf_marl.rl.training.DEFAULT_REWARDS`).
"""

from __future__ import annotations

#: the arena's reward terms (cbf_marl.envs.rewards.RewardWeights), weights passed to ArenaEnv
ARENA_REWARD_KEYS = (
    "reward_progress",
    "reward_collision",
    "reward_wall",
    "reward_arrival",
    "reward_effort",
)

#: the default reward weights of ``arena_rl_v0.parallel_env()`` (docs/env.md)
ARENA_RL_REWARDS: dict[str, float] = {
    "reward_progress": 0.1,
    "reward_collision": 0.0,
    "reward_wall": -0.1,
    "reward_arrival": 0.1,
    "reward_effort": -0.0001,
    "reward_success": 0.0,
    "reward_intervention": 0.0,
    "reward_proximity": 0.0,
    "reward_overlap": 0.0,
    "reward_cost": 0.0,
    "reward_time": -0.01,
    "reward_distance": -0.01,
    "reward_goal": 0.01,
}
