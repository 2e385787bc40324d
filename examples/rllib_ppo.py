"""RLlib PPO (new API stack, default settings) on the CBF-shielded arena; prints episode cost.

Usage: ``python examples/rllib_ppo.py [--iterations 5] [--shield pcca]``
(``--shield none`` trains on the plain arena).
"""

import argparse

import ray
from ray.rllib.algorithms.ppo import PPOConfig
from ray.rllib.callbacks.callbacks import RLlibCallback
from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv
from ray.tune.registry import register_env

from cbf_marl import arena_v0
from cbf_marl.shield import shielded_env

ap = argparse.ArgumentParser()
ap.add_argument("--iterations", type=int, default=5)
ap.add_argument("--shield", default="pcca", help="a CBF filter, or none for the plain arena")
ap.add_argument("--n-agents", type=int, default=5)
ap.add_argument("--max-cycles", type=int, default=200)
args = ap.parse_args()


def make(_config):
    kw = dict(n_agents=args.n_agents, max_cycles=args.max_cycles)
    env = arena_v0.parallel_env(**kw) if args.shield == "none" else shielded_env(args.shield, **kw)
    return ParallelPettingZooEnv(env)


class EpisodeCost(RLlibCallback):
    """Log the episode's safety cost (summed over agents) next to RLlib's returns."""

    def on_episode_end(self, *, episode, metrics_logger, **kwargs):
        infos = episode.get_infos(-1)
        metrics_logger.log_value("episode_cost", sum(i["episode_cost"] for i in infos.values()))


register_env("arena", make)
ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
config = (
    PPOConfig()
    .environment("arena")
    .env_runners(num_env_runners=0)
    .multi_agent(policies={"shared"}, policy_mapping_fn=lambda agent_id, *a, **k: "shared")
    .training(train_batch_size_per_learner=2 * args.max_cycles, minibatch_size=args.max_cycles)
    .callbacks(EpisodeCost)
)
algo = config.build_algo()
for it in range(args.iterations):
    runners = algo.train()["env_runners"]
    print(
        f"iteration {it + 1}: episode_return_mean {runners['episode_return_mean']:.2f}, "
        f"episode cost {runners['episode_cost']:.2f}"
    )
algo.stop()
ray.shutdown()
