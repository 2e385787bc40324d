"""Trial metrics of the paper (Sec. V): convergence and the minimum barrier value."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from cbf_marl.barriers import pair_h
from cbf_marl.params import ArenaParams

FloatArray = NDArray[np.float64]


def agents_converged(
    p: FloatArray, v: FloatArray, goals: FloatArray, params: ArenaParams
) -> NDArray[np.bool_]:
    """Per agent: within ``goal_pos_tol`` of its goal and slower than ``goal_vel_tol``."""
    dp = p - goals
    pos_ok = np.add.reduce(dp * dp, axis=1) < params.goal_pos_tol**2
    vel_ok = np.add.reduce(v * v, axis=1) < params.goal_vel_tol**2
    return pos_ok & vel_ok


def h_true_min(p: FloatArray, params: ArenaParams) -> float:
    """min_ij |xi_ij|^2 - (2 r0)^2: the barrier against the agents' true size (+inf alone)."""
    if p.shape[0] < 2:
        return float("inf")
    return float(np.min(pair_h(p, params.true_r_sq)))
