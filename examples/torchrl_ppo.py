"""TorchRL MAPPO (shared actor, central critic; its multi-agent PPO tutorial's settings) on the
batched arena. Per batch, over the episodes that ended in it: success (fraction of agents at
their goal), episode cost (summed over agents), return (per agent). ``--batches 10``."""

import argparse
import json

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torchrl.collectors import Collector
from torchrl.envs import RewardSum, TransformedEnv
from torchrl.modules import MultiAgentMLP, ProbabilisticActor, TanhNormal
from torchrl.objectives import ClipPPOLoss, ValueEstimators

from cbf_marl.integrations.torchrl_env import GROUP as G  # "agents"
from cbf_marl.integrations.torchrl_env import ArenaTorchRLEnv, episode_metrics

ap = argparse.ArgumentParser()
for flag, default in [("batches", 10), ("num-envs", 30), ("max-cycles", 200), ("epochs", 30),
                      ("minibatch", 400), ("seed", 0)]:  # fmt: skip
    ap.add_argument(f"--{flag}", type=int, default=default)
ap.add_argument("--shield", default="pcca", help="a CBF filter, or none")
ap.add_argument("--log", default=None, help="append one JSON line per batch to this file")
args = ap.parse_args()
torch.manual_seed(args.seed)
N, B, T = 5, args.num_envs, args.max_cycles
shield = None if args.shield == "none" else args.shield  # B arenas at once:
base = ArenaTorchRLEnv(B, shield, n_agents=N, max_cycles=T, seed=args.seed)
env = TransformedEnv(base, RewardSum([(G, "reward")], [(G, "episode_reward")], ["_reset"]))
dim, obs = env.observation_spec[G, "observation"].shape[-1], [(G, "observation")]
kw = {"n_agents": N, "share_params": True, "depth": 2, "num_cells": 256}
mlp = lambda out, c: MultiAgentMLP(dim, out, centralised=c, activation_class=torch.nn.Tanh, **kw)  # noqa: E731
loc_scale = [(G, "loc"), (G, "scale")]
net = TensorDictModule(torch.nn.Sequential(mlp(4, False), NormalParamExtractor()), obs, loc_scale)
actor = ProbabilisticActor(net, loc_scale, [(G, "action")], spec=env.full_action_spec[G, "action"],
                           distribution_class=TanhNormal, return_log_prob=True)  # fmt: skip
critic = TensorDictModule(mlp(1, True), obs, [(G, "state_value")])
loss = ClipPPOLoss(actor, critic, clip_epsilon=0.2, entropy_coeff=1e-4, normalize_advantage=False)
loss.set_keys(reward=(G, "reward"), action=(G, "action"), value=(G, "state_value"),
              done=(G, "done"), terminated=(G, "terminated"))  # fmt: skip
loss.make_value_estimator(ValueEstimators.GAE, gamma=0.99, lmbda=0.9)
optim = torch.optim.Adam(loss.parameters(), lr=3e-4)
collector = Collector(env, actor, frames_per_batch=B * T, total_frames=B * T * args.batches)
for k, batch in enumerate(collector):
    for key in ("done", "terminated"):  # the arena's done, per agent (as for VMAS)
        batch["next", G, key] = batch["next", key].unsqueeze(-1).expand(*batch.shape, N, 1)
    with torch.no_grad():
        loss.value_estimator(batch, params=loss.critic_network_params)
    for _ in range(args.epochs):
        for idx in torch.randperm(B * T).split(args.minibatch):
            optim.zero_grad()
            terms = loss(batch.reshape(-1)[idx])
            sum(v for k_, v in terms.items() if k_.startswith("loss_")).backward()
            torch.nn.utils.clip_grad_norm_(loss.parameters(), 1.0)
            optim.step()
    m = {"frames": (k + 1) * B * T, **episode_metrics(batch), "shield": args.shield}
    print(f"frames {m['frames']}: {m['episodes']:.0f} episodes, success {m['success']:.2f}, "
          f"episode cost {m['cost']:.2f}, return {m['return']:.1f}", flush=True)  # fmt: skip
    if args.log:
        open(args.log, "a").write(json.dumps(m) + "\n")
