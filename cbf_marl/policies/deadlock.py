"""Deadlock resolution: a consistent right-hand rotation of a stalled agent's nominal control.

Since issue 21 ``deadlock_resolution=True`` is the turn taking at bottlenecks of
:mod:`cbf_marl.policies.bottleneck`, which keeps this rotation for the agents away from every
bottleneck; ``deadlock_resolution="right_hand"`` is this rule alone.

CBF-QP collision avoidance has deadlocks: states where the filtered control of every agent is
zero (it balances the nominal against the barrier rows) although no agent is at its goal, e.g.
two agents exactly head-on (Wang, Ames & Egerstedt, "Safety barrier certificates for
collisions-free multirobot systems", IEEE T-RO 33(3), 2017, Sec. VI; Grover, Liu & Sycara,
"Deadlock analysis and resolution for multi-robot systems", WAFR 2020). Both resolve it by a
small perturbation of the nominal control; Grover et al. make it a consistent *right-hand
rule* so that all agents turn the same way (a roundabout, not a new symmetric stand-off),
Zhou et al. ("Fast, on-line collision avoidance for dynamic vehicles using buffered Voronoi
cells", IEEE RA-L 2(2), 2017) use the same rule.

Here, for every agent i with a safety filter, at every sample (issue 13):

* *stalled*: its own speed |v_i| is below :data:`cbf_marl.metrics.GRIDLOCK_SPEED` (the very
  threshold the trial outcomes use to call a trial a gridlock) while its own nominal still
  asks to move, |u_0i| > ``stall_accel`` (it is away from its goal: the LQR nominal vanishes
  there);
* *triggered* once it has been stalled for ``stall_time`` seconds in a row (the start, where
  every agent is at rest for a sample or two, does not count);
* *active* for ``hold_time`` seconds from the trigger: the filter is handed
  u_0i' = R(-theta) u_0i, the nominal rotated clockwise by ``angle`` (right-hand rule), instead
  of u_0i. Then the detector re-arms.

It uses only what agent i knows itself: its own velocity and its own nominal control, and its
own counters (row i of the arrays below depends on nothing but row i), so it is legal for the
decentralized policies. When no agent is stalled for ``stall_time`` the nominal is returned
unchanged (the same array object): the filter is exactly the paper's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cbf_marl.metrics import GRIDLOCK_SPEED

FloatArray = NDArray[np.float64]


@dataclass
class DeadlockResolution:
    """Per-agent stall detector and right-hand rotation of the nominal (module docstring).

    Attributes:
        dt: sample time (s).
        angle: clockwise rotation of the nominal while active (rad, in (0, pi/2]).
        stall_time: seconds of stall before it triggers.
        hold_time: seconds it stays active once triggered.
        stall_accel: |u_0i| above which the nominal "asks to move".
        stall_speed: speed below which the agent is still (default: the gridlock threshold).
    """

    dt: float
    angle: float = math.radians(90.0)
    stall_time: float = 1.0
    hold_time: float = 2.0
    stall_accel: float = 0.05
    stall_speed: float | None = None

    def __post_init__(self) -> None:
        if self.stall_speed is None:
            self.stall_speed = GRIDLOCK_SPEED
        for name in ("dt", "stall_time", "hold_time", "stall_accel", "stall_speed"):
            val = getattr(self, name)
            if not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0):
                raise ValueError(f"deadlock_resolution: {name} must be a number > 0, got {val!r}")
        if not 0.0 < self.angle <= math.pi / 2:
            raise ValueError(f"deadlock_resolution: angle must be in (0, pi/2], got {self.angle!r}")
        self._stall_speed_sq = float(self.stall_speed) ** 2
        self._n_stall = max(1, round(self.stall_time / self.dt))
        self._n_hold = max(1, round(self.hold_time / self.dt))
        c, s = math.cos(self.angle), math.sin(self.angle)
        self._rot_T = np.array([[c, -s], [s, c]])  # u @ R(-theta)^T = R(-theta) u per row
        self.reset(0)

    def reset(self, n_agents: int, enabled: ArrayLike | None = None) -> None:
        """Fresh counters for a trial; ``enabled``: the agents that have a filter (default all)."""
        self.stalled_for = np.zeros(n_agents, dtype=np.int64)
        self.active_for = np.zeros(n_agents, dtype=np.int64)
        self.enabled = np.ones(n_agents, bool) if enabled is None else np.asarray(enabled, bool)
        #: agent-samples at which the rotation was applied (diagnostics)
        self.n_active = 0

    def resolve(
        self, p: FloatArray, v: FloatArray, u_nom: FloatArray, obstacles: FloatArray
    ) -> FloatArray:
        """The filter's entry (the same as the bottleneck protocol's): ``self(v, u_nom)``."""
        return self(v, u_nom)

    def __call__(self, v: FloatArray, u_nom: FloatArray) -> FloatArray:
        """The nominal each agent hands its filter; v, u_nom of shape (n_agents, 2)."""
        speed2 = np.add.reduce(v * v, axis=1)
        u2 = np.add.reduce(u_nom * u_nom, axis=1)
        stalled = (speed2 < self._stall_speed_sq) & (u2 > self.stall_accel**2) & self.enabled
        self.stalled_for = np.where(stalled, self.stalled_for + 1, 0)
        trigger = (self.stalled_for >= self._n_stall) & (self.active_for == 0)
        self.active_for[trigger] = self._n_hold
        active = self.active_for > 0
        if not active.any():
            return u_nom
        self.active_for[active] -= 1
        self.stalled_for[active] = 0
        self.n_active += int(np.count_nonzero(active))
        out = u_nom.copy()
        out[active] = u_nom[active] @ self._rot_T
        return out


def deadlock_enabled(option: object) -> bool:
    """Whether the ``deadlock_resolution`` option turns resolution on, exactly as
    :func:`make_deadlock_resolution` reads it: anything but None/False (``{}`` too: defaults)."""
    return option is not None and option is not False
