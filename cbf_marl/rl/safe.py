"""Safe-RL training terms: the safety cost in the reward, fixed (cost penalty) or with a learned
Lagrange multiplier (PPO-Lagrangian).

The cost is the env's per-agent safety cost ``c_i`` (``infos[agent]["cost"]``,
:func:`cbf_marl.metrics.safety_cost`: 1 per violated constraint per step), and an episode's
cost ``J_c`` sums it over the episode's steps and agents. Both methods train on the reward
``r_i - w c_i``:

* **cost penalty** (``cbf-marl train --cost-penalty W``): ``w = W`` fixed;
* **PPO-Lagrangian** (``--lagrangian --cost-limit C``): the constrained problem
  ``max E[R] s.t. E[J_c] <= C`` through its Lagrangian ``E[R] - lambda (E[J_c] - C)``;
  ``w = lambda`` is learned by projected dual ascent after every rollout on the mean cost of
  the episodes that rollout finished, ``lambda <- max(0, lambda + lr (mean J_c - C))``
  (:class:`LagrangeMultiplier`), while PPO ascends the primal with ``lambda`` fixed. This is the
  reward-shaping form of PPO-Lagrangian (one critic for ``r - lambda c``), written on top of SB3
  as a callback (:class:`LagrangianCallback`) that writes ``w`` into every training env.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass
class LagrangeMultiplier:
    """The multiplier lambda >= 0 of ``E[J_c] <= cost_limit``, by projected dual ascent.

    Attributes:
        cost_limit: C, the budget of episode cost.
        lr: step size of the dual ascent (per unit of cost above the budget).
        value: the current lambda (initial value ``init``).
    """

    cost_limit: float
    lr: float = 0.01
    value: float = 0.0

    def __post_init__(self) -> None:
        for name in ("cost_limit", "lr", "value"):
            x = getattr(self, name)
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
                raise ValueError(f"{name} must be a finite number, got {x!r}")
            if x < 0 or (name == "lr" and x == 0):
                raise ValueError(f"{name} must be {'> 0' if name == 'lr' else '>= 0'}, got {x!r}")
        self.value = float(self.value)

    def update(self, episode_costs: Sequence[float]) -> float:
        """One dual step on the mean of ``episode_costs`` (none: unchanged); the new lambda."""
        if len(episode_costs):
            gap = float(np.mean(episode_costs)) - self.cost_limit
            self.value = max(0.0, self.value + self.lr * gap)  # projection onto lambda >= 0
        return self.value
