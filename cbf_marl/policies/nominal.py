"""Nominal (performance) controllers u_0: the paper's LQR, and the protocol every nominal obeys.

A nominal controller maps the arena state to each agent's preferred acceleration u_0i, computed
independently of collision avoidance (paper Sec. IV). Each agent's u_0i depends only on what that
agent knows (its own state and goal for LQR; its own observation for a learned policy).
"""

from __future__ import annotations

from functools import lru_cache
from typing import Protocol, runtime_checkable

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from cbf_marl.dynamics import continuous_matrices, discrete_matrices
from cbf_marl.params import ArenaParams
from cbf_marl.policies.rl import RLNominal

FloatArray = NDArray[np.float64]


@runtime_checkable
class NominalController(Protocol):
    """Anything that gives every agent's nominal control u_0, shape (n_agents, 2)."""

    def reset(self, goals: FloatArray) -> None:
        """Start of a trial: goals has shape (n_agents, 2)."""

    def __call__(self, p: FloatArray, v: FloatArray, a_prev: FloatArray) -> FloatArray:
        """Nominal controls from positions p, velocities v and last applied accelerations
        a_prev (each shape (n_agents, 2)); returns u_0 of shape (n_agents, 2)."""
        ...


def reset_nominal(nominal: NominalController, goals: FloatArray, obstacles: FloatArray) -> None:
    """Start of a trial: a map-aware nominal (one with ``set_obstacles(obstacles)``, e.g. the
    path nominal) is first handed the static obstacles (public, shape (M, 3)), then every
    nominal gets ``reset(goals)``."""
    set_obstacles = getattr(nominal, "set_obstacles", None)
    if set_obstacles is not None:
        set_obstacles(np.asarray(obstacles, dtype=float).reshape(-1, 3))
    nominal.reset(goals)


def lqr_gain(q: float = 0.2, r: float = 1.0) -> FloatArray:
    """Continuous-time LQR gain K (shape (2, 4)) of one double-integrator agent, Q = q I4, R = r I2.

    Solved from the continuous algebraic Riccati equation. Closed form per axis:
    K = [sqrt(q/r), sqrt(q/r + 2 sqrt(q/r))]. Cached per (q, r): the solve cost ~5-25 ms, once
    per trial before (measured with ``cbf-marl table``: a fifth of its CPU time); a copy is
    returned so the cache cannot be modified.
    """
    return _lqr_gain(float(q), float(r)).copy()


@lru_cache(maxsize=32)
def _lqr_gain(q: float, r: float) -> FloatArray:
    A, B = continuous_matrices()
    Q = q * np.eye(4)
    R = r * np.eye(2)
    P = scipy.linalg.solve_continuous_are(A, B, Q, R)
    return np.linalg.solve(R, B.T @ P)


def dlqr_gain(q: float, r: float, dt: float) -> FloatArray:
    """Discrete-time LQR gain (shape (2, 4)) for the exact ZOH model at sample time dt (cached)."""
    return _dlqr_gain(float(q), float(r), float(dt)).copy()


@lru_cache(maxsize=32)
def _dlqr_gain(q: float, r: float, dt: float) -> FloatArray:
    Ad, Bd = discrete_matrices(dt)
    Q, R = q * np.eye(4), r * np.eye(2)
    P = scipy.linalg.solve_discrete_are(Ad, Bd, Q, R)
    return np.linalg.solve(R + Bd.T @ P @ Bd, Bd.T @ P @ Ad)


class LQR:
    """The paper's nominal controller: u_0i = -K (x_i - x_goal_i), K from the CARE (Sec. V).

    The goal state is (goal position, zero velocity). By default the continuous-time gain is
    applied at the sample rate (the paper gives Q and R, not a discrete design);
    ``discrete=True`` uses the discrete-time LQR of the ZOH model with the same Q, R (the
    per-sample cost weights Q, R, as in MATLAB's dlqr) instead.

    A finite ``params.lqr_max_speed`` v_max gives the *saturated* LQR (an option, not the
    paper's): u_0i = -k_p sat(p_i - g_i) - k_v v_i, the position error clipped to the norm
    e_max = (k_v / k_p) v_max. From rest along a line, v' = k_p e_max - k_v v rises to at most
    k_p e_max / k_v = v_max; within e_max of the goal it is the paper's LQR. The default ``inf``
    is the paper's LQR, bit for bit (the same expression).
    """

    def __init__(self, params: ArenaParams | None = None, discrete: bool = False) -> None:
        self.params = params or ArenaParams()
        self.discrete = bool(discrete)
        if self.discrete:
            self.K = dlqr_gain(self.params.lqr_q, self.params.lqr_r, self.params.dt)
        else:
            self.K = lqr_gain(self.params.lqr_q, self.params.lqr_r)
        self._kp = self.K[:, :2]
        self._kv = self.K[:, 2:]
        # Q = q I, R = r I give K = [k_p I, k_v I]: scalar gains avoid BLAS on tiny arrays
        kp, kv = self._kp[0, 0], self._kv[0, 0]
        scalar = np.allclose(self._kp, kp * np.eye(2)) and np.allclose(self._kv, kv * np.eye(2))
        self._scalar = (float(kp), float(kv)) if scalar else None
        #: e_max of the saturated LQR (inf: the paper's LQR); Q = q I, R = r I: scalar gains
        self.max_error = float(kv / kp * self.params.lqr_max_speed)
        self.goals: FloatArray | None = None

    def reset(self, goals: FloatArray) -> None:
        self.goals = np.array(goals, dtype=float)

    def __call__(
        self, p: FloatArray, v: FloatArray, a_prev: FloatArray | None = None
    ) -> FloatArray:
        if self.goals is None:
            raise RuntimeError("LQR.reset(goals) must be called before use")
        return self._control(p - self.goals, v)

    def _control(self, err: FloatArray, v: FloatArray) -> FloatArray:
        """u_0i = -K [e_i; v_i] for the position errors e_i (the LQR's: e_i = p_i - g_i)."""
        if self.max_error < np.inf:  # saturated LQR: |err_i| <= e_max
            e_max = self.max_error
            err = err * (e_max / np.maximum(np.linalg.norm(err, axis=1), e_max))[:, None]
        # u0_i = -K [p_i - g_i; v_i]
        if self._scalar is not None:
            kp, kv = self._scalar
            return -kp * err - kv * v
        return -err @ self._kp.T - v @ self._kv.T


def make_nominal(
    spec: str | NominalController, params: ArenaParams | None = None
) -> NominalController:
    """A nominal controller from a spec: ``"lqr"``, ``"lqr:discrete"``, ``"path"`` (the LQR
    along each agent's shortest path around the obstacles, :mod:`cbf_marl.policies.path`),
    ``"rl:PATH"`` (an SB3 model zip), or an object.

    An object is returned as is (it must have ``reset(goals)`` and ``__call__(p, v, a_prev)``).
    """
    params = params or ArenaParams()
    if not isinstance(spec, str):
        if not (callable(spec) and hasattr(spec, "reset")):
            raise ValueError(
                "nominal must be 'lqr', 'rl:PATH' or an object with reset(goals) and "
                f"__call__(p, v, a_prev); got {spec!r}"
            )
        return spec
    if spec == "lqr":
        return LQR(params)
    if spec == "lqr:discrete":
        return LQR(params, discrete=True)
    if spec == "path":
        from cbf_marl.policies.path import PathNominal  # it subclasses LQR

        return PathNominal(params)
    if spec.startswith("rl:"):
        path = spec[3:]
        if not path:
            raise ValueError("nominal 'rl:PATH' needs a model path after 'rl:'")

        return RLNominal(path, params)
    raise ValueError(
        f"nominal must be 'lqr', 'lqr:discrete', 'path' or 'rl:PATH', got {spec!r}"
    )
