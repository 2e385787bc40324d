"""Nominal (performance) controllers u_0: the paper's LQR, and the protocol every nominal obeys.

A nominal controller maps the arena state to each agent's preferred acceleration u_0i, computed
independently of collision avoidance (paper Sec. IV). Each agent's u_0i depends only on what that
agent knows (its own state and goal for LQR; its own observation for a learned policy).
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Protocol, runtime_checkable

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from cbf_marl.dynamics import continuous_matrices, discrete_matrices
from cbf_marl.params import ArenaParams
from cbf_marl.policies.orca import ORCAConfig, ORCANominal
from cbf_marl.policies.path import (
    DEFAULT_MARGIN,
    DEFAULT_MAX_SPEED,
    DEFAULT_SIDES,
    EdgeCost,
    Roadmap,
)
from cbf_marl.policies.path_kernels import NUMPY_KERNELS, kernels
from cbf_marl.policies.rl import RLNominal, read_spec, resolve_model_path
from cbf_marl.rl.features import RLSpec, contact_gate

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


def lqr_gain(q: float = 0.2, r: float = 1.0, qv: float | None = None) -> FloatArray:
    """Continuous-time LQR gain K (shape (2, 4)) of one double-integrator agent, R = r I2 and
    Q = q I4 (the paper's), or with ``qv`` the two-weight Q = diag(q, q, qv, qv).

    Solved from the continuous algebraic Riccati equation. Closed form per axis (x = (e, v),
    A = [[0, 1], [0, 0]], B = [0, 1]^T, P = [[p1, p2], [p2, p3]]): the CARE's entries are
    q - p2^2 / r = 0, p1 - p2 p3 / r = 0 and qv + 2 p2 - p3^2 / r = 0, so
    K = [p2, p3] / r = [sqrt(q/r), sqrt(qv/r + 2 sqrt(q/r))] (qv = q: the paper's
    [sqrt(q/r), sqrt(q/r + 2 sqrt(q/r))]; tests/test_two_weight_lqr.py checks both forms).
    Cached per (q, r, qv): the solve cost ~5-25 ms, once per trial before (measured with
    ``cbf-marl table``: a fifth of its CPU time); a copy is returned so the cache cannot be
    modified.
    """
    return _lqr_gain(float(q), float(r), None if qv is None else float(qv)).copy()


@lru_cache(maxsize=32)
def _lqr_gain(q: float, r: float, qv: float | None) -> FloatArray:
    A, B = continuous_matrices()
    Q = q * np.eye(4) if qv is None else np.diag([q, q, qv, qv])
    R = r * np.eye(2)
    P = scipy.linalg.solve_continuous_are(A, B, Q, R)
    return np.linalg.solve(R, B.T @ P)


def dlqr_gain(q: float, r: float, dt: float, qv: float | None = None) -> FloatArray:
    """Discrete-time LQR gain (shape (2, 4)) for the exact ZOH model at sample time dt (cached);
    ``qv`` as in :func:`lqr_gain`."""
    return _dlqr_gain(float(q), float(r), float(dt), None if qv is None else float(qv)).copy()


@lru_cache(maxsize=32)
def _dlqr_gain(q: float, r: float, dt: float, qv: float | None) -> FloatArray:
    Ad, Bd = discrete_matrices(dt)
    Q = q * np.eye(4) if qv is None else np.diag([q, q, qv, qv])
    R = r * np.eye(2)
    P = scipy.linalg.solve_discrete_are(Ad, Bd, Q, R)
    return np.linalg.solve(R + Bd.T @ P @ Bd, Bd.T @ P @ Ad)


class LQR:
    """The paper's nominal controller: u_0i = -K (x_i - x_goal_i), K from the CARE (Sec. V).

    Q = q I4 (``params.lqr_q``), or the two-weight Q = diag(q_p, q_p, q_v, q_v) when
    ``params.lqr_qv`` = q_v is set (not the paper's; :func:`lqr_gain`).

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
            self.K = dlqr_gain(
                self.params.lqr_q, self.params.lqr_r, self.params.dt, self.params.lqr_qv
            )
        else:
            self.K = lqr_gain(self.params.lqr_q, self.params.lqr_r, self.params.lqr_qv)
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


class GatedLQR(LQR):
    """The LQR through a contact gate (``nominal="lqr:contact_gate=EPS[,k_neighbors=K]"``): for
    every agent i and each of its K nearest others j with h_ij = |p_j - p_i|^2 - (2 r0)^2 < EPS,
    u_0i loses its component into j (:func:`cbf_marl.rl.features.contact_gate`, the whole
    nominal projected onto {u : (p_j - p_i) . u <= 0}). It is the gated front's baseline of
    ``scripts/rl_front.py``: a residual model's interface with its residual off
    (``residual_contact_lqr``), without the policy's forward pass. Uses only agent i's
    observation (the positions of its K nearest), so it is legal behind every filter.
    """

    def __init__(self, params: ArenaParams | None = None, eps: float = 0.3,
                 k_neighbors: int = 4) -> None:
        super().__init__(params)
        # residual_q only marks the spec as a residual one (RLSpec needs it for the gate)
        self.gate_spec = RLSpec(k_neighbors=k_neighbors, residual_q=1.0, residual_contact=eps,
                                residual_contact_lqr=True)

    @classmethod
    def from_spec(cls, text: str, params: ArenaParams) -> GatedLQR:
        """``"contact_gate=EPS[,k_neighbors=K]"`` (after ``lqr:``) -> a GatedLQR."""
        opts: dict[str, float] = {}
        for item in filter(None, (t.strip() for t in text.split(","))):
            key, eq, val = item.partition("=")
            try:
                if not eq or key not in ("contact_gate", "k_neighbors"):
                    raise ValueError
                opts[key] = float(val)
            except ValueError:
                raise ValueError(
                    f"nominal 'lqr:{text}': {item!r} must be contact_gate=EPS (a number >= 0) "
                    "or k_neighbors=K (an integer >= 1)"
                ) from None
        if "contact_gate" not in opts:
            raise ValueError(f"nominal 'lqr:{text}' needs contact_gate=EPS")
        k = opts.get("k_neighbors", 4.0)
        if k != int(k) or k < 1:
            raise ValueError(f"nominal 'lqr:{text}': k_neighbors must be an integer >= 1")
        return cls(params, opts["contact_gate"], int(k))

    def __call__(
        self, p: FloatArray, v: FloatArray, a_prev: FloatArray | None = None
    ) -> FloatArray:
        return contact_gate(super().__call__(p, v, a_prev), p, self.gate_spec, self.params)


#: the nominal spec strings :func:`make_nominal` takes (the CLI's ``--nominal`` help lists them)
NOMINAL_SPECS = (
    "lqr", "lqr:discrete", "lqr:contact_gate=EPS", "path", "orca", "orca:KEY=VALUE,...",
    "rl:PATH",
)


class PathNominal(LQR):
    """The LQR along each agent's shortest path around the inflated obstacles
    (:mod:`cbf_marl.policies.path`: the roadmap and the tracking rule); without obstacles
    exactly :class:`LQR`.

    Args:
        params: arena and LQR parameters.
        margin: clearance added to r0 + rho_k for planning (default 0.3).
        n_sides: polygon vertices per obstacle (default 16).
        switch: how far before a corner (along the next leg) it counts as passed
            (default r0 / 2).
        check_every: samples between the corner checks (default 2).
        max_speed: with obstacles, the saturated LQR's speed bound v_max (the position error
            clipped to e_max = (k_v / k_p) v_max, :class:`~cbf_marl.policies.nominal.LQR`;
            default :data:`DEFAULT_MAX_SPEED`; ``params.lqr_max_speed`` when that is finite;
            inf: none). Without obstacles it is not used: the paper's LQR.
        edge_cost: the roadmap's edge weights (:class:`~cbf_marl.policies.path.Roadmap`;
            default None: lengths, the shortest path). A function of the map only keeps the
            nominal legal for the decentralized policies.
    """

    def __init__(
        self,
        params: ArenaParams | None = None,
        margin: float = DEFAULT_MARGIN,
        n_sides: int = DEFAULT_SIDES,
        switch: float | None = None,
        check_every: int = 2,
        max_speed: float | None = None,
        edge_cost: EdgeCost | None = None,
    ) -> None:
        super().__init__(params)
        self.edge_cost = edge_cost
        prm_vmax = self.params.lqr_max_speed
        vmax = (prm_vmax if math.isfinite(prm_vmax) else DEFAULT_MAX_SPEED) if max_speed is None \
            else float(max_speed)
        if not vmax > 0:
            raise ValueError(f"path nominal: max_speed must be > 0, got {max_speed!r}")
        self.max_speed = vmax
        self._lqr_max_error = self.max_error  # the LQR's own (inf: the paper's)
        kp, kv = float(self.K[0, 0]), float(self.K[0, 2])
        self._path_max_error = kv / kp * vmax
        if not (math.isfinite(margin) and margin >= 0):
            raise ValueError(f"path nominal: margin must be a number >= 0, got {margin!r}")
        if isinstance(n_sides, bool) or not isinstance(n_sides, int) or n_sides < 6:
            raise ValueError(f"path nominal: n_sides must be an integer >= 6, got {n_sides!r}")
        if isinstance(check_every, bool) or not isinstance(check_every, int) or check_every < 1:
            raise ValueError(
                f"path nominal: check_every must be an integer >= 1, got {check_every!r}"
            )
        self.margin = float(margin)
        self.n_sides = n_sides
        self.switch = 0.5 * self.params.agent_radius if switch is None else float(switch)
        if not (math.isfinite(self.switch) and self.switch > 0):
            raise ValueError(f"path nominal: switch must be a number > 0, got {switch!r}")
        self.check_every = check_every
        self.obstacles: FloatArray = np.zeros((0, 3))
        self.roadmap: Roadmap | None = None
        self._kern = NUMPY_KERNELS
        self._fast_control = False
        self._planned = False
        self._stale: list[int] = []
        #: agent replans after the first plan (diagnostics) and plans that found no path
        self.n_replans = 0
        self.n_unplanned = 0

    def set_obstacles(self, obstacles: FloatArray) -> None:
        """The static map (public); the roadmap is rebuilt only when it changes."""
        obst = np.asarray(obstacles, dtype=float).reshape(-1, 3)
        if np.array_equal(obst, self.obstacles) and (self.roadmap is not None or not len(obst)):
            return
        self.obstacles = obst
        self.roadmap = (Roadmap(obst, self.params, self.margin, self.n_sides, self.edge_cost)
                        if len(obst) else None)
        # with obstacles the speed bound; without, the LQR's own saturation (the paper's: none)
        self.max_error = self._lqr_max_error if self.roadmap is None else self._path_max_error
        # the per-sample loops, compiled when numba is installed (the same bits either way)
        self._kern = kernels() if self.roadmap is not None else NUMPY_KERNELS
        self._fast_control = (self._scalar is not None and self.max_error < np.inf)

    def reset(self, goals: FloatArray) -> None:
        super().reset(goals)
        self._planned = False  # planned at the first call, from the agents' positions
        self._stale = []
        self.n_replans = 0
        self.n_unplanned = 0

    def set_goal(self, i: int, goal: FloatArray) -> None:
        """A new goal for agent i (replanned at the next call)."""
        if self.goals is None:
            raise RuntimeError("PathNominal.reset(goals) must be called before set_goal")
        self.goals[i] = goal
        if self._planned:
            self._stale.append(i)

    def waypoints(self, i: int) -> FloatArray:
        """Agent i's remaining corners and goal, shape (K, 2) (after the first call)."""
        return self._wp[i][self._idx[i]:].copy()

    def _plan(self, i: int, p_i: FloatArray) -> None:
        assert self.roadmap is not None and self.goals is not None
        wp = self.roadmap.plan(p_i, self.goals[i])
        if wp is None:  # no path on the roadmap: straight at the goal (the LQR), recorded
            self.n_unplanned += 1
            wp = self.goals[i][None].copy()
        self._wp[i] = wp
        # the leg lengths: np.linalg.norm(np.diff(wp, axis=0), axis=1), the same ufuncs
        d = wp[1:] - wp[:-1]
        legs = np.sqrt(np.add.reduce(d * d, axis=1))
        rem = np.zeros(len(wp))
        np.cumsum(legs[::-1], out=rem[-2::-1])  # rem[k] = length from corner k to the goal
        self._rem_after[i] = rem
        self._idx[i] = 0
        self._set_target(i, p_i)

    def _set_target(self, i: int, p_i: FloatArray) -> None:
        k, wp = self._idx[i], self._wp[i]
        T = wp[k]
        self._target[i] = T
        if k == len(wp) - 1:  # the last leg: the goal itself (the LQR)
            self._vgoal[i] = T
            self._tangent[i] = 0.0
            self._c[i] = np.inf
            self._leg2[i] = np.inf
            self._direct[i] = True
            return
        self._direct[i] = False
        # |x| of a vector as np.linalg.norm computes it, sqrt(x . x), without its overhead
        to_T = T - p_i
        dist = math.sqrt(to_T.dot(to_T))
        leg = wp[k + 1] - T
        leg_len = math.sqrt(leg.dot(leg))
        n_i = to_T / dist if dist > 1e-9 else leg / leg_len
        self._vgoal[i] = T + self._rem_after[i][k] * n_i  # G_i = T_i + L_i n_i
        t_i = leg / max(leg_len, 1e-12)
        self._tangent[i] = t_i
        self._c[i] = float(T @ t_i) - self.switch  # passed: p_i . t_i > T_i . t_i - switch
        self._leg2[i] = (dist + self.params.agent_radius) ** 2

    def _plan_all(self, p: FloatArray) -> None:
        assert self.goals is not None
        n = len(self.goals)
        self._wp: list[FloatArray] = [self.goals[i][None] for i in range(n)]
        self._rem_after: list[FloatArray] = [np.zeros(1)] * n
        self._idx = [0] * n
        self._target = self.goals.copy()
        self._vgoal = self.goals.copy()
        self._tangent = np.zeros((n, 2))
        self._c = np.full(n, np.inf)
        self._leg2 = np.full(n, np.inf)
        self._direct = np.ones(n, dtype=bool)
        for i in range(n):
            self._plan(i, p[i])
        #: whether any agent has a corner ahead (else the checks are skipped)
        self._turning = not self._direct.all()
        self._planned = True
        self._k = 0

    def __call__(
        self, p: FloatArray, v: FloatArray, a_prev: FloatArray | None = None
    ) -> FloatArray:
        if self.roadmap is None:  # no obstacles: the paper's LQR, the very same expression
            return super().__call__(p, v, a_prev)
        if self.goals is None:
            raise RuntimeError("PathNominal.reset(goals) must be called before use")
        if not self._planned:
            self._plan_all(p)
        while self._stale:
            self.n_replans += 1
            i = self._stale.pop()
            self._plan(i, p[i])
            self._turning = not self._direct.all()
        self._k += 1
        if self._k % self.check_every == 0:
            self._check(p)
        if self._fast_control:  # one compiled loop (path_kernels): the same bits as _control
            kp, kv = self._scalar  # type: ignore[misc]
            return self._kern.saturated_lqr(p, v, self._vgoal, self.max_error, kp, kv)
        return self._control(p - self._vgoal, v)

    def _check(self, p: FloatArray) -> None:
        """Corners passed: next corner; pushed back or blocked: replan (module docstring)."""
        full = self._k % (10 * self.check_every) == 0
        if self._turning:  # one compiled call: the flags and how many agents have one
            passed, off, n_hit = self._kern.corner_check(p, self._tangent, self._c,
                                                         self._target, self._leg2)
        elif not full:
            return
        else:
            passed = off = np.zeros(len(p), dtype=bool)
            n_hit = 0
        if full:  # pushed behind an obstacle (any leg)?
            assert self.roadmap is not None
            blocked = self.roadmap.clear(p, self._target)
            if not blocked.all():
                off = off | ~blocked
                n_hit += 1
        if not n_hit:
            return
        for i in np.flatnonzero(off):
            self.n_replans += 1
            self._plan(int(i), p[i])
        for i in np.flatnonzero(passed & ~off):
            self._idx[i] += 1
            self._set_target(int(i), p[i])
        self._turning = not self._direct.all()

    def _control(self, err: FloatArray, v: FloatArray) -> FloatArray:
        """The LQR's u_0i = -K [e_i; v_i] (:meth:`LQR._control`), its saturation without
        ``np.linalg.norm`` (the same clip: e_i e_max / max(|e_i|, e_max))."""
        if self.max_error < np.inf and self.roadmap is not None:
            e_max = self.max_error
            e2 = np.add.reduce(err * err, axis=1)
            err = err * (e_max / np.sqrt(np.maximum(e2, e_max * e_max)))[:, None]
            if self._scalar is not None:
                kp, kv = self._scalar
                return -kp * err - kv * v
            return -err @ self._kp.T - v @ self._kv.T
        return super()._control(err, v)


def make_nominal(
    spec: str | NominalController, params: ArenaParams | None = None
) -> NominalController:
    """A nominal controller from a spec: ``"lqr"``, ``"lqr:discrete"``, ``"path"`` (the LQR
    along each agent's shortest path around the obstacles, :mod:`cbf_marl.policies.path`),
    ``"lqr:contact_gate=EPS"`` (the LQR through a contact gate, :class:`GatedLQR`), ``"orca"``
    (RVO2's ORCA velocity tracked as an acceleration, :mod:`cbf_marl.policies.orca`; the
    ``orca`` extra), ``"orca:max_speed=2,time_horizon=3"`` (ORCA with settings of
    :class:`~cbf_marl.policies.orca.ORCAConfig`), ``"rl:PATH"`` (an SB3 model zip), or an object.

    An object is returned as is (it must have ``reset(goals)`` and ``__call__(p, v, a_prev)``).
    """
    params = params or ArenaParams()
    known = ", ".join(repr(k) for k in NOMINAL_SPECS)
    if not isinstance(spec, str):
        if not (callable(spec) and hasattr(spec, "reset")):
            raise ValueError(
                f"nominal must be one of {known} or an object with reset(goals) and "
                f"__call__(p, v, a_prev); got {spec!r}"
            )
        return spec
    if spec == "lqr":
        return LQR(params)
    if spec == "lqr:discrete":
        return LQR(params, discrete=True)
    if spec == "path":
        return PathNominal(params)
    if spec.startswith("lqr:contact_gate="):
        return GatedLQR.from_spec(spec[4:], params)
    if spec == "orca" or spec.startswith("orca:"):
        return ORCANominal(params, ORCAConfig.from_spec(spec[5:]))
    if spec.startswith("rl:"):
        path = spec[3:]
        if not path:
            raise ValueError("nominal 'rl:PATH' needs a model path after 'rl:'")

        if read_spec(resolve_model_path(path)).residual_base == "path":  # its base nominal
            return RLNominal(path, params, base=PathNominal(params))
        return RLNominal(path, params)
    raise ValueError(f"nominal must be one of {known}; got {spec!r}")
