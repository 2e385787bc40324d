"""Giving way anywhere: an opt-in crowd-gridlock rule of the bottleneck protocol (issue 21).

The turn taking of :mod:`cbf_marl.policies.bottleneck` acts at the map's cuts (doors). On the
random obstacle fields most gridlocks are elsewhere: two agents head-on in a one-lane passage
between a free-standing obstacle and the wall (or two obstacles), or a knot of three or four in
a narrow corner, each agent's CBF holding it against the others while its nominal pushes on
(docs/scenes.md). The right-hand rotation cannot free them: there is no room to turn. This rule
lets the agent of lower priority step out of the way of the one it is stuck against.

It is a decentralized form of *prioritized planning* (Erdmann & Lozano-Perez, "On multiple
moving objects", Algorithmica 2, 1987; in its decentralized, asynchronous form Cap, Novak,
Kleiner & Selecky, "Prioritized planning algorithms for trajectory coordination of multiple
mobile robots", IEEE T-ASE 12(3), 2015): a fixed public priority (the agent index), and the
agent of lower priority treats the ones of higher priority it is stuck against as obstacles,
here only when a gridlock is detected: it first stands aside to a nearby waiting point off
their way (the "move aside" of Luna & Bekris, "Push and swap: fast cooperative path-finding
with completeness guarantees", IJCAI 2011), and replans its path around them as obstacles when
that did not help. An adaptation, not either algorithm: no trajectories are exchanged (only
positions and velocities are observed), the other agents are obstacles where they stand, and
the CBF filter keeps it safe.

For every agent i with a filter that is not yielding at a bottleneck, at every sample:

* *stuck*: over the last ``window`` seconds it moved less than ``progress`` (its own position
  history), it is more than ``goal_far`` from its own goal (when the goals are known:
  ``set_goals``; row i uses goal i only) and its own nominal still asks to move
  (|u_0i| > ``stall_accel``);
* its *blockers*: the agents j within 2 r0 + ``contact`` of it (centre distance), slower than
  ``slow`` and ahead of it (p_j - p_i) . u_0i > 0 (observed positions and velocities, its own
  nominal);
* *right of way*: j has it over i when j < i (the public priority), or, once i has been stuck
  for ``patience`` seconds, always (a blocker that does not give way, e.g. one parked at its
  goal, is then gone around too);
* i *gives way* when it is stuck and a blocker has the right of way. It *stands aside*: its
  nominal is replaced by the LQR's towards a *waiting point* W_i fixed at that moment (blended
  in and out over ``ramp_time`` as at the bottlenecks), the nearest of candidate points on
  rings of radius r0 ... 8 r0 around p_i that is in the arena, ``clearance`` clear of every
  obstacle's and every other agent's r0-disc, out of every blocker's lane (at least 2 r0 +
  ``clearance`` from the segment from p_j through p_i on to 3 r0 beyond p_i: the blocker is
  pushing through i), *closes no passage* (every obstacle, other agent and the wall within
  2 r0 + ``clearance`` of it belongs to one barrier, the set already joined by gaps no agent
  passes, :func:`scipy.sparse.csgraph.connected_components`: standing there cuts no way
  through the free space), and is reachable by a straight segment that keeps r0 / 2 from
  every obstacle and r0 from every other agent's centre (the filter slides along what the
  segment grazes). It is released when its blockers have moved 2 r0 (they got by) and it has
  waited ``hold_min`` seconds, or after ``hold_max`` seconds;
* or it *goes around* them: when no waiting point is admissible, or when it is stuck again
  against an agent it gave way to within the last ``memory`` seconds (standing aside did not
  help: that agent is parked or waits itself), its nominal is replaced (blended the same way)
  by the path nominal (:class:`~cbf_marl.policies.nominal.PathNominal`) to its own goal on the
  map with the blockers added as obstacles (discs of radius r0 - ``clearance`` where they
  stand): the replanning of the lower-priority robot around the higher-priority ones. It
  ends when a blocker has moved 2 r0 (the temporary obstacle is gone), when the agent is
  within 2 r0 of its goal, or after ``detour_max`` seconds. No path either: it does not give
  way (the right-hand rule acts);
* when it is released its progress window restarts.

It is opt-in: ``deadlock_resolution={"rule": "turns", "give_way": True}`` (or a dict of
:class:`GiveWay` fields instead of True); ``deadlock_resolution=True`` does not include it, as it
did not converge more trials at equal safety on the tuning seeds (docs/scenes.md, "Giving way
in crowds"). Through :class:`~cbf_marl.policies.bottleneck.BottleneckProtocol` the rule acts
only on maps with obstacles: without obstacles the protocol stays the right-hand rule bit for
bit (the open circle, antipodal).

Every rule is the same function of public data (the map, positions, velocities, indices) and of
agent i's own nominal, goal and history: the decentralized information structure (row i of the
output does not depend on another agent's nominal). When no agent is stuck against a blocker
(nothing is blocked) and none is giving way, the nominal is returned unchanged (the same array
object): the filter is exactly the one without the rule.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse
from numpy.typing import ArrayLike, NDArray
from scipy.sparse.csgraph import connected_components

from cbf_marl.params import ArenaParams
from cbf_marl.policies.nominal import PathNominal, lqr_gain
from cbf_marl.policies.path import segments_clear

FloatArray = NDArray[np.float64]

#: ring radii of the waiting-point candidates, in r0
_RINGS = (1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0)
#: candidate directions per ring
_ANGLES = 32


@dataclass
class GiveWay:
    """Stuck agents give way to the blockers with the right of way (module docstring).

    Attributes:
        params: arena (r0, R0, dt) and the LQR gain of the waiting nominal.
        window: seconds of the progress window of the stuck detector.
        progress: distance an agent must cover in ``window`` not to be stuck (default r0 / 2).
        goal_far: an agent nearer its own goal than this is not stuck.
        contact: a blocker is within 2 r0 + contact (default r0 / 2).
        slow: a blocker is slower than this (m/s).
        patience: seconds stuck after which i gives way to any blocker.
        hold_min, hold_max: seconds it waits at least / at most.
        ramp_time: seconds over which the waiting nominal is blended in and out.
        clearance: clearance of a waiting point from obstacles, agents and blockers' lanes.
        stall_accel: |u_0i| above which the nominal asks to move.
        detour_max: seconds it goes around its blockers at most.
        memory: seconds within which being stuck against an agent it gave way to before
            makes it go around instead.
    """

    params: ArenaParams
    window: float = 3.0
    progress: float | None = None
    goal_far: float = 0.5
    contact: float | None = None
    slow: float = 0.5
    patience: float = 8.0
    hold_min: float = 1.5
    hold_max: float = 8.0
    ramp_time: float = 0.5
    clearance: float = 0.2
    stall_accel: float = 0.05
    detour_max: float = 30.0
    memory: float = 30.0
    make_room: bool = True

    def __post_init__(self) -> None:
        r0 = self.params.agent_radius
        self.progress = 0.5 * r0 if self.progress is None else float(self.progress)
        self.contact = 0.5 * r0 if self.contact is None else float(self.contact)
        self._progress: float = self.progress
        self._contact: float = self.contact
        for name in (
            "window",
            "progress",
            "goal_far",
            "contact",
            "slow",
            "patience",
            "hold_min",
            "hold_max",
            "ramp_time",
            "clearance",
            "stall_accel",
            "detour_max",
            "memory",
        ):
            val = getattr(self, name)
            if not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0):
                raise ValueError(
                    f"deadlock_resolution: give_way {name} must be a number > 0, got {val!r}"
                )
        if self.hold_max < self.hold_min:
            raise ValueError(
                "deadlock_resolution: give_way hold_max must be >= hold_min, got "
                f"{self.hold_max!r} < {self.hold_min!r}"
            )
        dt = self.params.dt
        K = lqr_gain(self.params.lqr_q, self.params.lqr_r)
        self._kp, self._kv = float(K[0, 0]), float(K[0, 2])
        self._n_window = max(1, round(self.window / dt))
        self._n_patience = max(1, round(self.patience / dt))
        self._n_hold_min = max(1, round(self.hold_min / dt))
        self._n_hold_max = max(1, round(self.hold_max / dt))
        self._n_ramp = max(1, round(self.ramp_time / dt))
        self._n_detour_max = max(1, round(self.detour_max / dt))
        self._n_memory = max(1, round(self.memory / dt))
        th = 2.0 * np.pi * np.arange(_ANGLES) / _ANGLES
        ring = np.column_stack([np.cos(th), np.sin(th)])
        offs = np.concatenate([rad * r0 * ring for rad in _RINGS])
        self._offsets = offs[np.argsort(np.linalg.norm(offs, axis=1), kind="stable")]
        self.goals: FloatArray | None = None
        self.reset(0)

    def reset(self, n_agents: int, enabled: ArrayLike | None = None) -> None:
        """Fresh counters for a trial; ``enabled``: the agents that have a filter (default all)."""
        n = n_agents
        self.enabled = np.ones(n, bool) if enabled is None else np.asarray(enabled, bool)
        self._hist = np.zeros((self._n_window, n, 2))
        self._age = np.zeros(n, dtype=np.int64)  # samples of history since the last restart
        self._k = 0
        self.stuck_for = np.zeros(n, dtype=np.int64)
        #: samples each agent has been slower than ``slow`` (observed velocities)
        self.still_for = np.zeros(n, dtype=np.int64)
        #: agents making room at their goal for a stuck neighbour: {i: {j: sample}}
        self._room: dict[int, dict[int, int]] = {}
        self.held = np.full(n, -1, dtype=np.int64)  # samples given way so far; -1: not
        self.wait_point = np.zeros((n, 2))
        self.ramp = np.zeros(n, dtype=np.int64)
        self.beta = np.zeros(n)
        self._blockers: dict[int, tuple[NDArray[np.int64], FloatArray]] = {}
        self._last: dict[int, tuple[NDArray[np.int64], int]] = {}
        #: the agents going around their blockers: their path nominal on the map plus them
        self.detour: dict[int, PathNominal] = {}
        #: agent-samples the rule changed the nominal, and times an agent gave way
        self.n_active = 0
        self.n_events = 0

    def set_goals(self, goals: FloatArray | None) -> None:
        """Every agent's own goal (row i is used by agent i only); None: not known."""
        self.goals = None if goals is None else np.array(goals, dtype=float)

    def __call__(
        self,
        p: FloatArray,
        v: FloatArray,
        u_nom: FloatArray,
        obstacles: FloatArray,
        exclude: NDArray[np.bool_] | None = None,
    ) -> tuple[FloatArray, NDArray[np.bool_]]:
        """(the nominal handed to the filter, the agents giving way); ``exclude``: agents
        another rule handles this sample (yielding at a bottleneck)."""
        n = len(p)
        s = self._k % self._n_window
        old = self._hist[s].copy()
        self._hist[s] = p
        self._k += 1
        self._age += 1
        speed2 = np.add.reduce(v * v, axis=1)
        slow = speed2 < self.slow**2
        self.still_for = np.where(slow, self.still_for + 1, 0)
        giving = self.held >= 0
        waiting = giving.copy()  # standing aside or making room (not going around)
        for i in self.detour:
            waiting[i] = False
        free = self.enabled & ~waiting
        if exclude is not None:
            free &= ~exclude
        moved = p - old
        still = np.add.reduce(moved * moved, axis=1) < self._progress**2  # over the window
        stuck = free & (self._age > self._n_window) & still
        home = np.zeros(n, dtype=bool)
        if self.goals is not None and len(self.goals) == n:
            dg = p - self.goals
            home = np.add.reduce(dg * dg, axis=1) <= self.goal_far**2
            stuck &= ~home
        stuck &= np.add.reduce(u_nom * u_nom, axis=1) > self.stall_accel**2
        self.stuck_for = np.where(stuck, self.stuck_for + 1, 0)
        # parked at its own goal next to a neighbour that stopped there after it: make room
        parked = free & home & slow & (self.still_for > self._n_window) & ~giving
        parked &= self.make_room
        if not (stuck.any() or parked.any() or giving.any() or self.beta.any()):
            return u_nom, np.zeros(n, dtype=bool)
        r0 = self.params.agent_radius
        reach = 2.0 * r0 + self._contact
        obst = np.asarray(obstacles, dtype=float).reshape(-1, 3)
        if parked.any():
            self._make_room(p, parked, slow & still, obst, reach)
        for i in map(int, np.flatnonzero(stuck)):
            rel = p - p[i]
            d2 = np.add.reduce(rel * rel, axis=1)
            block = (d2 < reach * reach) & slow & (rel @ u_nom[i] > 0.0)
            block[i] = False
            if not block.any():
                continue
            idx = np.flatnonzero(block)
            if self.stuck_for[i] < self._n_patience:
                # the public priority: the lower index goes first; a blocker that stood still
                # since before i did is parked (at its goal, say): it makes room, i waits
                idx = idx[(idx < i) & (self.still_for[idx] <= self.still_for[i])]
            if idx.size == 0:
                continue
            if i in self.detour:  # stuck again on its way around: around these ones
                self.detour.pop(i)
                self.held[i] = -1
            # stuck against one it gave way to before (within ``memory`` s): standing aside
            # did not help (it is parked, or waits itself), so it goes around them
            last = self._last.get(i)
            again = (
                last is not None
                and self._k - last[1] <= self._n_memory
                and bool(np.isin(idx, last[0]).any())
            )
            w = None if again else self._waiting_point(i, p, idx, obst)
            if w is None:
                if not self._detour(i, p, idx, obst):
                    continue
            else:
                self.wait_point[i] = w
                self.detour.pop(i, None)
            self.held[i] = 0
            self._age[i] = 0  # the progress window restarts with the manoeuvre
            self._blockers[i] = (idx, p[idx].copy())
            self._last[i] = (idx, self._k)
            self.n_events += 1
        giving = self.held >= 0
        for i in map(int, np.flatnonzero(giving)):
            self.held[i] += 1
            idx, p0 = self._blockers[i]
            dp = p[idx] - p0
            through = bool(np.all(np.add.reduce(dp * dp, axis=1) > (2.0 * r0) ** 2))
            if i in self.detour:  # around them: until they moved on, or near its goal
                gone = bool(np.any(np.add.reduce(dp * dp, axis=1) > (2.0 * r0) ** 2))
                near = (
                    self.goals is not None
                    and float(np.linalg.norm(p[i] - self.goals[i])) < 2.0 * r0
                )
                done = gone or near or self.held[i] >= self._n_detour_max
            else:
                done = (through and self.held[i] >= self._n_hold_min) or self.held[
                    i
                ] >= self._n_hold_max
            if done:
                self.held[i] = -1
                self._age[i] = 0  # the progress window restarts
                self.stuck_for[i] = 0
                del self._blockers[i]
                self.detour.pop(i, None)
        giving = self.held >= 0
        self.ramp = np.clip(self.ramp + np.where(giving, 1, -1), 0, self._n_ramp)
        self.beta = self.ramp / self._n_ramp
        active = self.beta > 0.0
        if not active.any():
            return u_nom, giving
        self.n_active += int(np.count_nonzero(active))
        out = u_nom.copy()
        # the LQR's nominal towards the waiting point (paper Sec. V: u = -K [p - W; v])
        u_wait = -self._kp * (p - self.wait_point) - self._kv * v
        for i, track in self.detour.items():  # the path nominal around the blockers
            if active[i]:
                u_wait[i] = track(p[i : i + 1], v[i : i + 1])[0]
        beta = self.beta[active, None]
        out[active] = (1.0 - beta) * u_nom[active] + beta * u_wait[active]
        return out, active | giving

    def _make_room(
        self,
        p: FloatArray,
        parked: NDArray[np.bool_],
        stopped: NDArray[np.bool_],
        obstacles: FloatArray,
        reach: float,
    ) -> None:
        """Every parked agent i (at its own goal, still) with a neighbour j in contact that
        has stood still for the window, since after i did (it came to i and stopped there),
        stands aside out of j's lane, once per ``memory`` seconds and neighbour."""
        for i in np.flatnonzero(parked):
            rel = p - p[i]
            d2 = np.add.reduce(rel * rel, axis=1)
            cand = (d2 < reach * reach) & stopped & (self.still_for >= self._n_window)
            cand &= self.still_for < self.still_for[i]
            cand[i] = False
            seen = self._room.setdefault(int(i), {})
            idx = [
                j
                for j in np.flatnonzero(cand)
                if self._k - seen.get(int(j), -self._n_memory - 1) > self._n_memory
            ]
            if not idx:
                continue
            blk = np.array(idx, dtype=np.int64)
            w = self._waiting_point(int(i), p, blk, obstacles)
            for j in idx:
                seen[int(j)] = self._k
            if w is None:
                continue
            self.wait_point[i] = w
            self.held[i] = 0
            self._blockers[int(i)] = (blk, p[blk].copy())
            self.n_events += 1

    def _detour(
        self, i: int, p: FloatArray, blockers: NDArray[np.int64], obstacles: FloatArray
    ) -> bool:
        """Agent i's path nominal to its own goal on the map with the blockers as obstacles
        (discs of radius r0 - ``clearance``); False when there is none (or no goal)."""
        if self.goals is None or len(self.goals) != len(p):
            return False
        r0 = self.params.agent_radius
        temp = np.column_stack([p[blockers], np.full(len(blockers), r0 - self.clearance)])
        track = PathNominal(self.params)
        track.set_obstacles(np.vstack([obstacles, temp]))
        track.reset(self.goals[i][None])
        assert track.roadmap is not None
        if track.roadmap.plan(p[i], self.goals[i]) is None:
            return False
        self.detour[i] = track
        return True

    def _waiting_point(
        self, i: int, p: FloatArray, blockers: NDArray[np.int64], obstacles: FloatArray
    ) -> FloatArray | None:
        """The nearest admissible waiting point of agent i (module docstring), or None."""
        prm = self.params
        r0, cl = prm.agent_radius, self.clearance
        q = p[i] + self._offsets
        ok = np.add.reduce(q * q, axis=1) <= (prm.wall_radius - cl) ** 2
        obst = np.asarray(obstacles, dtype=float).reshape(-1, 3)
        others = np.delete(p, i, axis=0)
        for c, rad in (
            (obst[:, :2], obst[:, 2] + r0 + cl),
            (others, np.full(len(others), 2.0 * r0 + cl)),
        ):
            if len(c):
                dq = q[:, None, :] - c[None, :, :]
                ok &= np.all(np.add.reduce(dq * dq, axis=2) >= rad[None, :] ** 2, axis=1)
        for j in blockers:  # out of the blocker's lane: p_j through p_i, 3 r0 on
            a = p[j]
            ax = p[i] - a
            L = float(np.linalg.norm(ax))
            u = ax / L if L > 1e-9 else np.array([1.0, 0.0])
            t = np.clip((q - a) @ u, 0.0, L + 3.0 * r0)
            off = q - (a + t[:, None] * u)
            ok &= np.add.reduce(off * off, axis=1) >= (2.0 * r0 + cl) ** 2
        cand = np.flatnonzero(ok)
        if cand.size == 0:
            return None
        cand = cand[self._opens(q[cand], obst, others)]
        if cand.size == 0:
            return None
        # reachable: the CBF slides along a disc the segment only grazes, so the segment need
        # only keep r0 / 2 from the obstacles and r0 from the other agents' centres
        centres = np.vstack([obst[:, :2], others])
        radii = np.concatenate([obst[:, 2] + 0.5 * r0, np.full(len(others), r0)])
        reach = segments_clear(np.broadcast_to(p[i], (cand.size, 2)), q[cand], centres, radii)
        if not reach.any():
            return None
        return q[cand[int(np.argmax(reach))]].copy()  # the nearest (offsets sorted by radius)

    def _opens(self, q: FloatArray, obst: FloatArray, others: FloatArray) -> NDArray[np.bool_]:
        """Whether an agent waiting at each q (shape (C, 2)) closes no passage: every
        obstacle, other agent and the wall it comes within 2 r0 + ``clearance`` of (a gap no
        agent passes) belongs to one barrier, the set of them already joined by such gaps
        (:func:`scipy.sparse.csgraph.connected_components`, as for the bottlenecks)."""
        prm = self.params
        r0, R0 = prm.agent_radius, prm.arena_radius
        c = np.vstack([obst[:, :2], others])  # the discs: obstacles, then the other agents
        rho = np.concatenate([obst[:, 2], np.full(len(others), r0)])
        M = len(c)
        dc = np.sqrt(np.add.reduce((c[:, None, :] - c[None, :, :]) ** 2, axis=2))
        closed = np.zeros((M + 1, M + 1), dtype=bool)  # node M: the wall
        closed[:M, :M] = dc - rho[:, None] - rho[None, :] <= 2.0 * r0
        closed[:M, M] = closed[M, :M] = R0 - np.linalg.norm(c, axis=1) - rho <= 2.0 * r0
        _, label = connected_components(scipy.sparse.csr_matrix(closed), directed=False)
        near = 2.0 * r0 + self.clearance
        dq = np.sqrt(np.add.reduce((q[:, None, :] - c[None, :, :]) ** 2, axis=2))
        touch = np.zeros((len(q), M + 1), dtype=bool)
        touch[:, :M] = dq - rho[None, :] - r0 < near
        touch[:, M] = R0 - np.linalg.norm(q, axis=1) - r0 < near
        lab = np.where(touch, label[None, :], -1)
        lo = np.where(touch, label[None, :], M + 1).min(axis=1)
        return ~touch.any(axis=1) | (lo == lab.max(axis=1))
