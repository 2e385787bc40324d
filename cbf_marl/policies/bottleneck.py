"""Taking turns at a bottleneck: the deadlock resolution of ``deadlock_resolution=True`` (issue 21).

A CBF filter keeps two agents that meet head-on in a door apart, and then both stand there: the
filter has no notion of one of them backing off (docs/scenes.md). This protocol adds a public
right of way at every bottleneck of the static map, and the agent without it backs off to a
waiting point until the bottleneck is clear. It is a traffic rule in the sense of Kato,
Nishiyama & Takeno ("Coordinating mobile robots by applying traffic rules", IROS 1992: rules
every robot applies to what it observes of the others, so that no negotiation is needed) with a
nearest-first right of way, the mutual exclusion of one lane that the "first come, first served"
policy of Dresner & Stone grants at an intersection ("A multiagent approach to autonomous
intersection management", JAIR 31, 2008): whoever is nearer the bottleneck goes first. The stall
rotation of :mod:`cbf_marl.policies.deadlock` (Grover, Liu & Sycara, WAFR 2020) stays on for the
agents that do not yield (open-space stand-offs, e.g. the antipodal circle, and two agents
stopped face to face in a gap).

Bottlenecks (:func:`bottlenecks`), from the map only: every pair of obstacles, and every
obstacle and the arena's wall, whose free gap between the surfaces is wider than one agent
(2 r0) and narrower than two side by side (4 r0), and is a *cut*: the two sides are already
joined by a barrier no agent passes (obstacles and the wall whose gaps are <= 2 r0,
:func:`scipy.sparse.csgraph.connected_components`), so closing the gap would split the arena
and there is no way around (a door in a wall; not the gap between two free-standing obstacles).
Each has its centre m_b, unit normal n_b (the passage direction) and half width w_b. A gap
whose centre lies inside another obstacle's r0-inflated disc is no passage.

At every sample, for every bottleneck b and agent i (with s_i = sign((p_i - m_b) . n_b) its side
and d_i = |p_i - m_b|):

* i *wants through* b when d_i < ``approach``, its own nominal points through the gap (the
  ray p_i + tau u_0i, tau > 0, crosses the gap's line within w_b of m_b) and its own goal is on
  the other side of that line (when the goals are known: ``set_goals``, which ``run_trial``
  calls; row i uses goal i only);
* i *claims* b when it moves (|v_i| > ``claim_speed``) in the gap's zone (d_i < w_b + r0; an
  agent parked there, e.g. at its goal, claims nothing), or it is within ``approach``,
  moves towards m_b at more than ``claim_speed`` (v_i . (m_b - p_i) / d_i) and its velocity's
  ray crosses the gap's line within w_b + r0; observable by every agent (a neighbour's position
  and velocity);
* j *has the right of way* over i when j is in the zone and i is not, or both or neither are
  and j is nearer m_b (d_j < d_i; equal distances: the lower index);
* i *yields* when it wants through b and an agent j claims b, has the right of way over i and
  is on the other side (s_j != s_i) or in the zone and not on its way out to the other side
  (v_j . n_b s_i > -``claim_speed``: agents going the same way follow each other through).
  A yielding agent's nominal is replaced by the LQR's towards its waiting point, fixed when it
  starts to yield: where it is, but at least ``wait_depth`` from the gap's centre (backed off
  along p_i - m_b) on its own side and ``wait_side`` to the side of the passage (along the gap,
  on the side of i, so the agents coming out of the gap pass it), for at least ``hold_time``;
  it is released when no such j is left. The switch is blended over ``ramp_time``: the filter
  is handed (1 - beta_i) u_0i + beta_i u_wait,i, beta_i ramping between 0 and 1 (PCCA predicts
  the others from their last accelerations; a jump of a neighbour's nominal costs it safety
  margin).

Every rule is the same function of public data (the map, positions, velocities, indices) and of
agent i's own nominal, so all agents agree on who goes first and the protocol is legal for the
decentralized policies. Row i of the output depends only on agent i's own nominal and on what it
observes. When no agent yields (nothing blocked) and no agent stalls, the nominal is returned
unchanged (the same array object): the filter is exactly the one without the protocol.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse
from numpy.typing import ArrayLike, NDArray
from scipy.sparse.csgraph import connected_components

from cbf_marl.params import ArenaParams
from cbf_marl.policies.deadlock import DeadlockResolution, deadlock_enabled
from cbf_marl.policies.giveway import GiveWay
from cbf_marl.policies.nominal import lqr_gain

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Bottlenecks:
    """The bottlenecks of a map: centres m (B, 2), passage normals n (B, 2), half widths w (B,)."""

    m: FloatArray
    n: FloatArray
    w: FloatArray

    def __len__(self) -> int:
        return len(self.w)


def bottlenecks(
    obstacles: FloatArray, params: ArenaParams, cuts_only: bool = True
) -> Bottlenecks:
    """The gaps of free width in (2 r0, 4 r0) between two obstacles or an obstacle and the
    arena's wall that are the only way between two parts of the arena (module docstring)."""
    obst = np.asarray(obstacles, dtype=float).reshape(-1, 3)
    r0, R0 = params.agent_radius, params.arena_radius
    M = len(obst)
    if M == 0:
        return Bottlenecks(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))
    c, rho = obst[:, :2], obst[:, 2]
    dc = np.linalg.norm(c[:, None, :] - c[None, :, :], axis=2)
    gap = dc - rho[:, None] - rho[None, :]  # free width between the surfaces
    dist0 = np.linalg.norm(c, axis=1)
    wall_gap = R0 - dist0 - rho
    # the obstacles and the wall (node M) that no agent can pass between are one barrier
    closed = np.zeros((M + 1, M + 1), dtype=bool)
    closed[:M, :M] = gap <= 2.0 * r0
    closed[:M, M] = closed[M, :M] = wall_gap <= 2.0 * r0
    _, label = connected_components(scipy.sparse.csr_matrix(closed), directed=False)
    ms, ns, ws = [], [], []

    def add(a: FloatArray, b: FloatArray) -> None:  # the two surface points of the gap
        width = float(np.linalg.norm(b - a))
        m = 0.5 * (a + b)
        if np.any(np.linalg.norm(c - m, axis=1) < rho + r0):
            return
        u = (b - a) / width
        ms.append(m)
        ns.append(np.array([-u[1], u[0]]))
        ws.append(0.5 * width)

    single = (2.0 * r0 < gap) & (gap < 4.0 * r0)
    for k, j in zip(*np.nonzero(np.triu(single, 1)), strict=True):
        if label[k] == label[j] or not cuts_only:  # closing the gap would cut the arena
            u = (c[j] - c[k]) / dc[k, j]
            add(c[k] + rho[k] * u, c[j] - rho[j] * u)
    for k in np.flatnonzero((2.0 * r0 < wall_gap) & (wall_gap < 4.0 * r0) & (dist0 > 1e-9)):
        if label[k] == label[M] or not cuts_only:
            u = c[k] / dist0[k]
            add(c[k] + rho[k] * u, R0 * u)
    if not ms:
        return Bottlenecks(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))
    return Bottlenecks(np.array(ms), np.array(ns), np.array(ws))


@dataclass
class BottleneckProtocol:
    """Turn taking at the map's bottlenecks plus the right-hand stall rotation elsewhere
    (module docstring). ``deadlock_resolution=True``.

    Attributes:
        params: arena (r0, R0, dt) and the LQR gain of the waiting nominal.
        approach: radius around a gap's centre within which agents take turns.
        wait_depth, wait_side: the waiting point's distance from the gap along the passage and
            to its side.
        claim_speed: speed towards the gap above which an agent claims it.
        hold_time: seconds an agent yields at least once it yields.
        ramp_time: seconds over which the waiting nominal is blended in and out.
        right_hand: the stall rotation for agents away from every gap (None: off).
        give_way: the crowd-gridlock rule for agents not yielding at a gap, on maps with
            obstacles (:mod:`cbf_marl.policies.giveway`; None: off, the default, also under
            ``deadlock_resolution=True``; ``{"rule": "turns", "give_way": True}`` turns it on).
    """

    params: ArenaParams
    approach: float | None = None
    wait_depth: float | None = None
    wait_side: float | None = None
    claim_speed: float = 0.2
    hold_time: float = 0.5
    ramp_time: float = 0.5
    cuts_only: bool = True
    right_hand: DeadlockResolution | None = field(default=None)
    give_way: GiveWay | None = field(default=None)

    def __post_init__(self) -> None:
        r0 = self.params.agent_radius
        self.approach = 5.0 * r0 if self.approach is None else float(self.approach)
        self.wait_depth = 3.0 * r0 if self.wait_depth is None else float(self.wait_depth)
        self.wait_side = 2.25 * r0 if self.wait_side is None else float(self.wait_side)
        self._approach, self._depth, self._side = self.approach, self.wait_depth, self.wait_side
        for name in ("approach", "wait_depth", "claim_speed", "hold_time", "ramp_time"):
            val = getattr(self, name)
            if not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0):
                raise ValueError(f"deadlock_resolution: {name} must be a number > 0, got {val!r}")
        if not (math.isfinite(self._side) and self._side >= 0):
            raise ValueError(
                f"deadlock_resolution: wait_side must be a number >= 0, got {self._side!r}"
            )
        K = lqr_gain(self.params.lqr_q, self.params.lqr_r)
        self._kp, self._kv = float(K[0, 0]), float(K[0, 2])
        self._n_hold = max(1, round(self.hold_time / self.params.dt))
        self._n_ramp = max(1, round(self.ramp_time / self.params.dt))
        self._obstacles: FloatArray | None = None
        self.goals: FloatArray | None = None
        self.gaps = Bottlenecks(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))
        self.reset(0)

    @property
    def dt(self) -> float:
        return self.params.dt

    def reset(self, n_agents: int, enabled: ArrayLike | None = None) -> None:
        """Fresh counters for a trial; ``enabled``: the agents that have a filter (default all)."""
        self.enabled = np.ones(n_agents, bool) if enabled is None else np.asarray(enabled, bool)
        self.yield_for = np.zeros(n_agents, dtype=np.int64)
        self.wait_point = np.zeros((n_agents, 2))
        self.beta = np.zeros(n_agents)
        self.ramp = np.zeros(n_agents, dtype=np.int64)
        #: agent-samples the protocol or the rotation changed the nominal (diagnostics)
        self.n_active = 0
        #: agent-samples an agent yielded at a bottleneck (diagnostics)
        self.n_yield = 0
        if self.right_hand is not None:
            self.right_hand.reset(n_agents, enabled)
        if self.give_way is not None:
            self.give_way.reset(n_agents, enabled)

    def set_goals(self, goals: FloatArray | None) -> None:
        """Every agent's own goal (row i is used by agent i only); None: not known."""
        self.goals = None if goals is None else np.array(goals, dtype=float)
        if self.give_way is not None:
            self.give_way.set_goals(goals)

    def _map(self, obstacles: FloatArray) -> None:
        if self._obstacles is None or not np.array_equal(obstacles, self._obstacles):
            self._obstacles = np.array(obstacles, dtype=float).reshape(-1, 3)
            self.gaps = bottlenecks(self._obstacles, self.params, self.cuts_only)

    def resolve(self, p: FloatArray, v: FloatArray, u_nom: FloatArray,
                obstacles: FloatArray) -> FloatArray:
        """The nominal each agent hands its filter; p, v, u_nom of shape (n_agents, 2)."""
        self._map(obstacles)
        waiting = np.zeros(len(p), dtype=bool)
        out = u_nom
        if len(self.gaps):
            out, waiting = self._turns(p, v, u_nom)
        if self.give_way is not None and len(obstacles):  # stuck against a blocker: give way
            given, giving = self.give_way(p, v, out, obstacles, exclude=waiting)
            if given is not out:
                self.n_active += int(np.count_nonzero(np.any(given != out, axis=1)))
                out = given
            waiting = waiting | giving
        if self.right_hand is not None:  # for the agents that do not yield
            rh = self.right_hand.enabled
            self.right_hand.enabled = rh & ~waiting
            rotated = self.right_hand(v, out)
            self.right_hand.enabled = rh
            if rotated is not out:
                self.n_active += int(np.count_nonzero(np.any(rotated != out, axis=1)))
                out = rotated
        return out

    def _turns(self, p: FloatArray, v: FloatArray, u_nom: FloatArray
               ) -> tuple[FloatArray, NDArray[np.bool_]]:
        g = self.gaps
        r0 = self.params.agent_radius
        rel = p[:, None, :] - g.m[None, :, :]  # p_i - m_b, (N, B, 2)
        d = np.sqrt(np.add.reduce(rel * rel, axis=2))  # (N, B)
        axial = np.einsum("nbk,bk->nb", rel, g.n)
        side = np.where(axial >= 0.0, 1.0, -1.0)
        inside = d < g.w[None, :] + r0
        close = d < self._approach
        none = np.zeros(len(p), dtype=bool)
        if not (close.any() or self.beta.any()):
            return u_nom, none
        t_b = np.column_stack([g.n[:, 1], -g.n[:, 0]])  # along the gap
        lat = np.einsum("nbk,bk->nb", rel, t_b)
        dsafe = np.maximum(d, 1e-9)

        def through(x: FloatArray, width: FloatArray) -> NDArray[np.bool_]:
            """The ray p_i + tau x_i (tau > 0) crosses the gap's line within +-width."""
            xn = np.einsum("nk,bk->nb", x, g.n)
            xt = np.einsum("nk,bk->nb", x, t_b)
            ahead = xn * axial < 0.0
            with np.errstate(divide="ignore", invalid="ignore"):
                cross = lat - axial * xt / xn
            return ahead & (np.abs(cross) < width[None, :])

        wants = close & through(u_nom, g.w)
        if self.goals is not None and len(self.goals) == len(p):  # its goal is beyond the gap
            goal_side = np.einsum("nbk,bk->nb", self.goals[:, None, :] - g.m[None], g.n)
            wants &= goal_side * axial < 0.0
        speed_in = -np.einsum("nbk,nk->nb", rel, v) / dsafe
        moving = (np.add.reduce(v * v, axis=1) > self.claim_speed**2)[:, None]
        claims = (inside & moving) | (close & (speed_in > self.claim_speed)
                                      & through(v, g.w + r0))
        claims &= self.enabled[:, None]
        # j over i (j, i, b): in the zone first, then nearer, then the lower index
        n = len(p)
        ins_j, ins_i = inside[:, None, :], inside[None, :, :]
        d_j, d_i = d[:, None, :], d[None, :, :]
        idx = np.arange(n)
        lower = (idx[:, None] < idx[None, :])[:, :, None]
        prior = (ins_j & ~ins_i) | ((ins_j == ins_i) & ((d_j < d_i) | ((d_j == d_i) & lower)))
        # j on the other side, or in the zone and not on its way out to the other side
        vn = np.einsum("nk,bk->nb", v, g.n)  # v_j . n_b
        not_leaving = vn[:, None, :] * side[None, :, :] > -self.claim_speed
        other = (side[:, None, :] != side[None, :, :]) | (ins_j & not_leaving)
        blocking = claims[:, None, :] & prior & other  # (j, i, b)
        blocking[idx, idx, :] = False
        yield_b = wants & np.any(blocking, axis=0) & self.enabled[:, None]  # (i, b)
        now = np.any(yield_b, axis=1)
        for i in np.flatnonzero(now & (self.yield_for == 0)):  # a new wait: its point, once
            b = int(np.argmin(np.where(yield_b[i], d[i], np.inf)))
            t = np.array([g.n[b, 1], -g.n[b, 0]])  # along the gap
            lat = float(rel[i, b] @ t)
            lsign = 1.0 if lat >= 0.0 else -1.0
            # where it is, but at least wait_depth from the gap's centre (backed off along
            # p_i - m_b) and wait_side to the side of the passage
            back = rel[i, b] * max(1.0, self._depth / max(float(d[i, b]), 1e-9))
            ax = max(float(back @ g.n[b]) * side[i, b], r0)
            self.wait_point[i] = (g.m[b] + side[i, b] * ax * g.n[b]
                                  + lsign * max(abs(float(back @ t)), self._side) * t)
        self.yield_for[now] = self._n_hold
        yielding = self.yield_for > 0
        self.yield_for[yielding & ~now] -= 1
        # the blend beta_i of the waiting nominal ramps over ramp_time (a filter that predicts
        # the others' accelerations from their last ones, PCCA, is not handed jumps)
        # integer ramp counters: beta_i = ramp_i / n_ramp exactly 0 or 1 at the ends
        self.ramp = np.clip(self.ramp + np.where(yielding, 1, -1), 0, self._n_ramp)
        self.beta = self.ramp / self._n_ramp
        active = self.beta > 0.0
        if not active.any():
            return u_nom, none
        k = int(np.count_nonzero(active))
        self.n_yield += int(np.count_nonzero(yielding))
        self.n_active += k
        out = u_nom.copy()
        # the LQR's nominal towards the waiting point (paper Sec. V: u = -K [p - W; v])
        u_wait = -self._kp * (p[active] - self.wait_point[active]) - self._kv * v[active]
        beta = self.beta[active, None]
        out[active] = (1.0 - beta) * u_nom[active] + beta * u_wait
        return out, active


def make_deadlock_resolution(
    option: object, dt: float, params: ArenaParams | None = None
) -> DeadlockResolution | BottleneckProtocol | None:
    """The ``deadlock_resolution`` filter option: False/None (the paper), True (turn taking at
    the map's bottlenecks and the right-hand rule elsewhere,
    :class:`~cbf_marl.policies.bottleneck.BottleneckProtocol`), ``"right_hand"`` (the
    right-hand rule alone, as before issue 21), or a dict of :class:`DeadlockResolution` fields
    (``angle`` in degrees; the right-hand rule) or, with ``"rule": "turns"``, of
    :class:`~cbf_marl.policies.bottleneck.BottleneckProtocol` fields, plus ``give_way``
    (True or a dict of :class:`~cbf_marl.policies.giveway.GiveWay` fields: the crowd-gridlock
    rule, opt-in, default False) and ``right_hand`` (False: no right-hand rule)."""
    if not deadlock_enabled(option):
        return None
    if option is True or option == "turns":
        prm = replace(params or ArenaParams(), dt=dt)
        return BottleneckProtocol(prm, right_hand=DeadlockResolution(dt))
    if option == "right_hand":
        return DeadlockResolution(dt)
    if isinstance(option, dict):
        kw = dict(option)
        rule = kw.pop("rule", "right_hand")
        try:
            if rule == "turns":
                prm = replace(params or ArenaParams(), dt=dt)
                gw = kw.pop("give_way", False)  # opt-in: it did not help (docs/scenes.md)
                if gw is True:
                    give_way: GiveWay | None = GiveWay(prm)
                elif gw is False or gw is None:
                    give_way = None
                elif isinstance(gw, dict):
                    give_way = GiveWay(prm, **gw)
                else:
                    raise ValueError("deadlock_resolution: give_way must be True, False or a "
                                     f"dict of options, got {gw!r}")
                rh = kw.pop("right_hand", True)
                right_hand = DeadlockResolution(dt) if rh else None
                return BottleneckProtocol(prm, right_hand=right_hand, give_way=give_way, **kw)
            if rule != "right_hand":
                raise ValueError(
                    f"deadlock_resolution: rule must be 'turns' or 'right_hand', got {rule!r}"
                )
            if "angle" in kw:
                kw["angle"] = math.radians(float(kw["angle"]))
            return DeadlockResolution(dt, **kw)
        except TypeError as exc:
            raise ValueError(f"deadlock_resolution: {exc}") from None
    raise ValueError(
        "deadlock_resolution must be True, False, 'turns', 'right_hand' or a dict of options, "
        f"got {option!r}"
    )
