"""Safety filters: (public state, nominal controls) -> safe controls + diagnostics.

Information structure is built in. A :class:`DecentralizedFilter` never hands an agent anything
but a :class:`LocalObservation`: the public state (everyone's positions, velocities and last
applied accelerations) plus *its own* nominal control. Its per-agent :class:`LocalAgent` objects
keep their own memory. No code path gives agent i another agent's nominal control u_0j.

Every filter enforces the agent-to-agent constraints F_ij >= 0 (eq. h_constr) as hard rows and
the arena wall as a soft row with slack s_i penalised by rho s_i^2 (see :mod:`cbf_marl.barriers`).

Static obstacles (issue 13) are public: they come with the :class:`PublicState`
(``obstacles``, an (M, 3) array of [x, y, radius], empty by default, and then every filter is
exactly the paper's). Each filter adds the hard rows F_ik = a_ik + b_ik u_i >= 0 on every agent's
own control (the obstacle takes no responsibility: DR uses the full a_ik); CCS2 and PCCA hosts
put them on their copies' controls too, with the same offsets as the wall rows.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple

import numpy as np
from numpy.typing import NDArray

from cbf_marl.barriers import (
    NO_OBSTACLES,
    ObstacleTerms,
    PairTerms,
    WallTerms,
    difference_matrix,
    obstacle_terms,
    pair_index,
    pair_terms,
    wall_terms,
)
from cbf_marl.params import ArenaParams
from cbf_marl.policies.deadlock import DeadlockResolution
from cbf_marl.qp import Solution, get_backend, solve_least_infeasible

FloatArray = NDArray[np.float64]

#: per-agent status codes in :class:`FilterResult`
NOMINAL = 0  #: no constraint active at the unconstrained optimum: no QP needed, exact
QP = 1  #: QP solved to optimality
LEAST_INFEASIBLE = 2  #: QP infeasible (or the solver failed): least-infeasible point applied
BRAKE = 3  #: the solver failed twice: proportional braking u_i = -lambda1 v_i (paper Remark 1)
STATUS_NAMES = {NOMINAL: "nominal", QP: "qp", LEAST_INFEASIBLE: "least_infeasible", BRAKE: "brake"}


class PublicState(NamedTuple):
    """What every agent observes at a sample.

    Attributes:
        p: positions, shape (n_agents, 2).
        v: velocities, shape (n_agents, 2).
        a_prev: accelerations every agent applied at the previous sample, shape (n_agents, 2)
            (zeros at the first sample). PCCA measures these (paper Sec. V, last paragraph).
        step: sample index k (0 at reset).
        obstacles: static circular obstacles, shape (M, 3) rows [x, y, radius] (none: (0, 3)).
    """

    p: FloatArray
    v: FloatArray
    a_prev: FloatArray
    step: int = 0
    obstacles: FloatArray = NO_OBSTACLES

    @property
    def n_agents(self) -> int:
        return int(self.p.shape[0])


class LocalObservation(NamedTuple):
    """All a decentralized agent i may use: public information and its own nominal control.

    Attributes:
        i: the host agent's index.
        state: the public state.
        pairs: a_ij, b_ij for every pair (computed from public positions/velocities).
        wall: the wall terms of every agent (public too).
        u0_i: the host's own nominal control, shape (2,). Nobody else's.
        obstacles: the obstacle terms of every agent (public), None without obstacles.
    """

    i: int
    state: PublicState
    pairs: PairTerms
    wall: WallTerms
    u0_i: FloatArray
    obstacles: ObstacleTerms | None = None


@dataclass
class FilterResult:
    """Output of a filter at one sample.

    Attributes:
        u: applied controls, shape (n_agents, 2).
        status: per-agent status code (NOMINAL, QP, LEAST_INFEASIBLE, BRAKE), shape (n_agents,).
        infeasible: per-agent flag, the agent's QP was infeasible at this sample, (n_agents,).
        violation: largest constraint violation of the applied least-infeasible point (0 when
            feasible), shape (n_agents,).
        wall_slack: the agent's own wall slack s_i, shape (n_agents,).
    """

    u: FloatArray
    status: NDArray[np.int8]
    infeasible: NDArray[np.bool_]
    violation: FloatArray
    wall_slack: FloatArray

    @classmethod
    def empty(cls, n: int) -> FilterResult:
        return cls(
            np.zeros((n, 2)), np.zeros(n, np.int8), np.zeros(n, bool), np.zeros(n), np.zeros(n)
        )

    def info(self, i: int) -> dict[str, Any]:
        """Diagnostics of agent i as a plain dict (for PettingZoo infos)."""
        return {
            "status": STATUS_NAMES[int(self.status[i])],
            "infeasible": bool(self.infeasible[i]),
            "violation": float(self.violation[i]),
            "wall_slack": float(self.wall_slack[i]),
        }


def least_infeasible(
    H: FloatArray,
    f: FloatArray,
    A: FloatArray,
    lb: FloatArray,
    solver: str,
    hard: NDArray[np.bool_],
    obstacle_rows: NDArray[np.bool_],
) -> tuple[Solution, float]:
    """:func:`cbf_marl.qp.solve_least_infeasible` with static obstacles first: the obstacle rows
    stay exact while the agent rows take the violation; only if the obstacle rows alone cannot
    all hold are they relaxed too. Without obstacles this is exactly the paper's fallback."""
    if obstacle_rows.any():
        sol, viol = solve_least_infeasible(H, f, A, lb, solver, hard & ~obstacle_rows)
        if sol.found:
            return sol, viol
    return solve_least_infeasible(H, f, A, lb, solver, hard)


class SafetyFilter(abc.ABC):
    """Maps every agent's nominal control u_0 to safe controls.

    Subclasses set ``name`` (registry key), ``display_name`` (table label) and ``decentralized``.
    Usage: ``f.reset(n_agents)`` at the start of a trial, then ``f(state, u_nom)`` each sample.
    """

    name: ClassVar[str] = ""
    display_name: ClassVar[str] = ""
    decentralized: ClassVar[bool] = True
    equation: ClassVar[str] = ""
    #: the ``deadlock_resolution`` option (None: off, the paper's); see policies/deadlock.py
    deadlock: DeadlockResolution | None = None

    def __init__(self, params: ArenaParams | None = None, solver: str = "daqp") -> None:
        self.params = params or ArenaParams()
        get_backend(solver)  # fail early on an unknown solver name
        self.solver = solver
        self.n_agents = 0

    def terms(self, state: PublicState) -> tuple[PairTerms, WallTerms]:
        """Constraint terms from public positions/velocities with this filter's r^2."""
        prm = self.params
        return (
            pair_terms(state.p, state.v, prm.r_sq, prm.l0, prm.l1),
            wall_terms(state.p, state.v, prm.wall_radius, prm.l0, prm.l1),
        )

    def obstacle_terms(self, state: PublicState) -> ObstacleTerms | None:
        """a_ik, b_ik of the static obstacles (None when there are none): radius r0 + rho_k."""
        if len(state.obstacles) == 0:
            return None
        prm = self.params
        return obstacle_terms(state.p, state.v, state.obstacles, prm.agent_radius, prm.l0, prm.l1)

    def reset(self, n_agents: int) -> None:
        if n_agents < 1:
            raise ValueError(f"n_agents must be >= 1, got {n_agents!r}")
        self.n_agents = n_agents
        if self.deadlock is not None:
            self.deadlock.reset(n_agents)

    @abc.abstractmethod
    def __call__(self, state: PublicState, u_nom: FloatArray) -> FilterResult:
        """Safe controls for every agent; u_nom has shape (n_agents, 2)."""

    def _check(self, state: PublicState, u_nom: FloatArray) -> FloatArray:
        n = state.n_agents
        if n != self.n_agents:
            raise ValueError(
                f"{self.name}: reset({n}) must be called before filtering {n} agents "
                f"(reset for {self.n_agents})"
            )
        u_nom = np.asarray(u_nom, dtype=float)
        if u_nom.shape != (n, 2):
            raise ValueError(f"u_nom must have shape ({n}, 2), got {u_nom.shape}")
        if not np.all(np.isfinite(u_nom)):
            raise ValueError("u_nom must be finite (no NaN or inf)")
        if self.deadlock is not None:  # row i from agent i's own v_i and u_0i only
            u_nom = self.deadlock(state.v, u_nom)
        return u_nom


class LocalAgent(abc.ABC):
    """The on-board controller of one agent of a decentralized policy."""

    def __init__(self, i: int, n_agents: int, params: ArenaParams, solver: str) -> None:
        self.i = i
        self.n_agents = n_agents
        self.params = params
        self.solver = solver

    @abc.abstractmethod
    def act(self, obs: LocalObservation) -> tuple[FloatArray, int, bool, float, float]:
        """(u_i (2,), status, infeasible, violation, wall_slack) from the agent's own view."""


class Sensing:
    """Measurement noise on what each agent sees of the others (not in the paper).

    At every sample, observer i sees p_j + n_p and v_j + n_v for every j != i, with independent
    zero-mean Gaussian noise of standard deviations ``pos_std``, ``vel_std`` per observer and
    sample; its own state exactly; the others' applied accelerations exactly (PCCA may instead
    estimate them from the noisy velocities: ``accel_source="velocity_diff"``). Seeded: the
    same trial gives the same noise.
    """

    def __init__(self, pos_std: float = 0.0, vel_std: float = 0.0, seed: int = 0) -> None:
        for name, val in (("pos_noise", pos_std), ("vel_noise", vel_std)):
            if not (isinstance(val, (int, float)) and np.isfinite(val) and val >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {val!r}")
        self.pos_std, self.vel_std, self.seed = float(pos_std), float(vel_std), int(seed)
        self.reset()

    def reset(self) -> None:
        self.rng = np.random.default_rng(self.seed)

    def view(self, i: int, state: PublicState) -> PublicState:
        n = state.n_agents
        noise = self.rng.normal(size=(2, n, 2))
        noise[:, i] = 0.0  # an agent knows its own state
        return state._replace(
            p=state.p + self.pos_std * noise[0], v=state.v + self.vel_std * noise[1]
        )


class DecentralizedFilter(SafetyFilter):
    """A decentralized policy: one :class:`LocalAgent` per agent, each fed only its own view.

    Subclasses implement :meth:`make_agent`; ``__call__`` is the only place that touches the
    full nominal array, and it hands agent i nothing but ``u_nom[i]``.
    """

    decentralized = True
    #: measurement noise model of the agents' views of the others (None: exact, the paper's)
    sensing: Sensing | None = None

    def reset(self, n_agents: int) -> None:
        super().reset(n_agents)
        self._shared_layout: JointLayout | None = None
        self.agents: list[LocalAgent] = [self.make_agent(i, n_agents) for i in range(n_agents)]
        if self.sensing is not None:
            self.sensing.reset()

    @abc.abstractmethod
    def make_agent(self, i: int, n_agents: int) -> LocalAgent:
        """A fresh on-board controller for agent i."""

    def layout(self, i: int, n_agents: int) -> JointLayout:
        """Joint-QP layout for agent i's copy of everyone's controls (CCS2, PCCA).

        With ``others_wall`` (default) the copy carries every agent's wall row and all agents
        share one layout (its matrix depends on public data only); otherwise only i's own.
        """
        if not getattr(self, "others_wall", True):
            return JointLayout(n_agents, np.array([i]), self.params.wall_weight)
        shared = getattr(self, "_shared_layout", None)
        if shared is None or shared.n != n_agents:
            shared = JointLayout(n_agents, np.arange(n_agents), self.params.wall_weight)
            self._shared_layout = shared
        return shared

    def __call__(self, state: PublicState, u_nom: FloatArray) -> FilterResult:
        u_nom = self._check(state, u_nom)
        sensing = self.sensing
        if sensing is None:
            pairs, wall = self.terms(state)
            obst = self.obstacle_terms(state)
        res = FilterResult.empty(state.n_agents)
        for i, agent in enumerate(self.agents):
            if sensing is not None:  # agent i's own noisy measurement of the others
                view = sensing.view(i, state)
                pairs, wall = self.terms(view)
                obst = self.obstacle_terms(view)
                obs = LocalObservation(i, view, pairs, wall, u_nom[i].copy(), obst)
            else:  # u_0i only
                obs = LocalObservation(i, state, pairs, wall, u_nom[i].copy(), obst)
            u_i, st, inf, viol, slack = agent.act(obs)
            res.u[i] = u_i
            res.status[i] = st
            res.infeasible[i] = inf
            res.violation[i] = viol
            res.wall_slack[i] = slack
        return res


class JointLayout:
    """Pre-built arrays of a joint QP over n agents' controls z (2n) plus W wall slacks s.

    The constraint matrix depends only on public information (positions, velocities), so the
    agents of a decentralized policy may share one layout: :meth:`fill` rebuilds ``A`` only when
    it is handed a new :class:`PairTerms` object (once per sample). Row order: the P pair rows
    (i < j), then the W wall rows, then (with M static obstacles) the n M hard obstacle rows
    b_jk z_j >= -a_jk, agent-major (row P + W + j M + k).
    """

    def __init__(self, n: int, wall_agents: NDArray[np.intp], rho: float) -> None:
        wa = np.asarray(wall_agents, dtype=np.intp)
        self.iu, self.ju = pair_index(n)
        W = wa.size
        self.n, self.wall_agents, self.W = n, wa, W
        self.D = difference_matrix(n)  # (P, n)
        self.P = self.D.shape[0]
        self.nz = 2 * n + W
        self.H = np.diag(np.concatenate([np.ones(2 * n), np.full(W, float(rho))]))
        self.Sw = np.eye(n)[wa]  # (W, n) selects the wall agents
        self._filled_for: object = None
        self._obstacles_for: object = None
        self._allocate(0)

    def _allocate(self, M: int) -> None:
        """(Re)build the row arrays for M obstacles per agent (obstacles are fixed per trial)."""
        n, P, W, wa = self.n, self.P, self.W, self.wall_agents
        self.M = M
        rows = P + W + n * M
        self.A = np.zeros((rows, self.nz))
        if W:
            self.A[P + np.arange(W), 2 * n + np.arange(W)] = 1.0
        self.hard = np.ones(rows, dtype=bool)
        self.hard[P : P + W] = False
        self.obstacle_mask = np.zeros(rows, dtype=bool)
        self.obstacle_mask[P + W :] = True
        self.Au = self.A[:, : 2 * n]  # the rows' control columns (a view)
        self.neg_a = np.zeros(rows)
        # per row, the columns it touches: both agents' (pair), the agent's and its slack
        # (wall), the agent's (obstacle); used by the constraint generation of large problems
        slack_cols = 2 * n + np.arange(W)
        oj = np.repeat(np.arange(n), M)  # agent of each obstacle row
        self._obstacle_rows = P + W + np.arange(n * M)
        self._obstacle_agent = oj
        self.row_cols = np.concatenate(
            [
                np.stack([2 * self.iu, 2 * self.iu + 1, 2 * self.ju, 2 * self.ju + 1], axis=1),
                np.stack([2 * wa, 2 * wa + 1, slack_cols, slack_cols], axis=1),
                np.stack([2 * oj, 2 * oj + 1, 2 * oj, 2 * oj + 1], axis=1),
            ]
        )
        self._filled_for = None

    def fill(
        self, pairs: PairTerms, wall: WallTerms, obstacles: ObstacleTerms | None = None
    ) -> None:
        if self._filled_for is pairs and self._obstacles_for is obstacles:
            return
        n, P = self.n, self.P
        M = 0 if obstacles is None else obstacles.a.shape[1]
        if M != self.M:
            self._allocate(M)
        parts = [-pairs.a, -wall.a[self.wall_agents]]
        if M:  # obstacle row (j, k): b_jk on agent j's columns
            assert obstacles is not None
            parts.append(-obstacles.a.ravel())
            b = obstacles.b.reshape(n * M, 2)
            self.A[self._obstacle_rows, 2 * self._obstacle_agent] = b[:, 0]
            self.A[self._obstacle_rows, 2 * self._obstacle_agent + 1] = b[:, 1]
        self.neg_a = np.concatenate(parts)
        # pair row k: +b_k on agent iu[k]'s columns, -b_k on ju[k]'s (eq. h_constr)
        self.A[:P, : 2 * n] = (self.D[:, :, None] * pairs.b[:, None, :]).reshape(P, 2 * n)
        if self.W:
            self.A[P : P + self.W, : 2 * n] = (self.Sw[:, :, None] * wall.b[None, :, :]).reshape(
                self.W, 2 * n
            )
        self._filled_for = pairs
        self._obstacles_for = obstacles


class JointQP:
    """The QP that decides every agent's control at once (Centralized, CCS2, PCCA).

        min  sum_j |z_j - zref_j|^2 + rho sum_w s_w^2
        s.t. a_jk + b_jk ((z_j + c_j) - (z_k + c_k)) >= 0          for all pairs j < k
             a_w,j + b_w,j (z_j + cw_j) + s_j >= 0                 for j in wall_agents
             a_jk + b_jk (z_j + cw_j) >= 0                         for every agent j, obstacle k

    The three policies differ only in zref (cost centre) and the offsets c, cw (see each).
    When zref (with s = 0) satisfies every row it is the solution and no QP is solved.

    Large problems (more than ``WORKING_SET_MIN_ROWS`` rows, e.g. N = 50: 1275 rows) are solved
    by constraint generation, which is exact: solve with the rows violated at zref, add every
    row the answer violates, repeat. An answer of the reduced QP that satisfies all rows is the
    optimum of the full QP (its feasible set is a superset). Most pairs are far apart, so one
    or two small QPs replace one with 1275 rows.
    """

    WORKING_SET_MIN_ROWS: ClassVar[int] = 64
    _ROW_TOL: ClassVar[float] = 1e-9

    def __init__(self, layout: JointLayout, solver: str) -> None:
        self.L = layout
        self.solver = solver
        self.backend = get_backend(solver)
        self.f = np.zeros(layout.nz)

    def solve(
        self,
        pairs: PairTerms,
        wall: WallTerms,
        zref: FloatArray,
        c: FloatArray,
        cw: FloatArray,
        obstacles: ObstacleTerms | None = None,
    ) -> tuple[FloatArray, FloatArray, int, bool, float]:
        """Returns (z (n,2), slack (n,) per agent, status, infeasible, violation).

        Wall and obstacle rows act on z + cw; ``obstacles`` None: no obstacle rows.

        With status BRAKE (the solver failed twice) z is meaningless: the caller brakes.
        """
        L = self.L
        n, P, wa = L.n, L.P, L.wall_agents
        L.fill(pairs, wall, obstacles)  # once per sample for all hosts sharing the layout
        Au = L.Au
        zr = zref.ravel()
        slack = np.zeros(n)
        # row values at the unconstrained optimum z = zref, s = 0 (pair rows use the offsets c,
        # wall and obstacle rows cw): F = a + b.(zref + offset) = Au (zref + c) - neg_a
        r0 = Au @ (zr + c.ravel()) - L.neg_a
        if cw is not c and r0.size > P:
            r0[P:] += Au[P:] @ (cw - c).ravel()
        if r0.min() >= 0.0:  # every row holds there: it is the solution, no QP needed
            return zref.copy(), slack, NOMINAL, False, 0.0
        # lb = -a - (rows' b) . offsets, so that the rows read Au z (+ s) >= lb
        lb = Au @ zr - r0
        f = self.f
        f[: 2 * n] = -zr
        if lb.size > self.WORKING_SET_MIN_ROWS:
            sol = self._solve_working_set(f, lb, r0)
        else:
            sol = self.backend(L.H, f, L.A, lb)
        z = sol.solution
        if z is not None:
            slack[wa] = np.maximum(z[2 * n :], 0.0)
            return z[: 2 * n].reshape(n, 2), slack, QP, False, 0.0

        sol2, viol = least_infeasible(L.H, f, L.A, lb, self.solver, L.hard, L.obstacle_mask)
        # stage 1 may find the rows satisfiable after all (a solver's false alarm)
        infeasible = viol > 1e-6
        z = sol2.solution
        if z is not None:
            slack[wa] = np.maximum(z[2 * n :], 0.0)
            return z[: 2 * n].reshape(n, 2), slack, LEAST_INFEASIBLE, infeasible, viol
        return np.zeros((n, 2)), slack, BRAKE, True, float("inf")

    def _solve_working_set(self, f: FloatArray, lb: FloatArray, r0: FloatArray):  # noqa: ANN202
        """Exact constraint generation (class docstring); falls back to the full QP.

        The reduced QP keeps only the variables its rows touch: an agent in no working row has
        its unconstrained optimum z_j = zref_j (H is diagonal), a wall slack with no row is 0.
        """

        L = self.L
        A, Hd = L.A, np.diag(L.H)
        n2 = 2 * L.n
        x_full = np.zeros(A.shape[1])
        x_full[:n2] = -f[:n2]  # zref; slacks 0
        tol = self._ROW_TOL * (1.0 + np.abs(lb))
        work = r0 < 0.0
        for _ in range(20):
            rows = np.flatnonzero(work)
            cols = np.unique(L.row_cols[rows])
            sub = self.backend(np.diag(Hd[cols]), f[cols], A[np.ix_(rows, cols)], lb[rows])
            xs = sub.solution
            if xs is None:
                break  # infeasible (or failed) on a subset: decide on the full problem
            x = x_full.copy()
            x[cols] = xs
            viol = (A @ x - lb) < -tol
            if not viol.any():
                return Solution(x, "optimal", sub.iterations)
            work |= viol
        return self.backend(L.H, f, A, lb)
