"""Start/goal scenarios: the paper's randomised trials (Sec. V) and its named figures.

The sampler draws every agent's start and goal uniformly over the disc in which an agent lies
fully inside the arena (|p| <= R0 - r0) and redraws the *whole* set of starts (and, separately,
of goals) until no two overlap (centre distance >= 2 r0), as the paper describes ("new beginning
and end locations are assigned until feasible"). That is exact rejection sampling: the result is
uniform over non-overlapping configurations. For crowded arenas (N >= 10) joint rejection
becomes hopeless, so ``method="sequential"`` redraws one agent at a time instead.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from cbf_marl.barriers import obstacle_h
from cbf_marl.params import ArenaParams

FloatArray = NDArray[np.float64]

#: Densest packing of equal discs in the plane (hexagonal), an upper bound on what fits.
_HEX_DENSITY = math.pi / (2.0 * math.sqrt(3.0))


#: defaults of Scenario.velocities (zeros of the starts' shape) and Scenario.obstacles (none);
#: ``None`` is accepted for either too
_NO_VELOCITIES: FloatArray = np.zeros((0, 2))
_NO_OBSTACLES: FloatArray = np.zeros((0, 3))


@dataclass(frozen=True)
class Scenario:
    """Starts and goals of one trial.

    Attributes:
        starts: initial positions, shape (n_agents, 2).
        goals: goal positions, shape (n_agents, 2).
        velocities: initial velocities, shape (n_agents, 2); zero by default.
        name: optional label (named scenarios).
        obstacles: static circular obstacles, shape (M, 3), rows [x, y, radius] with
            radius > 0; none by default (shape (0, 3)).
        arena_radius: the arena R0 the scenario was made for (named scenes set it), or None
            (the paper's 11). ``run_trial`` without ``params`` uses it
            (:meth:`default_params`); explicit params win.
    """

    starts: FloatArray
    goals: FloatArray
    velocities: FloatArray = field(default_factory=lambda: _NO_VELOCITIES)
    name: str = ""
    obstacles: FloatArray = field(default_factory=lambda: _NO_OBSTACLES)
    arena_radius: float | None = None
    _checked: bool = field(default=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        starts = np.array(self.starts, dtype=float)
        goals = np.array(self.goals, dtype=float)
        if starts.ndim != 2 or starts.shape[1] != 2 or starts.shape[0] < 1:
            raise ValueError(f"starts must have shape (n_agents, 2), got {starts.shape}")
        if goals.shape != starts.shape:
            raise ValueError(
                f"goals must have the same shape as starts {starts.shape}, got {goals.shape}"
            )
        given = self.velocities
        zero = given is None or given is _NO_VELOCITIES
        vel = np.zeros_like(starts) if zero else np.array(given, dtype=float)
        if vel.shape != starts.shape:
            raise ValueError(f"velocities must have shape {starts.shape}, got {vel.shape}")
        obst = np.zeros((0, 3)) if self.obstacles is None else np.array(self.obstacles, float)
        if obst.size == 0:
            obst = np.zeros((0, 3))
        if obst.ndim != 2 or obst.shape[1] != 3:
            raise ValueError(
                f"obstacles must have shape (M, 3) with rows [x, y, radius], got {obst.shape}"
            )
        arrays = (("starts", starts), ("goals", goals), ("velocities", vel), ("obstacles", obst))
        for name, arr in arrays:
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{name} must be finite (no NaN or inf)")
            arr.setflags(write=False)
        bad = np.flatnonzero(obst[:, 2] <= 0.0)
        if bad.size:
            k = int(bad[0])
            raise ValueError(f"obstacles: radius must be > 0, got {obst[k, 2]:g} in row {k}")
        if self.arena_radius is not None:
            R0 = self.arena_radius
            if isinstance(R0, bool) or not isinstance(R0, (int, float)) or not (
                math.isfinite(R0) and R0 > 0
            ):
                raise ValueError(f"arena_radius must be a finite number > 0 or None, got {R0!r}")
            object.__setattr__(self, "arena_radius", float(R0))
        object.__setattr__(self, "obstacles", obst)
        object.__setattr__(self, "starts", starts)
        object.__setattr__(self, "goals", goals)
        object.__setattr__(self, "velocities", vel)

    @property
    def n_agents(self) -> int:
        return int(self.starts.shape[0])

    @property
    def n_obstacles(self) -> int:
        return int(self.obstacles.shape[0])

    def default_params(self) -> ArenaParams:
        """The paper's parameters with this scenario's agents and arena (``arena_radius``)."""
        base = ArenaParams(n_agents=self.n_agents)
        if self.arena_radius is None:
            return base
        return replace(base, arena_radius=self.arena_radius)

    def validate(self, params: ArenaParams) -> Scenario:
        """Check the scenario fits ``params``: every agent inside the arena, no overlaps, no
        agent starting or ending inside an obstacle (centre distance < r0 + rho_k).

        Raises ValueError naming the offending agents. Returns self for chaining.
        """
        R = params.wall_radius
        d = 2.0 * params.agent_radius
        for name, pts in (("starts", self.starts), ("goals", self.goals)):
            out = np.flatnonzero(np.linalg.norm(pts, axis=1) > R + 1e-9)
            if out.size:
                raise ValueError(
                    f"{name}: agents {out.tolist()} are not fully inside the arena "
                    f"(need |p| <= R0 - r0 = {R:g})"
                )
            i, j = _first_overlap(pts, d)
            if i >= 0:
                dist = float(np.linalg.norm(pts[i] - pts[j]))
                raise ValueError(
                    f"{name}: agents {i} and {j} overlap "
                    f"(centre distance {dist:.3g} < 2 r0 = {d:g})"
                )
            if self.n_obstacles:
                h = obstacle_h(pts, self.obstacles, params.agent_radius)
                if h.min() < 0.0:
                    a, k = np.unravel_index(int(np.argmin(h)), h.shape)
                    c = self.obstacles[k]
                    dist = float(np.linalg.norm(pts[a] - c[:2]))
                    raise ValueError(
                        f"{name}: agent {a} is inside obstacle {k} (centre distance {dist:.3g} "
                        f"< r0 + radius = {params.agent_radius + c[2]:g})"
                    )
        return self


def _first_overlap(pts: FloatArray, d: float) -> tuple[int, int]:
    n = pts.shape[0]
    if n < 2:
        return -1, -1
    diff = pts[:, None, :] - pts[None, :, :]
    dist2 = np.einsum("ijk,ijk->ij", diff, diff)
    iu, ju = np.triu_indices(n, 1)
    bad = np.flatnonzero(dist2[iu, ju] < d * d)
    if bad.size:
        return int(iu[bad[0]]), int(ju[bad[0]])
    return -1, -1


def check_fits(n_agents: int, params: ArenaParams) -> None:
    """Raise ValueError when ``n_agents`` discs of radius r0 cannot possibly fit the arena."""
    if n_agents < 1:
        raise ValueError(f"n_agents must be >= 1, got {n_agents!r}")
    r0, R0 = params.agent_radius, params.arena_radius
    # centres live in a disc of radius R0 - r0 and are >= 2 r0 apart: discs of radius r0 around
    # them lie in the arena of radius R0, so N pi r0^2 <= hex density * pi R0^2 is necessary.
    if n_agents * r0 * r0 > _HEX_DENSITY * R0 * R0 and n_agents > 1:
        cap = int(_HEX_DENSITY * R0 * R0 / (r0 * r0))
        raise ValueError(
            f"n_agents={n_agents} agents of radius {r0:g} cannot fit an arena of radius {R0:g} "
            f"(at most about {cap} fit); enlarge arena_radius or shrink agent_radius"
        )


def _uniform_disc(rng: np.random.Generator, shape: tuple[int, ...], radius: float) -> FloatArray:
    rad = radius * np.sqrt(rng.random(shape))
    th = 2.0 * np.pi * rng.random(shape)
    return np.stack([rad * np.cos(th), rad * np.sin(th)], axis=-1)


def _sample_positions(
    rng: np.random.Generator, n: int, params: ArenaParams, method: str, max_attempts: int
) -> FloatArray:
    R = params.wall_radius
    d2 = (2.0 * params.agent_radius) ** 2
    if method == "joint":
        iu, ju = np.triu_indices(n, 1)
        batch = 64
        for _ in range(max(1, max_attempts // batch)):
            pts = _uniform_disc(rng, (batch, n), R)  # (batch, n, 2)
            diff = pts[:, iu, :] - pts[:, ju, :]
            ok = np.all(np.einsum("bpk,bpk->bp", diff, diff) >= d2, axis=1)
            hit = np.flatnonzero(ok)
            if hit.size:
                return pts[hit[0]]
        raise ValueError(
            f"could not place {n} non-overlapping agents of radius {params.agent_radius:g} in an "
            f"arena of radius {params.arena_radius:g} after {max_attempts} joint draws; "
            "use method='sequential' for crowded arenas"
        )
    if method == "sequential":
        return _sequential(rng, n, params, max_attempts)
    raise ValueError(f"method must be 'joint' or 'sequential', got {method!r}")


def _sequential(
    rng: np.random.Generator, n: int, params: ArenaParams, max_attempts: int
) -> FloatArray:
    """Random sequential placement: agent k's candidates are drawn uniformly in the disc until
    one overlaps none of agents 0..k-1.

    The same draws and the same result as one candidate at a time (two uniforms per
    candidate: radius, angle), but fast at N = 1000: candidates are drawn in batches (the
    generator is then rewound to just after the last candidate used) and overlaps are looked up
    in a grid of cells of side 2 r0 (only the 3 x 3 cells around a candidate can hold an agent
    closer than 2 r0).
    """
    R = params.wall_radius
    d = 2.0 * params.agent_radius
    d2 = d * d
    pts = np.empty((n, 2))
    grid: dict[tuple[int, int], list[int]] = {}
    bitgen = rng.bit_generator
    k = attempts = 0
    while k < n:
        batch = max(16, 2 * (n - k))
        state = bitgen.state
        u = rng.random(2 * batch).reshape(batch, 2)  # per candidate: radius, angle uniforms
        rad = R * np.sqrt(u[:, 0])
        th = 2.0 * np.pi * u[:, 1]
        xs, ys = (rad * np.cos(th)).tolist(), (rad * np.sin(th)).tolist()
        used = 0
        for x, y in zip(xs, ys, strict=True):
            used += 1
            attempts += 1
            cx, cy = math.floor(x / d), math.floor(y / d)
            ok = True
            for gx in (cx - 1, cx, cx + 1):
                for gy in (cy - 1, cy, cy + 1):
                    for j in grid.get((gx, gy), ()):
                        dx, dy = pts[j, 0] - x, pts[j, 1] - y
                        if dx * dx + dy * dy < d2:
                            ok = False
                            break
                    if not ok:
                        break
                if not ok:
                    break
            if ok:
                pts[k] = x, y
                grid.setdefault((cx, cy), []).append(k)
                k += 1
                attempts = 0
                if k == n:
                    break
            elif attempts >= max_attempts:
                raise ValueError(
                    f"could not place agent {k} of {n} (radius {params.agent_radius:g}) in an "
                    f"arena of radius {params.arena_radius:g} after {max_attempts} attempts"
                )
        bitgen.state = state
        rng.random(2 * used)  # as if exactly the candidates used had been drawn
    return pts


def sample_scenario(
    rng: np.random.Generator | int | None,
    params: ArenaParams | None = None,
    n_agents: int | None = None,
    method: str = "auto",
    max_attempts: int = 100_000,
) -> Scenario:
    """Draw one random trial (paper Sec. V): starts and goals uniform in |p| <= R0 - r0.

    Args:
        rng: a numpy Generator or a seed.
        params: arena parameters (defaults to the paper's).
        n_agents: number of agents (defaults to ``params.n_agents``).
        method: ``"joint"`` (redraw all agents until none overlap; exact), ``"sequential"``
            (redraw one agent at a time), or ``"auto"`` (joint for N <= 8, else sequential).
        max_attempts: bound on redraws before a ValueError.
    """
    params = params or ArenaParams()
    n = params.n_agents if n_agents is None else int(n_agents)
    check_fits(n, params)
    if max_attempts < 1:
        raise ValueError(f"max_attempts must be >= 1, got {max_attempts!r}")
    if method == "auto":
        method = "joint" if n <= 8 else "sequential"
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    starts = _sample_positions(gen, n, params, method, max_attempts)
    goals = _sample_positions(gen, n, params, method, max_attempts)
    return Scenario(starts, goals)


def sample_trials(
    n_trials: int,
    seed: int = 0,
    params: ArenaParams | None = None,
    n_agents: int | None = None,
    method: str = "auto",
) -> list[Scenario]:
    """The Monte Carlo trial set: ``n_trials`` scenarios drawn from one seeded generator.

    Trial k depends only on (seed, k): each trial has its own child generator, so the first
    k trials are the same whatever ``n_trials`` is.
    """
    if n_trials < 0:
        raise ValueError(f"n_trials must be >= 0, got {n_trials!r}")
    seqs = np.random.SeedSequence(seed).spawn(n_trials)
    return [sample_scenario(np.random.default_rng(s), params, n_agents, method) for s in seqs]


# ----- the paper's named scenarios ------------------------------------------------------------
def fig4_df_crossing() -> Scenario:
    """Paper Fig. 4: two agents crossing paths at right angles (slightly off centre).

    Under the Decentralized Follower both agents brake, then both optimistically accelerate and
    collide (h_min ~ -1 with the paper's parameters); Centralized and PCCA stay safe.
    """
    return Scenario(
        starts=np.array([[-8.0, 0.0], [-0.5, -8.0]]),
        goals=np.array([[8.0, 0.0], [0.5, 8.0]]),
        name="fig4",
    )


def fig5_dr_stationary() -> Scenario:
    """Paper Fig. 5: two agents pass a stationary one (agent 0, start = goal = origin) from
    opposite directions. Under the Decentralized Reciprocal the middle agent's QP turns
    infeasible; its expected half of the avoidance never comes and collisions follow.
    Centralized and PCCA stay safe.
    """
    return Scenario(
        starts=np.array([[0.0, 0.0], [-8.0, 0.5], [8.0, -0.5]]),
        goals=np.array([[0.0, 0.0], [8.0, 0.5], [-8.0, -0.5]]),
        name="fig5",
    )
