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
import math
from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import numpy as np
from numpy.typing import NDArray

from cbf_marl.barriers import (
    NO_OBSTACLES,
    ObstacleTerms,
    PairTerms,
    WallTerms,
    obstacle_terms,
    pair_terms,
    wall_terms,
)
from cbf_marl.neighbors import check_sensing_radius, neighbour_lists, radius_pairs
from cbf_marl.params import ArenaParams
from cbf_marl.policies.bottleneck import BottleneckProtocol
from cbf_marl.policies.deadlock import DeadlockResolution
from cbf_marl.qp import Solution, get_backend, solve_least_infeasible

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]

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
        pairs: a_ij, b_ij for every pair (computed from public positions/velocities); with a
            finite sensing radius only the pairs within it.
        wall: the wall terms of every agent (public too).
        u0_i: the host's own nominal control, shape (2,). Nobody else's.
        obstacles: the obstacle terms of every agent (public), None without obstacles.
        neighbours: with a finite sensing radius, the sorted agents whose centre is within it
            (i included); None with the paper's infinite radius (everyone).
    """

    i: int
    state: PublicState
    pairs: PairTerms
    wall: WallTerms
    u0_i: FloatArray
    obstacles: ObstacleTerms | None = None
    neighbours: IntArray | None = None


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


def least_infeasible(
    H: FloatArray,
    f: FloatArray,
    A: FloatArray,
    lb: FloatArray,
    solver: str,
    hard: NDArray[np.bool_],
    obstacle_rows: NDArray[np.bool_],
    criterion: str = "sum_sq",
) -> tuple[Solution, float]:
    """:func:`cbf_marl.qp.solve_least_infeasible` with static obstacles first: the obstacle rows
    stay exact while the agent rows take the violation; only if the obstacle rows alone cannot
    all hold are they relaxed too. Without obstacles this is exactly the paper's fallback."""
    if obstacle_rows.any():
        sol, viol = solve_least_infeasible(
            H, f, A, lb, solver, hard & ~obstacle_rows, criterion=criterion
        )
        if sol.found:
            return sol, viol
    return solve_least_infeasible(H, f, A, lb, solver, hard, criterion=criterion)


class SafetyFilter(abc.ABC):
    """Maps every agent's nominal control u_0 to safe controls.

    Subclasses set ``display_name`` (table label) and ``decentralized``; ``name`` (the registry
    key) is set by :mod:`cbf_marl.policies.registry`.
    Usage: ``f.reset(n_agents)`` at the start of a trial, then ``f(state, u_nom)`` each sample.

    ``sensing_radius`` (default inf, the paper's): an agent's QP contains only the agents whose
    centre is within that distance of its own (:mod:`cbf_marl.neighbors`).
    """

    name: ClassVar[str] = ""
    display_name: ClassVar[str] = ""
    decentralized: ClassVar[bool] = True
    equation: ClassVar[str] = ""
    #: the ``deadlock_resolution`` option (None: off, the paper's); see policies/deadlock.py
    deadlock: DeadlockResolution | BottleneckProtocol | None = None

    def __init__(
        self,
        params: ArenaParams | None = None,
        solver: str = "daqp",
        sensing_radius: float = math.inf,
    ) -> None:
        self.params = params or ArenaParams()
        get_backend(solver)  # fail early on an unknown solver name
        self.solver = solver
        self.sensing_radius = check_sensing_radius(sensing_radius)
        self.n_agents = 0

    @property
    def local(self) -> bool:
        """Whether the sensing radius is finite (agents see only their neighbourhood)."""
        return not math.isinf(self.sensing_radius)

    def terms(self, state: PublicState) -> tuple[PairTerms, WallTerms]:
        """Constraint terms from public positions/velocities with this filter's r^2.

        With a finite sensing radius only the pairs within it (:func:`radius_pairs`).
        """
        prm = self.params
        pairs = radius_pairs(state.p, self.sensing_radius) if self.local else None
        return (
            pair_terms(state.p, state.v, prm.r_sq, prm.l0, prm.l1, pairs),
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
        if self.deadlock is not None:  # row i: agent i's own u_0i and what it observes
            u_nom = self.deadlock.resolve(state.p, state.v, u_nom, state.obstacles)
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
    #: whether the agents need their neighbour lists (a finite sensing radius; CCS2, PCCA)
    uses_neighbours: ClassVar[bool] = True

    def reset(self, n_agents: int) -> None:
        super().reset(n_agents)
        self.agents: list[LocalAgent] = [self.make_agent(i, n_agents) for i in range(n_agents)]
        if self.sensing is not None:
            self.sensing.reset()

    @abc.abstractmethod
    def make_agent(self, i: int, n_agents: int) -> LocalAgent:
        """A fresh on-board controller for agent i."""

    def certain_nominal(
        self,
        u_nom: FloatArray,
        pairs: PairTerms,
        wall: WallTerms,
        obstacles: ObstacleTerms | None,
    ) -> NDArray[np.bool_] | None:
        """Optional exact shortcut: the agents whose own QP is, for certain, solved by their own
        nominal (every row holds at u_0i by a margin far above round-off), so that ``act``
        would return it with status NOMINAL; they are not asked. Row i may depend on u_nom[i]
        and public data only. Default None: ask every agent."""
        return None

    def __call__(self, state: PublicState, u_nom: FloatArray) -> FilterResult:
        u_nom = self._check(state, u_nom)
        sensing = self.sensing
        res = FilterResult.empty(state.n_agents)
        skip = None
        if sensing is None:
            pairs, wall = self.terms(state)
            obst = self.obstacle_terms(state)
            skip = self.certain_nominal(u_nom, pairs, wall, obst)
            if skip is not None:
                res.u[skip] = u_nom[skip]
        nbrs = None
        if self.local and self.uses_neighbours:
            nbrs = neighbour_lists(state.p, self.sensing_radius)
        for i, agent in enumerate(self.agents):
            if skip is not None and skip[i]:
                continue
            nb = None if nbrs is None else nbrs[i]
            if sensing is not None:  # agent i's own noisy measurement of the others
                view = sensing.view(i, state)
                pairs, wall = self.terms(view)
                obst = self.obstacle_terms(view)
                if self.local and self.uses_neighbours:
                    nb = neighbour_lists(view.p, self.sensing_radius)[i]
                obs = LocalObservation(i, view, pairs, wall, u_nom[i].copy(), obst, nb)
            else:  # u_0i only
                obs = LocalObservation(i, state, pairs, wall, u_nom[i].copy(), obst, nb)
            u_i, st, inf, viol, slack = agent.act(obs)
            res.u[i] = u_i
            res.status[i] = st
            res.infeasible[i] = inf
            res.violation[i] = viol
            res.wall_slack[i] = slack
        return res
