"""The algorithms of ``cbf-marl train --algo``: SB3 classes by name, imported on first use.

Both the trainer (:mod:`cbf_marl.rl.training`) and the nominal adapter
(:mod:`cbf_marl.policies.rl`, which must load a saved model of any of them) read this registry;
it imports neither torch nor stable-baselines3 itself. Adding an algorithm is one entry.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class AlgoSpec:
    """An SB3 algorithm (``module:attribute``) and its default hyperparameters.

    Attributes:
        target: where the class lives, e.g. ``"stable_baselines3:PPO"``.
        hyperparameters: keyword arguments of the class.
    """

    target: str
    hyperparameters: dict[str, Any]

    def load_class(self) -> Any:
        """The SB3 class (imports stable-baselines3 and torch on the first call)."""
        module, _, attr = self.target.partition(":")
        return getattr(importlib.import_module(module), attr)


#: algorithms of ``cbf-marl train --algo``; adding one is one line
ALGOS: dict[str, AlgoSpec] = {
    "ppo": AlgoSpec(
        "stable_baselines3:PPO",
        {
            "n_steps": 128,  # per vector slot: 8 arenas x 5 agents x 128 = 5120 per rollout
            "batch_size": 512,
            "n_epochs": 10,
            "learning_rate": 3e-4,
            "gamma": 0.99,  # 100 steps = 5 s of look-ahead
            "gae_lambda": 0.95,
            "clip_range": 0.2,
            "ent_coef": 0.0,
            "vf_coef": 0.5,
            "max_grad_norm": 0.5,
            "policy_kwargs": {"net_arch": [64, 64], "log_std_init": -0.5},
        },
    ),
}
