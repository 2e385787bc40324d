"""Reinforcement learning of a shared nominal policy, the CBF shield in the loop.

* :mod:`~cbf_marl.rl.features`: the observation/action interface (pure numpy);
* :mod:`~cbf_marl.rl.algos`: the algorithm registry (SB3 classes imported lazily);
* :mod:`~cbf_marl.rl.env`: :class:`~cbf_marl.rl.env.SharedPolicyEnv`, the shielded arena with
  the shared policy's observations and actions;
* :mod:`~cbf_marl.rl.vec_env`, :mod:`~cbf_marl.rl.callbacks`, :mod:`~cbf_marl.rl.training`:
  the SB3 pipeline (need the ``rl`` extra).

A trained model is used as a nominal controller through :mod:`cbf_marl.policies.rl`. This
package's ``__init__`` imports nothing heavy (no torch, no stable-baselines3).
"""

from cbf_marl.rl.features import RLSpec, actions_to_accel, rl_features

__all__ = ["RLSpec", "actions_to_accel", "rl_features"]
