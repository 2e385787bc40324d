"""TorchRL MAPPO (shared actor, central critic): its multi-agent PPO tutorial's settings (6000
frames per batch, 30 epochs, minibatches of 400, lr 3e-4) but ``normalize_advantage=True``
(docs/results/baselines.md), one torch thread; per batch a ``Curve`` point. ``--batches 10``."""

import argparse

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torchrl.collectors import Collector
from torchrl.envs import RewardSum, TransformedEnv
from torchrl.modules import MultiAgentMLP, ProbabilisticActor, TanhNormal
from torchrl.objectives import ClipPPOLoss, ValueEstimators

from cbf_marl.integrations.torchrl_env import GROUP as G  # "agents"
from cbf_marl.integrations.torchrl_env import ArenaTorchRLEnv, Curve, Evaluation

ap = argparse.ArgumentParser()
for flag, default in [("batches", 10), ("num-envs", 30), ("frames-per-batch", 6000), ("seed", 0),
                      ("max-cycles", 200), ("epochs", 30), ("minibatch", 400), ("eval-seed", 1000),
                      ("normalize-advantage", 1), ("eval-episodes", 30)]:  # fmt: skip
    ap.add_argument(f"--{flag}", type=int, default=default)
ap.add_argument("--shield", default="pcca", help="a CBF filter, or none")
ap.add_argument("--log", default=None, help="append one JSON line per batch (Curve) to this file")
args = ap.parse_args()
torch.set_num_threads(1), torch.manual_seed(args.seed)  # 1 thread: docs/results/baselines.md
N, B, T, F = 5, args.num_envs, args.max_cycles, args.frames_per_batch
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
loss = ClipPPOLoss(actor, critic, clip_epsilon=0.2, entropy_coeff=1e-4,  # the tutorial's, but:
                   normalize_advantage=bool(args.normalize_advantage))  # fmt: skip
loss.set_keys(reward=(G, "reward"), action=(G, "action"), value=(G, "state_value"),
              done=(G, "done"), terminated=(G, "terminated"))  # fmt: skip
loss.make_value_estimator(ValueEstimators.GAE, gamma=0.99, lmbda=0.9)
optim = torch.optim.Adam(loss.parameters(), lr=3e-4)
collector = Collector(env, actor, frames_per_batch=F, total_frames=F * args.batches)
evaluation = Evaluation(args.eval_episodes, shield, args.eval_seed, T, n_agents=N)  # unseen seeds
curve = Curve(evaluation, args.log, algorithm="mappo", shield=args.shield, seed=args.seed)
for batch in collector:
    curve.collected(batch)
    for key in ("done", "terminated"):  # the arena's done, per agent (as for VMAS)
        batch["next", G, key] = batch["next", key].unsqueeze(-1).expand(*batch.shape, N, 1)
    with torch.no_grad():
        loss.value_estimator(batch, params=loss.critic_network_params)
    for _ in range(args.epochs):
        for idx in torch.randperm(batch.numel()).split(args.minibatch):
            optim.zero_grad()
            terms = loss(batch.reshape(-1)[idx])
            sum(v for k_, v in terms.items() if k_.startswith("loss_")).backward()
            torch.nn.utils.clip_grad_norm_(loss.parameters(), 1.0)
            optim.step()
    curve.trained(actor)
