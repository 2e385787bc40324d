"""The arena's construction: arguments, arena scaling, the action bound, spaces, action checks."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from cbf_marl.limits import check_float32_safe, check_memory, largest_fitting
from cbf_marl.params import ArenaParams, scaled_params
from cbf_marl.scenarios import Scenario, check_fits

#: The env's default per-component acceleration bound a_max (m/s^2), measured by
#: ``python benchmarks/action_bound.py``: the paper's LQR can ask for at most
#: k_p * 2 (R0 - r0) = 0.447 * 18 = 8.05 (at rest, goal diametrically opposite) and asks for at
#: most 7.82 on the 100 Table I trials, as do Central, CCS2 and both PCCA; a CBF shield under a
#: random nominal drawn from the box asks for at most ~12 (0.3-0.4 % of components clipped, no
#: contact). 10 keeps the LQR and the good filters unclipped, and a library that rescales
#: [-1, 1] onto the box produces accelerations of the size the task needs. The Monte Carlo does
#: not use it: it clips at ``ArenaParams.max_accel`` (1e6, unbounded in effect; DF/DR's
#: least-infeasible points ask for up to 152), so Tables I/II are unchanged.
DEFAULT_MAX_ACCEL = 10.0

#: the largest nominal acceleration component the shield filters (m/s^2; the Monte Carlo's
#: ``ArenaParams.max_accel``). Beyond it the QP's rows are ill-conditioned against the cost
#: (measured, issue 20 item 8: PCCA reports every QP infeasible and brakes from |u_0| = 1e20 on,
#: Centralized from 1e15), so such a nominal is refused with a ValueError naming the agents.
#: Between the action box (±max_accel) and this the nominal is filtered as given and the env
#: clips the filter's output (``filter_u_safe`` is before that clip); give nominals in the box.
MAX_NOMINAL = 1e6

#: Random starts and goals need N r0^2 <= this * R0^2: the sequential sampler places 15, 30 or
#: 50 agents reliably at 0.42 and fails at 0.47-0.5 (random sequential adsorption jams near 0.55).
MAX_RANDOM_DENSITY = 0.4


def _check_radius(arena_radius: object) -> float:
    if (
        isinstance(arena_radius, bool)
        or not isinstance(arena_radius, (int, float, np.integer, np.floating))
        or not math.isfinite(arena_radius)
    ):
        raise ValueError(f"arena_radius must be a finite number, got {arena_radius!r}")
    check_float32_safe("arena_radius", float(arena_radius))
    return float(arena_radius)


def _check_type(value: object, kind: type, name: str) -> None:
    if value is not None and not isinstance(value, kind):
        raise ValueError(f"{name} must be a {kind.__name__} or None, got {type(value).__name__}")


def env_params(
    params: ArenaParams | None,
    n_agents: int | None,
    scenario: Scenario | None,
    arena_radius: float | None,
) -> ArenaParams:
    """The env's :class:`ArenaParams` from its constructor arguments (see ArenaEnv's docstring).

    ``n_agents`` different from ``params.n_agents`` scales the arena to the paper's density
    (:func:`cbf_marl.params.scaled_params`); ``arena_radius`` overrides the radius; without
    ``params`` and ``n_agents`` a fixed ``scenario`` sets the number of agents.
    """
    _check_type(params, ArenaParams, "params")
    _check_type(scenario, Scenario, "scenario")
    if n_agents is None and params is None and scenario is not None:
        n_agents = scenario.n_agents
    base = params or ArenaParams()
    prm = base
    radius = None if arena_radius is None else _check_radius(arena_radius)
    if n_agents is not None:
        if isinstance(n_agents, bool) or not isinstance(n_agents, (int, np.integer)):
            raise ValueError(f"n_agents must be an integer, got {n_agents!r}")
        if n_agents < 1:
            raise ValueError(f"n_agents must be >= 1, got {n_agents!r}")
        check_env_size(int(n_agents))
        if int(n_agents) != base.n_agents:
            prm = scaled_params(int(n_agents), base, radius)
    if radius is not None:
        prm = dataclasses.replace(prm, arena_radius=radius)
    check_fits(prm.n_agents, prm)
    return prm


def check_random_fits(params: ArenaParams) -> None:
    """Raise a ValueError naming ``arena_radius`` when random starts cannot be drawn quickly."""
    n, r0, R0 = params.n_agents, params.agent_radius, params.arena_radius
    if n * r0 * r0 > MAX_RANDOM_DENSITY * R0 * R0:
        need = math.sqrt(n * r0 * r0 / MAX_RANDOM_DENSITY)
        raise ValueError(
            f"arena_radius={R0:g} is too small for random starts of n_agents={n} agents of "
            f"radius {r0:g}: use arena_radius >= {need:.2f} (or omit it to scale the arena)"
        )


def check_max_cycles(max_cycles: object) -> int:
    """``max_cycles`` as an int >= 1, or a ValueError naming it."""
    if isinstance(max_cycles, bool) or not isinstance(max_cycles, (int, np.integer)):
        raise ValueError(f"max_cycles must be an integer, got {max_cycles!r}")
    if max_cycles < 1:
        raise ValueError(f"max_cycles must be >= 1, got {max_cycles!r}")
    return int(max_cycles)


def check_max_accel(max_accel: object) -> float:
    """``max_accel`` (None: :data:`DEFAULT_MAX_ACCEL`) as a finite float > 0, or a ValueError."""
    if max_accel is None:
        return DEFAULT_MAX_ACCEL
    if (
        isinstance(max_accel, bool)
        or not isinstance(max_accel, (int, float, np.integer, np.floating))
        or not 0 < max_accel < math.inf
    ):
        raise ValueError(f"max_accel must be a finite number > 0, got {max_accel!r}")
    check_float32_safe("max_accel", float(max_accel))
    return float(max_accel)


def env_memory_bytes(n_agents: int, observed_obstacles: int = 0) -> float:
    """Estimated bytes of an arena of ``n_agents``: per agent a float32 Box (low, high) and an
    observation of obs_dim = 6 + 6 (N - 1) + 3 M entries (and a float64 working copy), the
    others' index N (N - 1), and the pair terms of the N (N - 1) / 2 pairs (about 8 float64
    arrays)."""
    n = float(n_agents)
    obs_dim = 6 + 6 * (n - 1) + 3 * observed_obstacles
    return n * obs_dim * (4 * 2 + 4 + 8) + 8 * n * (n - 1) + 64 * n * (n - 1) / 2


def check_env_size(n_agents: int, observed_obstacles: int = 0) -> None:
    """ValueError naming ``n_agents`` when the arena would not fit in memory (before any
    allocation; issue 20 item 7)."""
    need = env_memory_bytes(n_agents, observed_obstacles)
    if need > 1e8:  # only then is it worth reading /proc/meminfo
        check_memory(
            f"n_agents={n_agents} (observations of 6 + 6 (N - 1) entries per agent, "
            "N (N - 1) / 2 pairs)",
            need,
            largest_fitting(lambda k: env_memory_bytes(k, observed_obstacles), 1, n_agents),
        )


def check_scenario(scenario: Scenario, params: ArenaParams, what: str) -> None:
    """Raise a ValueError naming ``what`` unless ``scenario`` fits the arena of ``params``."""
    if not isinstance(scenario, Scenario):
        raise ValueError(f"{what} must be a Scenario, got {type(scenario).__name__}")
    if scenario.n_agents != params.n_agents:
        raise ValueError(
            f"{what} has {scenario.n_agents} agents but the env has n_agents={params.n_agents}"
        )
    try:
        scenario.validate(params)
    except ValueError as exc:
        raise ValueError(f"{what} does not fit the arena: {exc}") from None


def build_spaces(
    params: ArenaParams, max_accel: float, observed_obstacles: int, agents: list[str]
) -> tuple[int, dict[str, Any], dict[str, Any], spaces.Box]:
    """``(obs_dim, observation spaces, action spaces, state space)`` of the arena (docs/env.md).

    One space object per agent, so that each agent's space seeds independently.
    """
    n = params.n_agents
    m = n - 1
    obs_dim = 6 + 6 * m + 3 * observed_obstacles
    a_max = np.float32(max_accel)
    # float32 rounding is monotone: float32(g) <= float32(R0 - r0 + tol) for valid goals
    g_max = np.float32(params.wall_radius + 1e-9)  # Scenario.validate's tolerance
    low = np.full(obs_dim, -np.inf, dtype=np.float32)
    high = np.full(obs_dim, np.inf, dtype=np.float32)
    low[4:6], high[4:6] = -g_max, g_max
    low[6 + 4 * m : 6 + 6 * m], high[6 + 4 * m : 6 + 6 * m] = -a_max, a_max
    low[6 + 6 * m + 2 :: 3] = 0.0  # the observed obstacles' radii
    obs_spaces = {a: spaces.Box(low, high, (obs_dim,), np.float32) for a in agents}
    act_spaces = {a: spaces.Box(-a_max, a_max, (2,), np.float32) for a in agents}
    s_low = np.tile(np.array([-np.inf] * 4 + [-g_max] * 2 + [-a_max] * 2, np.float32), n)
    state_space: spaces.Box = spaces.Box(s_low, -s_low, (8 * n,), np.float32)
    return obs_dim, obs_spaces, act_spaces, state_space


def actions_to_array(
    actions: object, names: list[str], live: list[str], index: dict[str, int]
) -> NDArray[np.float64]:
    """An actions dict (agent name -> (2,) acceleration) as an (N, 2) array, in ``names`` order.

    Raises ValueError naming unknown or missing agents and malformed actions; not clipped.
    """
    if not isinstance(actions, dict):
        raise ValueError(
            f"actions must be a dict of agent name -> (2,) array, got {type(actions).__name__}"
        )
    n = len(names)
    if len(actions) != n or any(a not in index for a in actions):
        unknown = sorted(str(a) for a in actions if a not in index)
        missing = [a for a in live if a not in actions]
        parts = []
        if unknown:
            parts.append(f"unknown agents {unknown} (agents are {live})")
        if missing:
            parts.append(f"no action for live agents {missing}")
        raise ValueError("bad actions dict: " + "; ".join(parts))
    u = np.empty((n, 2))
    for i, name in enumerate(names):
        a = actions[name]
        if np.iscomplexobj(a):  # np.asarray(..., float64) would drop the imaginary part
            raise ValueError(f"action of {name} must be real, got the complex {a!r}")
        try:
            arr = np.asarray(a, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(
                f"action of {name} must be a numeric array of shape (2,), got {a!r}"
            ) from None
        if arr.shape != (2,):
            raise ValueError(f"action of {name} must have shape (2,), got {arr.shape}")
        u[i] = arr
    return u
