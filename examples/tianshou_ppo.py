"""Tianshou PPO (one network shared by all agents) on the CBF-shielded RL-ready arena (AEC
version: it steps once all agents acted); prints each epoch's episode return and cost (summed
over agents). ``python examples/tianshou_ppo.py [--epochs 5] [--shield pcca] [--max-cycles 200]``
"""

import argparse

import torch
from tianshou.algorithm import PPO
from tianshou.algorithm.modelfree.reinforce import ProbabilisticActorPolicy
from tianshou.algorithm.multiagent.marl import MultiAgentOnPolicyAlgorithm
from tianshou.algorithm.optim import AdamOptimizerFactory
from tianshou.data import Collector, VectorReplayBuffer
from tianshou.env import DummyVectorEnv, PettingZooEnv
from tianshou.utils.net.common import Net
from tianshou.utils.net.continuous import ContinuousActorProbabilistic, ContinuousCritic
from tianshou.utils.torch_utils import policy_within_training_step, torch_train_mode

from cbf_marl import arena_rl_v0

ap = argparse.ArgumentParser()
ap.add_argument("--epochs", type=int, default=5)
ap.add_argument("--shield", default="pcca", help="a CBF filter, or none")
ap.add_argument("--max-cycles", type=int, default=200)
args = ap.parse_args()
N, costs = 5, []  # the safety cost of every finished episode, summed over agents


class CostEnv(PettingZooEnv):
    def step(self, action):
        obs, rew, term, trunc, info = super().step(action)
        if term or trunc:  # the AEC env's infos of every agent, fresh at the episode's end
            costs.append(sum(i["episode_cost"] for i in self.env.infos.values()))
        return obs, rew, term, trunc, info


def make() -> CostEnv:
    return CostEnv(arena_rl_v0.env(shield=args.shield, n_agents=N, max_cycles=args.max_cycles))


env = make()
shape = env.observation_space.shape
net, critic_net = (Net(state_shape=shape, hidden_sizes=(64, 64)) for _ in "ac")
policy = ProbabilisticActorPolicy(
    actor=ContinuousActorProbabilistic(preprocess_net=net, action_shape=2, unbounded=True),
    dist_fn=lambda loc_scale: torch.distributions.Independent(
        torch.distributions.Normal(*loc_scale), 1), action_space=env.action_space,
)  # fmt: skip
critic = ContinuousCritic(preprocess_net=critic_net)
ppo = PPO(policy=policy, critic=critic, optim=AdamOptimizerFactory(lr=3e-4))
algorithm = MultiAgentOnPolicyAlgorithm(algorithms=[ppo] * N, env=env)  # parameter sharing
buffer = VectorReplayBuffer(N * args.max_cycles * 2, 1)
(collector := Collector(algorithm.policy, DummyVectorEnv([make]), buffer)).reset()
for epoch in range(args.epochs):
    stats = collector.collect(n_episode=1)
    with policy_within_training_step(algorithm.policy), torch_train_mode(algorithm):
        algorithm.update(buffer, batch_size=args.max_cycles, repeat=2)
    buffer.reset()
    print(f"epoch {epoch + 1}: return {stats.returns.sum():.2f}, episode cost {costs[-1]:.2f}")
