"""Stable-Baselines3 PPO with parameter sharing (via SuperSuit) on the CBF-shielded arena.

The RL-ready arena (``arena_rl_v0``: normalized actions, K-nearest observations) with a PCCA
shield; prints the mean episode cost (summed over agents) and return after training.
Usage: ``python examples/sb3_supersuit_ppo.py [--timesteps 20000] [--shield pcca]``.
"""

import argparse

import numpy as np
import supersuit as ss
from stable_baselines3 import PPO

from cbf_marl import arena_rl_v0

ap = argparse.ArgumentParser()
ap.add_argument("--timesteps", type=int, default=20_000)
ap.add_argument("--shield", default="pcca", help="a CBF filter, or none")
ap.add_argument("--n-agents", type=int, default=5)
ap.add_argument("--max-cycles", type=int, default=200)
args = ap.parse_args()

# reset_infos=False: SuperSuit merges reset infos into the final step's (they would hide them)
env = arena_rl_v0.parallel_env(
    shield=args.shield, n_agents=args.n_agents, max_cycles=args.max_cycles, reset_infos=False
)
vec = ss.pettingzoo_env_to_vec_env_v1(env)
vec = ss.concat_vec_envs_v1(vec, 1, num_cpus=0, base_class="stable_baselines3")
model = PPO("MlpPolicy", vec, n_steps=128, batch_size=128, verbose=0)
model.learn(total_timesteps=args.timesteps)

# evaluate: two episodes with the trained policy, the shield still in the loop
costs, returns = [], []
obs = vec.reset()
episode_return = np.zeros(args.n_agents)
while len(costs) < 2:
    actions, _ = model.predict(obs, deterministic=True)
    obs, rewards, dones, infos = vec.step(actions)
    episode_return += rewards
    if dones.all():
        costs.append(sum(i["episode_cost"] for i in infos))
        returns.append(float(episode_return.sum()))
        episode_return[:] = 0.0
print(f"episode cost {np.mean(costs):.2f}, episode return {np.mean(returns):.2f}")
