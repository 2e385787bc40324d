"""BenchMARL MAPPO (or IPPO) on the RL-ready arena, with or without the PCCA shield.

BenchMARL's defaults (experiment, algorithm, MLP) but the budget, 30 arenas per batch, one torch
thread, no loggers, ``Evaluation`` (deterministic, 30 fixed unseen seeds, every batch) for its own
and advantages normalised per minibatch (``--normalize-advantage``; BenchMARL fixes False: see
docs/results/baselines.md). Prints and (``--log``) appends a ``Curve`` point per batch.
Usage: ``python examples/benchmarl_mappo.py [--algorithm mappo] [--shield pcca] [--frames 60000]``.
"""

import argparse
import tempfile

import torch
from benchmarl.algorithms import IppoConfig, MappoConfig
from benchmarl.experiment import Experiment, ExperimentConfig
from benchmarl.experiment.callback import Callback
from benchmarl.models.mlp import MlpConfig

from cbf_marl.integrations.benchmarl_task import ArenaTask
from cbf_marl.integrations.torchrl_env import Curve, Evaluation

ap = argparse.ArgumentParser()
ap.add_argument("--algorithm", choices=["mappo", "ippo"], default="mappo")
ap.add_argument("--shield", default="pcca", help="a CBF filter, or none")
ap.add_argument("--log", default=None, help="append one JSON line per batch (Curve) to this file")
for flag, default in [("frames", 60_000), ("frames-per-batch", 6000), ("n-envs", 30),
                      ("seed", 0), ("minibatch", 400), ("minibatch-iters", 45),
                      ("max-cycles", 200), ("normalize-advantage", 1),
                      ("eval-episodes", 30), ("eval-seed", 1000)]:  # fmt: skip
    ap.add_argument(f"--{flag}", type=int, default=default)
args = ap.parse_args()
torch.set_num_threads(1)  # more threads than free cores stalls every small matmul
shield = None if args.shield == "none" else args.shield
task = ArenaTask.ARENA_RL.get_task({"max_steps": args.max_cycles, "shield": shield})
cfg = ExperimentConfig.get_from_yaml()  # BenchMARL's defaults, then the budget
cfg.max_n_frames, cfg.on_policy_collected_frames_per_batch = args.frames, args.frames_per_batch
cfg.on_policy_n_envs_per_worker, cfg.on_policy_minibatch_size = args.n_envs, args.minibatch
cfg.on_policy_n_minibatch_iters = args.minibatch_iters
cfg.sampling_device = cfg.train_device = "cpu"
cfg.evaluation, cfg.loggers, cfg.create_json, cfg.checkpoint_at_end = False, [], False, False
cfg.save_folder = tempfile.mkdtemp()


class CurveCallback(Callback):
    def on_batch_collected(self, batch):
        curve.collected(batch)

    def on_train_end(self, training_td, group):
        curve.trained(self.experiment.policy)


algo = (MappoConfig if args.algorithm == "mappo" else IppoConfig).get_from_yaml()
experiment = Experiment(task, algo, MlpConfig.get_from_yaml(), seed=args.seed, config=cfg,
           critic_model_config=MlpConfig.get_from_yaml(), callbacks=[CurveCallback()])  # fmt: skip
for loss in experiment.losses.values():  # BenchMARL builds ClipPPOLoss(normalize_advantage=False)
    loss.normalize_advantage = bool(args.normalize_advantage)
evaluation = Evaluation(args.eval_episodes, shield, args.eval_seed, args.max_cycles)
curve = Curve(evaluation, args.log, algorithm=args.algorithm, shield=args.shield, seed=args.seed)
experiment.run()
