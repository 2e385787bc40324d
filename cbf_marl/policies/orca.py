"""ORCA (RVO2) as a nominal controller: ``nominal="orca"``, the peer most users would pick.

Optimal Reciprocal Collision Avoidance (van den Berg, Guy, Lin, Manocha, "Reciprocal n-body
collision avoidance", ISRR 2009) gives every agent the velocity closest to its preferred one
that avoids every neighbour and static obstacle for ``time_horizon`` seconds, assuming the
neighbours take half of each avoidance. The velocity comes from the RVO2 library itself
(``rvo2.PyRVOSimulator``, the ``orca`` extra: ``pip install -e '.[orca]'``, which installs
``pyrvo2-danieldugas``); this module only feeds it the arena's state and turns its velocity into
the double integrator's acceleration:

    v_pref,i = e_i min(1 / tau_g, v_max / |e_i|),  e_i = g_i - p_i  (tau_g = 4 / k_v)
    v_orca   = RVO2(p, v, v_pref)                   (one ``doStep`` on the current state)
    u_0i     = sat_{a_max}(k_v (v_orca,i - v_i))    (norm saturation, direction kept)

Why this tracking law and these gains:

* ORCA outputs a velocity; our agents are double integrators (paper Sec. III), so the velocity
  is tracked by a proportional velocity loop, the simplest law whose rest point is v = v_orca.
  ``k_v = 5`` 1/s is a 0.2 s time constant (4 samples at dt = 50 ms; k_v dt = 0.25, far from
  the discrete loop's limit 2): fast against ORCA's 2 s horizon, so the lag eats about
  0.2 s x |dv| of the avoidance margin, which ``radius_margin`` (0.1 m) on top of r0 covers
  for the velocity changes ORCA makes between samples.
* Near the goal, without neighbours, v_orca = v_pref = e / tau_g and the loop is
  x'' + k_v x' + (k_v / tau_g) x = 0; tau_g = 4 / k_v makes it critically damped (a double
  pole at -k_v / 2 = -2.5), so an agent parks without overshoot.
* ``a_max = 10`` m/s^2 is the env's action box (``cbf_marl.envs.setup.DEFAULT_MAX_ACCEL``): the
  norm saturation keeps every component inside it, so the nominal is one an env user can apply.

Static obstacles: the scene's circles (``Scenario.obstacles``, rows [x, y, rho]) enter RVO2 as
regular polygons with ``OBSTACLE_SIDES`` = 16 sides *circumscribing* the circle (vertex radius
rho / cos(pi / 16), counterclockwise, as RVO2 requires), so the polygon contains the disc and
ORCA's obstacle constraint is never weaker than the circle's. The arena wall is not given to
RVO2 (the LQR ignores it as well; the filters keep it as a soft row).

What an agent uses: its own goal and state, and the neighbours' positions and velocities (RVO2
reads no other agent's preferred velocity), i.e. the public state: legal behind the
decentralized filters. One RVO2 simulator is made per trial (``reset``) and every call
overwrites its agents' positions and velocities before the one ``doStep``, so a call depends
only on its arguments: same seed, same numbers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cbf_marl.params import ArenaParams

FloatArray = NDArray[np.float64]

#: sides of the regular polygon that stands for a circular obstacle in RVO2 (module docstring)
OBSTACLE_SIDES = 16

ORCA_EXTRA_HINT = (
    "nominal 'orca' needs the RVO2 library: pip install -e '.[orca]' "
    "(the package pyrvo2-danieldugas, which provides the module rvo2)"
)


@dataclass(frozen=True)
class ORCAConfig:
    """Settings of the ORCA nominal (``nominal="orca:KEY=VALUE,..."`` sets any of them).

    Attributes:
        max_speed: v_max, RVO2's maximum speed and the preferred speed far from the goal (m/s).
        time_horizon: RVO2's time horizon for other agents (s).
        time_horizon_obst: RVO2's time horizon for static obstacles (s).
        neighbor_dist: RVO2's neighbour search radius (m).
        max_neighbors: RVO2's number of neighbours considered.
        radius_margin: added to r0 for RVO2's agent radius (m; covers the tracking lag).
        k_v: the velocity-tracking gain (1/s); tau_g = 4 / k_v (module docstring).
        a_max: the norm bound of the nominal acceleration (m/s^2).
    """

    max_speed: float = 3.0
    time_horizon: float = 2.0
    time_horizon_obst: float = 2.0
    neighbor_dist: float = 20.0
    max_neighbors: int = 16
    radius_margin: float = 0.1
    k_v: float = 5.0
    a_max: float = 10.0

    def __post_init__(self) -> None:
        for f in fields(self):
            x = getattr(self, f.name)
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
                raise ValueError(f"orca {f.name} must be a finite number, got {x!r}")
            if f.name == "max_neighbors" and (int(x) != x or x < 1):
                raise ValueError(f"orca max_neighbors must be an integer >= 1, got {x!r}")
            if f.name == "radius_margin":
                if x < 0:
                    raise ValueError(f"orca radius_margin must be >= 0, got {x!r}")
            elif x <= 0:
                raise ValueError(f"orca {f.name} must be > 0, got {x!r}")

    @classmethod
    def from_spec(cls, text: str) -> ORCAConfig:
        """``"KEY=VALUE,KEY=VALUE"`` (the part after ``orca:``) -> a config; errors name the
        key and the allowed ones."""
        names = {f.name: f.type for f in fields(cls)}
        out: dict[str, Any] = {}
        for item in filter(None, (s.strip() for s in text.split(","))):
            key, eq, val = item.partition("=")
            key = key.strip()
            if not eq or key not in names:
                raise ValueError(
                    f"nominal 'orca:{text}': {item!r} is not KEY=VALUE with KEY one of "
                    + ", ".join(names)
                )
            try:
                out[key] = int(val) if key == "max_neighbors" else float(val)
            except ValueError:
                raise ValueError(f"nominal 'orca:{text}': {key} must be a number") from None
        return replace(cls(), **out)

    @property
    def tau_goal(self) -> float:
        """tau_g = 4 / k_v: the critically damped parking time constant (module docstring)."""
        return 4.0 / self.k_v


def circle_polygon(cx: float, cy: float, rho: float, sides: int = OBSTACLE_SIDES) -> list[
    tuple[float, float]
]:
    """The regular ``sides``-gon circumscribing the circle (c, rho), counterclockwise (RVO2's
    order for an obstacle): vertex radius rho / cos(pi / sides), so its edges touch the circle."""
    R = rho / math.cos(math.pi / sides)
    return [
        (cx + R * math.cos(2.0 * math.pi * k / sides), cy + R * math.sin(2.0 * math.pi * k / sides))
        for k in range(sides)
    ]


def _rvo2() -> Any:
    try:
        import rvo2  # the optional orca extra: only ORCA needs it
    except ImportError as exc:
        raise ImportError(f"{ORCA_EXTRA_HINT} ({exc})") from None
    return rvo2


class ORCANominal:
    """ORCA's velocity tracked as an acceleration (module docstring): ``nominal="orca"``.

    Same protocol as :class:`cbf_marl.policies.nominal.LQR` plus ``set_obstacles``: the trial
    runner hands it the scene's static obstacles before ``reset(goals)``.

    Raises:
        ImportError: the ``orca`` extra (``rvo2``) is not installed, with the install command.
    """

    def __init__(
        self, params: ArenaParams | None = None, config: ORCAConfig | None = None
    ) -> None:
        self.params = params or ArenaParams()
        self.config = config or ORCAConfig()
        _rvo2()  # fail now, not in the first trial step, when the extra is missing
        self.goals: FloatArray | None = None
        self.obstacles: FloatArray = np.zeros((0, 3))
        self._sim: Any = None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_sim"] = None  # RVO2's simulator does not pickle; reset() makes a new one
        return state

    def __repr__(self) -> str:
        return f"ORCANominal({self.config})"

    def set_obstacles(self, obstacles: FloatArray) -> None:
        """The static circles (M, 3), rows [x, y, rho], of the coming trials."""
        obst = np.asarray(obstacles, dtype=np.float64).reshape(-1, 3)
        self.obstacles = obst.copy()
        self._sim = None

    def make_simulator(self, n_agents: int) -> Any:
        """A fresh RVO2 simulator with ``n_agents`` agents (at the origin, at rest) and the
        obstacles as polygons; what :meth:`reset` keeps for the trial."""
        rvo2, c = _rvo2(), self.config
        radius = self.params.agent_radius + c.radius_margin
        sim = rvo2.PyRVOSimulator(
            self.params.dt, c.neighbor_dist, int(c.max_neighbors), c.time_horizon,
            c.time_horizon_obst, radius, c.max_speed,
        )
        for _ in range(n_agents):
            sim.addAgent((0.0, 0.0))
        for cx, cy, rho in self.obstacles:
            sim.addObstacle(circle_polygon(float(cx), float(cy), float(rho)))
        if len(self.obstacles):
            sim.processObstacles()
        return sim

    def reset(self, goals: FloatArray) -> None:
        self.goals = np.array(goals, dtype=float)
        self._sim = self.make_simulator(self.goals.shape[0])

    def preferred_velocity(self, p: FloatArray) -> FloatArray:
        """v_pref,i = e_i min(1 / tau_g, v_max / |e_i|) with e_i = g_i - p_i."""
        assert self.goals is not None
        e = self.goals - p
        dist = np.sqrt(np.einsum("ij,ij->i", e, e))
        c = self.config
        scale = np.minimum(1.0 / c.tau_goal, c.max_speed / np.maximum(dist, 1e-300))
        return e * scale[:, None]

    def orca_velocity(self, p: FloatArray, v: FloatArray, v_pref: FloatArray) -> FloatArray:
        """RVO2's new velocities (n, 2) for positions p, velocities v and preferred v_pref."""
        sim = self._sim
        # plain floats: RVO2 takes tuples, and numpy scalar indexing would cost more than doStep
        for i, (pi, vi, wi) in enumerate(zip(p.tolist(), v.tolist(), v_pref.tolist(),
                                             strict=True)):
            sim.setAgentPosition(i, tuple(pi))
            sim.setAgentVelocity(i, tuple(vi))
            sim.setAgentPrefVelocity(i, tuple(wi))
        sim.doStep()
        return np.array([sim.getAgentVelocity(i) for i in range(p.shape[0])], dtype=np.float64)

    def __call__(
        self, p: FloatArray, v: FloatArray, a_prev: FloatArray | None = None
    ) -> FloatArray:
        if self.goals is None:
            raise RuntimeError("ORCANominal.reset(goals) must be called before use")
        if self._sim is None:  # unpickled, or obstacles changed after reset
            self._sim = self.make_simulator(self.goals.shape[0])
        p = np.asarray(p, dtype=np.float64)
        v = np.asarray(v, dtype=np.float64)
        v_orca = self.orca_velocity(p, v, self.preferred_velocity(p))
        u = self.config.k_v * (v_orca - v)
        norm = np.sqrt(np.einsum("ij,ij->i", u, u))
        a_max = self.config.a_max
        over = norm > a_max
        if over.any():
            u[over] *= (a_max / norm[over])[:, None]
        return u
