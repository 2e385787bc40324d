"""The arena's per-agent reward: weighted progress, collision, wall, arrival and effort terms."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class RewardWeights:
    """Weights of the reward terms (docs/env.md, "Rewards"); the env's ``reward_*`` kwargs.

    With d_i the distance of agent i to its goal, on each step k -> k+1 the reward is
    ``progress (d_i(k) - d_i(k+1)) + collision [in contact] + wall [outside the arena]
    + arrival [first step converged] + effort |u_i|^2``, contact and wall at the new state.
    """

    reward_progress: float = 1.0
    reward_collision: float = -10.0
    reward_wall: float = -1.0
    reward_arrival: float = 5.0
    reward_effort: float = -0.001

    def __post_init__(self) -> None:
        for f in fields(self):
            w = getattr(self, f.name)
            if isinstance(w, bool) or not isinstance(w, (int, float, np.floating, np.integer)):
                raise ValueError(f"{f.name} must be a real number, got {w!r}")
            if not math.isfinite(w):
                raise ValueError(f"{f.name} must be finite, got {w!r}")
            object.__setattr__(self, f.name, float(w))

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))

    def rewards(
        self,
        progress: FloatArray,
        contact: NDArray[np.bool_],
        outside: NDArray[np.bool_],
        arrival: NDArray[np.bool_],
        u: FloatArray,
    ) -> FloatArray:
        """Per-agent rewards (N,) from the terms of one step (class docstring); leading batch
        axes broadcast (the vector env's (B, N))."""
        return (
            self.reward_progress * progress
            + self.reward_collision * contact
            + self.reward_wall * outside
            + self.reward_arrival * arrival
            + self.reward_effort * np.einsum("...j,...j->...", u, u)
        )
