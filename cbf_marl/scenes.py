"""Named scenes: the paper's Figs. 4-5 and the classic liveness benchmarks of multi-robot
collision avoidance (issue 13), all as :class:`~cbf_marl.scenarios.Scenario` objects.

``named_scenario(name, n_agents=N, params=None, seed=0, jitter=None)``; ``params`` gives the
arena (default :func:`cbf_marl.params.scaled_params` (N): the paper's R0 = 11 for N <= 5, the
paper's density beyond). Centres live in the disc |p| <= R_w = R0 - r0.

* ``antipodal``: N agents evenly on the circle of radius 0.9 R_w, each to the opposite point.
  Every straight path goes through the centre: the symmetric deadlock test (N = 2 ... 24).
* ``swap``: two groups on the left and right arcs of that circle (within +-60 deg of the x axis)
  exchange sides, each agent to its mirror image (x -> -x): head-on pairs on parallel lines
  (N = 2 ... 16).
* ``doorway``: a wall of touching obstacles of radius 1 on the y axis, from the arena edge to a
  gap whose free width between the obstacle surfaces is 1.5 agent diameters (6 = 3 r0:
  narrower than two agents side by side); half the agents start left of the wall, half right,
  and each goes to its point reflection -p, so that every straight path runs through the door's
  centre: the gridlock test (N = 2 ... 8).
* ``crossing``: four streams (from west, south, east, north) of ceil(N/4) agents in a line, 5
  apart, each stream through the centre to the mirror side: the four-way intersection (N = 4
  ... 16).
* ``obstacles``: ``n_obstacles`` (default 4) non-overlapping random obstacles, radius uniform in
  [0.5, 1.5], centres uniform in |c| <= 0.6 R_w, then random starts and goals (uniform in the
  arena, rejecting overlaps with agents and obstacles), all from ``seed`` (N = 1 ... 8).

Perturbations: the exact symmetric scenes are measure-zero special cases (an exactly head-on
pair has an exactly symmetric, deadlocked CBF solution). Every start and goal of ``antipodal``,
``swap``, ``doorway`` and ``crossing`` is therefore moved by an independent uniform random
displacement in a disc of radius ``jitter`` (default :data:`DEFAULT_JITTER` = 0.1, i.e. 5 % of
r0), seeded by ``seed``; ``jitter=0`` gives the exact scene. ``cbf-marl table --scene NAME``
draws trial k's perturbation from the k-th child of ``SeedSequence(seed)``.
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cbf_marl.params import ArenaParams, scaled_params
from cbf_marl.policies.path import segments_clear
from cbf_marl.scenarios import Scenario, fig4_df_crossing, fig5_dr_stationary

FloatArray = NDArray[np.float64]

#: radius of the disc of each start/goal's random displacement in the symmetric scenes
DEFAULT_JITTER = 0.1
#: the doorway's free width between the obstacle surfaces, in agent diameters (< 2)
DOOR_WIDTH_DIAMETERS = 1.5
#: radius of the obstacles that make the doorway's wall
DOOR_OBSTACLE_RADIUS = 1.0
#: fraction of R_w = R0 - r0 of the antipodal / swap circle
RING_FRACTION = 0.9
#: spacing of the agents of one crossing stream
STREAM_SPACING = 5.0

#: obstacles of ``obstacles_dense`` in the N = 8 arena (scaled with the arena's area)
DENSE_OBSTACLES = 8
#: the N each benchmark scene supports with the default arena (scaled_params(N)), inclusive
SCENE_N_RANGE: dict[str, tuple[int, int]] = {
    "antipodal": (2, 24),
    "swap": (2, 16),
    "doorway": (2, 16),
    "crossing": (4, 16),
    "obstacles": (1, 16),
    "obstacles_dense": (1, 16),
}


def _ring(n: int, radius: float, phase: float = 0.0) -> FloatArray:
    th = phase + 2.0 * np.pi * np.arange(n) / n
    return radius * np.column_stack([np.cos(th), np.sin(th)])


def antipodal(n: int, params: ArenaParams, rng: np.random.Generator) -> Scenario:
    starts = _ring(n, RING_FRACTION * params.wall_radius)
    return Scenario(starts, -starts, name="antipodal")


def _arcs(n: int, radius: float) -> FloatArray:
    """ceil(n/2) points on the left arc, floor(n/2) on the right, within +-60 deg of the axis."""
    left, right = (n + 1) // 2, n // 2
    out = []
    for k, centre in ((left, np.pi), (right, 0.0)):
        if k == 0:
            continue
        th = centre + (np.linspace(-1.0, 1.0, k) * np.pi / 3.0 if k > 1 else np.zeros(1))
        out.append(radius * np.column_stack([np.cos(th), np.sin(th)]))
    return np.concatenate(out)


def swap(n: int, params: ArenaParams, rng: np.random.Generator) -> Scenario:
    starts = _arcs(n, RING_FRACTION * params.wall_radius)
    return Scenario(starts, starts * np.array([-1.0, 1.0]), name="swap")


def door_obstacles(
    params: ArenaParams,
    width: float = DOOR_WIDTH_DIAMETERS,
    angle: float = 0.0,
    offset: float = 0.0,
) -> FloatArray:
    """The doorway's wall: touching obstacles from the gap to the arena edge.

    The wall is the y axis rotated by ``angle`` (degrees) about the origin, the door's centre
    ``offset`` along it, its free width ``width`` agent diameters.
    """
    rho = DOOR_OBSTACLE_RADIUS
    half_gap = 0.5 * width * 2.0 * params.agent_radius
    ys = []
    for sign in (1.0, -1.0):
        y = offset + sign * (half_gap + rho)
        while abs(y) - rho < params.arena_radius:
            ys.append(y)
            y += sign * 2.0 * rho
    ys = sorted(ys)
    th = math.radians(angle)
    along = np.array([-math.sin(th), math.cos(th)])  # the rotated y axis
    pts = np.array(ys)[:, None] * along
    return np.column_stack([pts, np.full(len(ys), rho)])


def doorway(
    n: int,
    params: ArenaParams,
    rng: np.random.Generator,
    width: float = DOOR_WIDTH_DIAMETERS,
    angle: float = 0.0,
    offset: float = 0.0,
) -> Scenario:
    """Half the agents on each side of a wall with one door (module docstring); ``width`` (in
    agent diameters), ``angle`` (degrees) and ``offset`` (along the wall) move the door; the
    agents stand in columns 2 r0 + 1 apart, facing the door, and each goes to its mirror image
    through the wall's line about the door (with the defaults: -p)."""
    Rw, r0 = params.wall_radius, params.agent_radius
    if not (math.isfinite(width) and 1.0 < width):
        raise ValueError(f"doorway: width must be > 1 agent diameter, got {width!r}")
    left, right = (n + 1) // 2, n // 2
    spacing = 2.0 * r0 + 1.0
    x_first = r0 + DOOR_OBSTACLE_RADIUS + 1.0  # the column nearest the wall, at the least

    def fits(rows: int, count: int) -> float:
        """Room left behind the last column of ``count`` agents in columns of ``rows``."""
        cols = -(-count // rows)
        ymax = (rows - 1) / 2.0 * spacing + 0.5
        return math.sqrt(max(Rw**2 - ymax**2, 0.0)) - 0.5 - (x_first + (cols - 1) * spacing)

    th = math.radians(angle)
    rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    door = offset * (rot @ np.array([0.0, 1.0]))

    def layout(rows: int, room: float) -> FloatArray:
        starts = []
        for count, sgn in ((left, -1.0), (right, 1.0)):
            for k in range(count):
                col, row = divmod(k, rows)
                in_col = min(rows, count - col * rows)
                y = (row - (in_col - 1) / 2.0) * spacing
                x = sgn * (x_first + room + col * spacing)
                starts.append((x, y if sgn < 0 else -y))
        return np.array(starts, dtype=float).reshape(-1, 2)

    def inside(local: FloatArray) -> bool:
        far = max(np.max(np.linalg.norm(local @ rot.T + door, axis=1)),
                  np.max(np.linalg.norm(-local @ rot.T + door, axis=1)))
        return bool(far <= Rw - 0.15)  # room for the seeded jitter (0.1)

    # the agents of a side in columns (x back from the wall) of up to ``rows`` agents along it,
    # the longest columns that fit, pushed back as far as the arena allows (the paper's layout:
    # one column of N/2 for N <= 8); an angled or off-centre door: as far back as still fits
    local = None
    for rows in range(max(left, 1), 0, -1):
        room = fits(rows, max(left, 1))
        while room >= 0.0 and not inside(layout(rows, room)):
            room -= 0.1
        if room >= 0.0:
            local = layout(rows, room)
            break
    if local is None:
        raise ValueError(
            f"doorway: {n} agents do not fit the arena of radius {params.arena_radius:g} "
            f"with a door at offset {offset:g}"
        )
    starts_w = local @ rot.T + door
    goals_w = (-local) @ rot.T + door  # the point reflection about the door's centre
    return Scenario(starts_w, goals_w, name="doorway",
                    obstacles=door_obstacles(params, width, angle, offset))


def crossing(n: int, params: ArenaParams, rng: np.random.Generator) -> Scenario:
    """Four streams through the centre (module docstring); beyond 12 agents each stream has
    two lanes 2 r0 + 0.4 apart (one lane of ceil(N/4) agents does not fit the arena)."""
    lanes = 2 if n > 12 else 1
    per = math.ceil(n / (4 * lanes))
    spacing = STREAM_SPACING
    apart = 2.0 * params.agent_radius + 0.5
    if per > 2:  # long streams: closer (at least 2 r0 + 0.2: the jitter), so that they fit
        apart = 2.0 * params.agent_radius + 0.2
        room = params.wall_radius - 0.5 - apart / math.sqrt(2.0)
        spacing = max(min(STREAM_SPACING, room / (per - 1)), apart)
    lane = 0.5 * (2.0 * params.agent_radius + 0.4) if lanes == 2 else 0.0
    d0 = params.wall_radius - 0.5 - spacing * (per - 1)
    if lanes == 2:
        d0 = math.sqrt(max((params.wall_radius - 0.5) ** 2 - lane**2, 0.0)) - spacing * (per - 1)
    if (d0 - lane) * math.sqrt(2.0) < apart - 1e-9:  # the streams' heads apart
        raise ValueError(
            f"crossing: {n} agents do not fit the arena of radius {params.arena_radius:g}"
        )
    starts, goals = [], []
    for k in range(n):
        stream, pos = k % 4, k // 4
        side, pos = (pos % lanes, pos // lanes)
        th = stream * np.pi / 2.0  # 0: from the west heading east, then south, east, north
        d = np.array([math.cos(th), math.sin(th)])
        off = (lane if side == 0 else -lane) * np.array([-d[1], d[0]]) if lanes == 2 else 0.0
        dist = d0 + spacing * pos
        starts.append(-dist * d + off)
        goals.append(dist * d + off)
    return Scenario(np.array(starts), np.array(goals), name="crossing")


def random_obstacles(
    n: int,
    params: ArenaParams,
    rng: np.random.Generator,
    n_obstacles: int = 4,
    blocked: bool = False,
    name: str = "obstacles",
) -> Scenario:
    """Random obstacles, then random starts and goals (module docstring); ``blocked=True``
    redraws each agent's goal until the straight segment from its start meets an obstacle
    inflated by r0 (every straight path blocked)."""
    if isinstance(n_obstacles, bool) or not isinstance(n_obstacles, int) or n_obstacles < 0:
        raise ValueError(f"obstacles: n_obstacles must be an integer >= 0, got {n_obstacles!r}")
    Rw, r0 = params.wall_radius, params.agent_radius
    obst: list[list[float]] = []
    for _ in range(10_000):
        if len(obst) == n_obstacles:
            break
        rad = 0.6 * Rw * math.sqrt(rng.random())
        th = 2.0 * np.pi * rng.random()
        rho = rng.uniform(0.5, 1.5)
        c = (rad * math.cos(th), rad * math.sin(th))
        if all(math.dist(c, o[:2]) >= rho + o[2] for o in obst):
            obst.append([c[0], c[1], rho])
    obstacles = np.array(obst).reshape(-1, 3)

    def draw(pts: list[FloatArray], ok: Callable[[FloatArray], bool]) -> FloatArray:
        for _ in range(100_000):
            q = Rw * math.sqrt(rng.random()) * np.array(_unit(rng))
            ok_agents = all(np.linalg.norm(q - p) >= 2.0 * r0 for p in pts)
            ok_obst = all(np.linalg.norm(q - o[:2]) >= r0 + o[2] + 0.5 for o in obstacles)
            if ok_agents and ok_obst and ok(q):
                return q
        raise ValueError(f"{name}: could not place {n} agents in the arena"
                         + (" with every straight path blocked" if blocked else ""))

    starts: list[FloatArray] = []
    for _ in range(n):
        starts.append(draw(starts, lambda q: True))
    goals: list[FloatArray] = []
    if blocked:
        if len(obstacles) == 0:
            raise ValueError(f"{name}: blocked=True needs n_obstacles >= 1")
        radii = obstacles[:, 2] + r0
        for i in range(n):

            def hidden(q: FloatArray, s_i: FloatArray = starts[i]) -> bool:
                return not segments_clear(s_i[None], q[None], obstacles[:, :2], radii)[0]

            goals.append(draw(goals, hidden))
    else:
        for _ in range(n):
            goals.append(draw(goals, lambda q: True))
    return Scenario(np.array(starts), np.array(goals), name=name, obstacles=obstacles)


def _unit(rng: np.random.Generator) -> tuple[float, float]:
    th = 2.0 * np.pi * rng.random()
    return math.cos(th), math.sin(th)


def dense_obstacles(
    n: int, params: ArenaParams, rng: np.random.Generator, blocked: bool = False
) -> Scenario:
    """``obstacles`` at the higher density: :data:`DENSE_OBSTACLES` obstacles in the N = 8
    arena, scaled with the arena's area (module docstring)."""
    ref = scaled_params(8).wall_radius
    k = max(1, round(DENSE_OBSTACLES * (params.wall_radius / ref) ** 2))
    return random_obstacles(n, params, rng, n_obstacles=k, blocked=blocked,
                            name="obstacles_dense")


SceneBuilder = Callable[..., Scenario]

#: the benchmark scenes (module docstring); each takes (n_agents, params, rng)
SCENES: dict[str, SceneBuilder] = {
    "antipodal": antipodal,
    "swap": swap,
    "doorway": doorway,
    "crossing": crossing,
    "obstacles": random_obstacles,
    "obstacles_dense": dense_obstacles,
}
#: scenes whose starts and goals are jittered (module docstring)
SYMMETRIC_SCENES: tuple[str, ...] = ("antipodal", "swap", "doorway", "crossing")

#: the paper's fixed scenes (any n_agents, params, seed are ignored)
PAPER_SCENES: dict[str, Callable[[], Scenario]] = {
    "fig4": fig4_df_crossing,
    "fig5": fig5_dr_stationary,
}

#: every name :func:`named_scenario` knows
NAMED_SCENARIOS: tuple[str, ...] = (*PAPER_SCENES, *SCENES)


def named_scenario(
    name: str,
    n_agents: int | None = None,
    params: ArenaParams | None = None,
    seed: int | np.random.SeedSequence | None = 0,
    jitter: float | None = None,
    **options: Any,
) -> Scenario:
    """A named scene (module docstring), validated against its arena.

    Args:
        name: ``"fig4"``, ``"fig5"`` (the paper's, fixed) or a benchmark scene of :data:`SCENES`.
        n_agents: agents (default: 8 for the benchmark scenes); must lie in
            :data:`SCENE_N_RANGE`.
        params: arena (default ``scaled_params(n_agents)``).
        seed: seed (or SeedSequence) of the perturbation and of the random obstacles.
        jitter: radius of the start/goal perturbation of the symmetric scenes (default 0.1).
        **options: the scene builder's layout options: ``doorway`` ``width`` (agent diameters),
            ``angle`` (degrees), ``offset``; ``obstacles`` ``n_obstacles``, ``blocked``;
            ``obstacles_dense`` ``blocked``.

    Raises:
        ValueError: unknown name, N out of range, jitter < 0, or a scene that does not fit.
    """
    if name in PAPER_SCENES:
        return PAPER_SCENES[name]()
    if name not in SCENES:
        raise ValueError(
            f"unknown scenario {name!r}; known scenarios: {', '.join(NAMED_SCENARIOS)}"
        )
    n = 8 if n_agents is None else n_agents
    lo, hi = SCENE_N_RANGE[name]
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not lo <= n <= hi:
        raise ValueError(f"n_agents for scene {name!r} must be an integer in {lo}..{hi}, got {n!r}")
    if params is None:
        params = scaled_params(int(n))
    if jitter is not None and name not in SYMMETRIC_SCENES and float(jitter) != 0.0:
        raise ValueError(
            f"scene {name!r} takes no jitter (its trials are random draws; jittered scenes: "
            f"{', '.join(SYMMETRIC_SCENES)}), got {jitter!r}"
        )
    jitter = DEFAULT_JITTER if jitter is None else float(jitter)
    if not (math.isfinite(jitter) and 0.0 <= jitter <= params.agent_radius):
        raise ValueError(f"jitter must be in [0, r0 = {params.agent_radius:g}], got {jitter!r}")
    rng = np.random.default_rng(seed)
    builder = SCENES[name]
    accepted = set(inspect.signature(builder).parameters) - {"n", "params", "rng", "name"}
    unknown = sorted(set(options) - accepted)
    if unknown:
        raise ValueError(
            f"scene {name!r} has no option {unknown[0]!r}; its options: "
            f"{', '.join(sorted(accepted)) or 'none'}"
        )
    sc = builder(int(n), params, rng, **options)
    if name in SYMMETRIC_SCENES and jitter > 0.0:
        shift = [
            jitter * np.sqrt(rng.random((n, 1))) * np.column_stack(_unit_many(rng, n))
            for _ in range(2)
        ]
        sc = Scenario(
            sc.starts + shift[0], sc.goals + shift[1], name=sc.name, obstacles=sc.obstacles
        )
    # the scene carries its arena: run_trial(policy, named_scenario(...)) needs no params
    try:
        return replace(sc, arena_radius=params.arena_radius).validate(params)
    except ValueError as exc:
        if not jitter:
            raise
        raise ValueError(
            f"jitter={jitter:g} does not fit scene {name!r} with n_agents={n} ({exc}); use a "
            "smaller jitter"
        ) from None


def _unit_many(rng: np.random.Generator, n: int) -> tuple[FloatArray, FloatArray]:
    th = 2.0 * np.pi * rng.random(n)
    return np.cos(th), np.sin(th)


def scene_trials(
    name: str,
    n_trials: int,
    seed: int = 0,
    params: ArenaParams | None = None,
    n_agents: int | None = None,
    jitter: float | None = None,
    **options: Any,
) -> list[Scenario]:
    """Trial k of a scene table: ``named_scenario`` seeded by the k-th child of seed."""
    if n_trials < 0:
        raise ValueError(f"n_trials must be >= 0, got {n_trials!r}")
    seqs = np.random.SeedSequence(seed).spawn(n_trials)
    return [named_scenario(name, n_agents, params, s, jitter, **options) for s in seqs]
