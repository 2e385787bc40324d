"""Stable-Baselines3 PPO with parameter sharing (via SuperSuit) on the CBF-shielded arena.

The RL-ready arena (``arena_rl_v0``: normalized actions, K-nearest observations) with a PCCA
shield, through PettingZoo's SuperSuit recipe and :class:`cbf_marl.rl.vec_env.SuperSuitVecEnv`
(SuperSuit's SB3 wrapper cannot take ``PPO(seed=...)``, reports the time limit as a terminal
state and overwrites the final step's infos with the next episode's reset infos; docs/env.md).
Prints, per evaluation episode, how it ended (terminated: every agent home; truncated: the
horizon), the agents at their goals, the episode cost (summed over agents) and return.
Usage: ``python examples/sb3_supersuit_ppo.py [--timesteps 20000] [--shield pcca]``.
"""

import argparse

import numpy as np
import supersuit as ss
from stable_baselines3 import PPO

from cbf_marl import arena_rl_v0
from cbf_marl.rl.vec_env import SuperSuitVecEnv

ap = argparse.ArgumentParser()
ap.add_argument("--timesteps", type=int, default=20_000)
ap.add_argument("--shield", default="pcca", help="a CBF filter, or none")
ap.add_argument("--n-agents", type=int, default=5)
ap.add_argument("--max-cycles", type=int, default=200)
ap.add_argument("--episodes", type=int, default=2)
args = ap.parse_args()

env = arena_rl_v0.parallel_env(
    shield=args.shield, n_agents=args.n_agents, max_cycles=args.max_cycles
)
vec = ss.pettingzoo_env_to_vec_env_v1(env)
vec = ss.concat_vec_envs_v1(vec, 1, num_cpus=0, base_class="stable_baselines3")
venv = SuperSuitVecEnv(vec)  # seeds, TimeLimit.truncated, the final step's infos
model = PPO("MlpPolicy", venv, n_steps=128, batch_size=128, seed=0, verbose=0)
model.learn(total_timesteps=args.timesteps)

# evaluate with the trained policy, the shield still in the loop
venv.seed(1000)  # evaluation seeds, apart from training's
obs = venv.reset()
episode_return = np.zeros(venv.num_envs)
for episode in range(args.episodes):
    while True:
        actions, _ = model.predict(obs, deterministic=True)
        obs, rewards, dones, infos = venv.step(actions)
        episode_return += rewards
        if dones.all():
            break
    ended = "truncated" if infos[0]["TimeLimit.truncated"] else "terminated"
    home = sum(bool(i["converged"]) for i in infos)
    cost = sum(i["episode_cost"] for i in infos)  # the final step's, not the next reset's
    print(
        f"episode {episode}: {ended}, {home}/{venv.num_envs} agents home,"
        f" episode cost {cost:.1f}, return {episode_return.sum():.2f}"
    )
    episode_return[:] = 0.0
