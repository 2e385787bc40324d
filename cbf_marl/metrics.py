"""Trial metrics of the paper (Sec. V): convergence, the minimum barrier value, the safety cost."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from cbf_marl.barriers import pair_h
from cbf_marl.params import ArenaParams

FloatArray = NDArray[np.float64]

#: at the end of a gridlocked trial every agent is slower than this (units/s); also the stall
#: threshold of the deadlock resolution (cbf_marl.policies.deadlock)
GRIDLOCK_SPEED = 0.05


def agents_converged(
    p: FloatArray, v: FloatArray, goals: FloatArray, params: ArenaParams
) -> NDArray[np.bool_]:
    """Per agent: within ``goal_pos_tol`` of its goal and slower than ``goal_vel_tol``
    (arrays (..., N, 2), leading batch axes allowed)."""
    dp = p - goals
    pos_ok = np.add.reduce(dp * dp, axis=-1) < params.goal_pos_tol**2
    vel_ok = np.add.reduce(v * v, axis=-1) < params.goal_vel_tol**2
    return pos_ok & vel_ok


def h_true_min(p: FloatArray, params: ArenaParams) -> float:
    """min_ij |xi_ij|^2 - (2 r0)^2: the barrier against the agents' true size (+inf alone)."""
    if p.shape[0] < 2:
        return float("inf")
    return float(np.min(pair_h(p, params.true_r_sq)))


class SafetyViolations(NamedTuple):
    """Per-agent violated safety constraints at one instant (:func:`safety_violations`).

    Attributes:
        n_contacts: number of other agents j with h_ij < 0 against the true size,
            ``|p_i - p_j| < 2 r0`` (eq. h_ij with m = 0), shape (N,) int.
        outside: the agent's centre is outside the arena, ``|p_i| > R0 - r0``, (N,) bool.
        cost: the safety cost c_i, one per violated constraint:
            ``n_contacts + outside + n_obstacle_contacts``, (N,).
        depth: the continuous variant, metres of violation summed over the violated
            constraints: ``sum_j max(0, 2 r0 - |xi_ij|) + max(0, |p_i| - (R0 - r0))
            + sum_k max(0, r0 + rho_k - |p_i - c_k|)``, (N,).
        n_obstacle_contacts: number of static obstacles k the agent touches,
            ``|p_i - c_k| < r0 + rho_k`` (h_ik < 0), shape (N,) int (0 without obstacles).
    """

    n_contacts: NDArray[np.int64]
    outside: NDArray[np.bool_]
    cost: FloatArray
    depth: FloatArray
    n_obstacle_contacts: NDArray[np.int64]


def safety_violations(
    p: FloatArray,
    params: ArenaParams,
    d2: FloatArray | None = None,
    obstacles: FloatArray | None = None,
) -> SafetyViolations:
    """The safety constraints every agent violates at positions ``p`` (N, 2).

    The single definition of the safety cost (Safety-Gymnasium's ``infos["cost"]``) used by the
    env, the shield and RL training. A constraint type is one term of ``cost`` and ``depth``;
    new types (e.g. static obstacles) are added here as further terms.

    Broadcasts over leading batch axes (the vector env's (B, N, 2)), with the same floats.

    Args:
        p: positions, shape (N, 2) (or (..., N, 2)).
        params: the arena (``agent_radius``, ``arena_radius``).
        d2: optional precomputed squared centre distances, shape (N, N) (diagonal ignored).
        obstacles: static obstacles, shape (M, 3) rows [x, y, radius] (None: none).
    """
    p = np.asarray(p, dtype=np.float64)
    if d2 is None:
        D = p[..., None, :, :] - p[..., :, None, :]
        d2 = np.einsum("...ijk,...ijk->...ij", D, D)
    contact = d2 < params.true_r_sq  # h_ij < 0 against the true size 2 r0
    diag = np.arange(p.shape[-2])
    contact[..., diag, diag] = False
    n_contacts = np.count_nonzero(contact, axis=-1)
    gap = np.zeros(d2.shape)  # the overlap 2 r0 - |xi_ij| of the pairs in contact
    gap[contact] = 2.0 * params.agent_radius - np.sqrt(d2[contact])
    # arena wall: |p_i| <= R0 - r0 (the soft barrier h_w,i >= 0 of cbf_marl.barriers)
    excess = np.sqrt(np.einsum("...j,...j->...", p, p)) - params.wall_radius
    outside = excess > 0.0
    cost = n_contacts + outside.astype(np.float64)
    depth = gap.sum(axis=-1) + np.maximum(excess, 0.0)
    n_obst = np.zeros(p.shape[:-1], dtype=np.int64)
    if obstacles is not None and len(obstacles):  # static obstacles: h_ik < 0
        dc = p[..., :, None, :] - obstacles[:, :2]
        dist = np.sqrt(np.einsum("...mk,...mk->...m", dc, dc))  # |p_i - c_k|
        inside = np.maximum(params.agent_radius + obstacles[:, 2] - dist, 0.0)
        n_obst = np.count_nonzero(inside > 0.0, axis=-1).astype(np.int64)
        cost = cost + n_obst
        depth = depth + inside.sum(axis=-1)
    return SafetyViolations(n_contacts.astype(np.int64), outside, cost, depth, n_obst)


def safety_cost(p: FloatArray, params: ArenaParams) -> FloatArray:
    """Per-agent safety cost c_i at positions ``p``: 1.0 per violated constraint (see above)."""
    return safety_violations(p, params).cost
