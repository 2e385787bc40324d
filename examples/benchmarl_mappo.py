"""BenchMARL MAPPO (or IPPO) on the RL-ready arena, with or without the PCCA shield.

BenchMARL's defaults (experiment, algorithm, MLP) but the budget and 30 arenas. Prints, per
collected batch, the episodes that ended in it: success (fraction of agents at their goal at the
end), episode cost (summed over agents), return (per agent); ``--log`` appends JSON lines.
Usage: ``python examples/benchmarl_mappo.py [--algorithm mappo] [--shield pcca] [--frames 60000]``.
"""

import argparse
import json
import tempfile

from benchmarl.algorithms import IppoConfig, MappoConfig
from benchmarl.experiment import Experiment, ExperimentConfig
from benchmarl.experiment.callback import Callback
from benchmarl.models.mlp import MlpConfig

from cbf_marl.integrations.benchmarl_task import ArenaTask
from cbf_marl.integrations.torchrl_env import episode_metrics

ap = argparse.ArgumentParser()
ap.add_argument("--algorithm", choices=["mappo", "ippo"], default="mappo")
ap.add_argument("--shield", default="pcca", help="a CBF filter, or none")
ap.add_argument("--frames", type=int, default=60_000, help="total frames (env steps x arenas)")
ap.add_argument("--frames-per-batch", type=int, default=6000)
ap.add_argument("--n-envs", type=int, default=30, help="arenas stepped together")
ap.add_argument("--minibatch", type=int, default=400)
ap.add_argument("--minibatch-iters", type=int, default=45, help="BenchMARL's default: 45")
ap.add_argument("--max-cycles", type=int, default=200)
ap.add_argument("--seed", type=int, default=0)
ap.add_argument("--log", default=None, help="append one JSON line per batch to this file")
args = ap.parse_args()
shield = None if args.shield == "none" else args.shield
task = ArenaTask.ARENA_RL.get_task({"max_steps": args.max_cycles, "shield": shield})
cfg = ExperimentConfig.get_from_yaml()  # BenchMARL's defaults, then the budget
cfg.max_n_frames, cfg.on_policy_collected_frames_per_batch = args.frames, args.frames_per_batch
cfg.on_policy_n_envs_per_worker, cfg.on_policy_minibatch_size = args.n_envs, args.minibatch
cfg.on_policy_n_minibatch_iters = args.minibatch_iters
cfg.sampling_device = cfg.train_device = "cpu"
cfg.evaluation, cfg.loggers, cfg.create_json, cfg.checkpoint_at_end = False, [], False, False
cfg.save_folder = tempfile.mkdtemp()


class Curve(Callback):
    frames = 0

    def on_batch_collected(self, batch):
        Curve.frames += batch.numel()
        m = {"frames": Curve.frames, **episode_metrics(batch), "algorithm": args.algorithm,
             "shield": args.shield, "seed": args.seed}  # fmt: skip
        print(f"frames {m['frames']}: {m['episodes']:.0f} episodes, success {m['success']:.2f}, "
              f"episode cost {m['cost']:.2f}, return {m['return']:.1f}", flush=True)  # fmt: skip
        if args.log:
            with open(args.log, "a") as f:
                f.write(json.dumps(m) + "\n")


algo = (MappoConfig if args.algorithm == "mappo" else IppoConfig).get_from_yaml()
Experiment(task, algo, MlpConfig.get_from_yaml(), seed=args.seed, config=cfg,
           critic_model_config=MlpConfig.get_from_yaml(), callbacks=[Curve()]).run()  # fmt: skip
