"""TorchRL MAPPO (shared actor, centralised critic) on the CBF-shielded RL-ready arena.

Prints the episode cost (summed over agents) of each batch's finished episodes.
Usage: ``python examples/torchrl_ppo.py [--batches 10] [--shield pcca] [--max-cycles 200]``.
"""

import argparse

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torchrl.collectors import Collector
from torchrl.envs.libs.pettingzoo import PettingZooWrapper
from torchrl.modules import MultiAgentMLP, ProbabilisticActor, TanhNormal
from torchrl.objectives import ClipPPOLoss, ValueEstimators

from cbf_marl import arena_rl_v0

ap = argparse.ArgumentParser()
ap.add_argument("--batches", type=int, default=10)
ap.add_argument("--shield", default="pcca", help="a CBF filter, or none")
ap.add_argument("--max-cycles", type=int, default=200)
args = ap.parse_args()
N, G, T = 5, "agent", args.max_cycles  # the wrapper groups agent_0 ... agent_4 as "agent"
env = PettingZooWrapper(env=arena_rl_v0.parallel_env(shield=args.shield, n_agents=N, max_cycles=T))
dim = env.observation_spec[G, "observation"].shape[-1]
obs, loc_scale = [(G, "observation")], [(G, "loc"), (G, "scale")]


def mlp(out: int, central: bool) -> MultiAgentMLP:
    return MultiAgentMLP(dim, out, N, centralised=central, share_params=True, depth=2, num_cells=64)


net = TensorDictModule(torch.nn.Sequential(mlp(4, False), NormalParamExtractor()), obs, loc_scale)
actor = ProbabilisticActor(  # TanhNormal: actions squashed into the env's Box(-1, 1)
    net, loc_scale, [(G, "action")], spec=env.full_action_spec[G, "action"],
    distribution_class=TanhNormal, return_log_prob=True,
)  # fmt: skip
critic = TensorDictModule(mlp(1, True), obs, [(G, "state_value")])
loss = ClipPPOLoss(actor, critic)
loss.set_keys(reward=(G, "reward"), action=(G, "action"), value=(G, "state_value"),
              done=(G, "done"), terminated=(G, "terminated"))  # fmt: skip
loss.make_value_estimator(ValueEstimators.GAE, gamma=0.99, lmbda=0.95)
optim = torch.optim.Adam(loss.parameters(), lr=3e-4)
collector = Collector(env, actor, frames_per_batch=2 * T, total_frames=2 * T * args.batches)
for k, batch in enumerate(collector):
    with torch.no_grad():
        loss.value_estimator(batch, params=loss.critic_network_params,
                             target_params=loss.target_critic_network_params)  # fmt: skip
    terms = loss(batch.reshape(-1))
    optim.zero_grad()
    (terms["loss_objective"] + terms["loss_critic"] + terms["loss_entropy"]).backward()
    optim.step()
    done = batch["next", "done"].squeeze(-1)  # (2 T,): an episode ended at this step
    cost = batch["next", G, "info", "episode_cost"][done].sum(-1)  # per episode, over agents
    print(f"batch {k + 1}: {int(done.sum())} episodes, episode cost {cost.mean().item():.2f}")
