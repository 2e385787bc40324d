"""Holonomic double-integrator agents (paper eq. agent_i) and their exact zero-order-hold step.

State of agent i: position p_i = (x_i, y_i) and velocity v_i = (v_xi, v_yi); input u_i, the
acceleration, held constant over one sample dt:

    p_i(t + dt) = p_i + v_i dt + u_i dt^2 / 2
    v_i(t + dt) = v_i + u_i dt
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def step(p: FloatArray, v: FloatArray, u: FloatArray, dt: float) -> tuple[FloatArray, FloatArray]:
    """Exact ZOH step of the double integrator (eq. agent_i).

    Args:
        p: positions, shape (n_agents, 2).
        v: velocities, shape (n_agents, 2).
        u: accelerations held over the step, shape (n_agents, 2).
        dt: sample time.

    Returns:
        (p_next, v_next), new arrays of shape (n_agents, 2).
    """
    p_next = p + v * dt + (0.5 * dt * dt) * u
    v_next = v + u * dt
    return p_next, v_next


def clip_accel(u: FloatArray, max_accel: float) -> tuple[FloatArray, NDArray[np.int64]]:
    """The action box: each component of u (N, 2) clipped to [-max_accel, max_accel].

    Returns the clipped accelerations and, per agent, how many components were clipped (the
    env's ``accel_clipped``; ``run_trial`` counts their sum). u itself is not modified.
    """
    over = np.abs(u) > max_accel
    per_agent = np.count_nonzero(over, axis=1).astype(np.int64)
    if per_agent.any():
        u = np.clip(u, -max_accel, max_accel)
    return u, per_agent


def continuous_matrices() -> tuple[FloatArray, FloatArray]:
    """(A, B) of one agent's continuous-time model, state (x, y, v_x, v_y), input (u_x, u_y)."""
    A = np.zeros((4, 4))
    A[0, 2] = A[1, 3] = 1.0
    B = np.zeros((4, 2))
    B[2, 0] = B[3, 1] = 1.0
    return A, B


def discrete_matrices(dt: float) -> tuple[FloatArray, FloatArray]:
    """(Ad, Bd) of the exact ZOH discretisation over dt."""
    Ad = np.eye(4)
    Ad[0, 2] = Ad[1, 3] = dt
    Bd = np.zeros((4, 2))
    Bd[0, 0] = Bd[1, 1] = 0.5 * dt * dt
    Bd[2, 0] = Bd[3, 1] = dt
    return Ad, Bd
