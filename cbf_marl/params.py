"""Simulation and controller parameters: one frozen object with the paper's Sec. V defaults.

Variants are made with :func:`dataclasses.replace`; derived values (``r``, ``lambda1``,
``max_cycles`` ...) are properties so they never go stale when a field is overridden.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

from cbf_marl.limits import check_float32_safe

#: fields that may be +inf (meaning "no bound")
_MAY_BE_INF = ("lqr_max_speed",)
#: fields that may be None (meaning "the same as another field", see the docstring)
_MAY_BE_NONE = ("lqr_qv",)


@dataclass(frozen=True)
class ArenaParams:
    """Parameters of the arena, the agents and the CBF constraints (paper Sec. III and V).

    Attributes:
        n_agents: number of agents N_a (paper: 5).
        agent_radius: r0, radius of each circular agent (paper: 2).
        arena_radius: R0, radius of the enclosing circle, a soft barrier (paper: 11).
        dt: controller sample time Delta T in seconds (paper: 0.05).
        horizon: simulated time per trial in seconds (paper: 100).
        l0, l1: coefficients of the second-order barrier dynamics
            ``h'' + l1 h' + l0 h >= 0`` (eq. r2_barrier); need ``l1**2 >= 4 l0`` (paper: 6, 5).
        lqr_q: LQR state weight q, Q = q I4 (paper: 0.2); with ``lqr_qv`` set, the position
            weight q_p of Q = diag(q_p, q_p, q_v, q_v).
        lqr_qv: the LQR's velocity weight q_v (the *two-weight* LQR, not the paper's). None
            (default): q_v = ``lqr_q``, i.e. Q = q I4, the paper's LQR bit for bit. Per axis
            k_p = sqrt(q_p / r), k_v = sqrt(q_v / r + 2 sqrt(q_p / r))
            (:func:`cbf_marl.policies.nominal.lqr_gain`).
        lqr_r: LQR input weight, R = r I2 (paper: 1).
        goal_pos_tol: converged when within this distance of the goal (paper: 0.1).
        goal_vel_tol: ... and slower than this speed (paper: 0.1).
        barrier_margin: m >= 0 added to r^2: r^2 = (2 r0)^2 + m (Table II uses |h_min| of Table I).
        wall_weight: rho, the quadratic penalty on the arena-wall slack (our choice, see barriers).
        max_accel: per-component bound on the applied acceleration in the Monte Carlo
            (:func:`cbf_marl.montecarlo.run_trial`). The paper has no limit, so the default 1e6
            changes none of its rows (a bound of 30 changed DF's Table I h_min; docs/deviations.md,
            "Acceleration bound"). The env's action box is its own ``max_accel`` argument
            (default ``cbf_marl.envs.setup.DEFAULT_MAX_ACCEL`` = 10).
        lqr_max_speed: v_max > 0 bounds the LQR nominal's approach speed: its position error
            p - g is clipped to the norm (k_v / k_p) v_max, so that from rest it drives at most
            v_max (:class:`cbf_marl.policies.nominal.LQR`). Default ``inf`` (the only field that
            may be infinite): the paper's LQR, bit for bit. At paper density the arena grows as
            sqrt(N) and the plain LQR's speed with it (docs/scale.md, "Large N").
    """

    n_agents: int = 5
    agent_radius: float = 2.0
    arena_radius: float = 11.0
    dt: float = 0.05
    horizon: float = 100.0
    l0: float = 6.0
    l1: float = 5.0
    lqr_q: float = 0.2
    lqr_r: float = 1.0
    goal_pos_tol: float = 0.1
    goal_vel_tol: float = 0.1
    barrier_margin: float = 0.0
    wall_weight: float = 1000.0
    max_accel: float = 1e6
    lqr_max_speed: float = math.inf
    lqr_qv: float | None = None

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if v is None and f.name in _MAY_BE_NONE:
                continue
            if f.type in ("int",):
                if isinstance(v, bool) or not isinstance(v, int):
                    raise ValueError(f"{f.name} must be an integer, got {v!r}")
            else:
                if isinstance(v, bool) or not isinstance(v, (int, float)):
                    raise ValueError(f"{f.name} must be a real number, got {v!r}")
                if not math.isfinite(v) and not (f.name in _MAY_BE_INF and v == math.inf):
                    raise ValueError(f"{f.name} must be finite, got {v!r}")
                check_float32_safe(f.name, v)
        positive = (
            "agent_radius",
            "arena_radius",
            "dt",
            "horizon",
            "l0",
            "l1",
            "lqr_q",
            "lqr_r",
            "goal_pos_tol",
            "goal_vel_tol",
            "wall_weight",
            "max_accel",
            "lqr_max_speed",
        )
        for name in positive:
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if self.lqr_qv is not None and self.lqr_qv <= 0:
            raise ValueError(f"lqr_qv must be > 0 (or None: lqr_q), got {self.lqr_qv!r}")
        if self.n_agents < 1:
            raise ValueError(f"n_agents must be >= 1, got {self.n_agents!r}")
        if self.barrier_margin < 0:
            raise ValueError(f"barrier_margin must be >= 0, got {self.barrier_margin!r}")
        if self.arena_radius <= self.agent_radius:
            raise ValueError(
                f"arena_radius must be > agent_radius ({self.agent_radius}), "
                f"got {self.arena_radius!r}"
            )
        if self.l1**2 < 4 * self.l0:
            raise ValueError(
                f"l1 must satisfy l1**2 >= 4*l0 so both roots of s^2 + l1 s + l0 are real "
                f"(eq. r2_barrier); got l0={self.l0}, l1={self.l1}"
            )
        if self.dt > self.horizon:
            raise ValueError(f"dt must be <= horizon ({self.horizon}), got {self.dt!r}")

    # ----- derived values -------------------------------------------------------------------
    @property
    def lqr_q_velocity(self) -> float:
        """q_v, the LQR's velocity weight in effect: ``lqr_qv``, or ``lqr_q`` when it is None."""
        return self.lqr_q if self.lqr_qv is None else self.lqr_qv

    @property
    def r_sq(self) -> float:
        """r^2 = (2 r0)^2 + m, the squared safe distance used in the barrier h_ij (eq. h_ij)."""
        return (2.0 * self.agent_radius) ** 2 + self.barrier_margin

    @property
    def r(self) -> float:
        """Safe center-to-center distance r >= 2 r0."""
        return math.sqrt(self.r_sq)

    @property
    def true_r_sq(self) -> float:
        """(2 r0)^2: h_min is always reported against the agents' true size."""
        return (2.0 * self.agent_radius) ** 2

    @property
    def wall_radius(self) -> float:
        """R0 - r0: the largest distance of an agent's centre from the arena centre."""
        return self.arena_radius - self.agent_radius

    @property
    def lambda1(self) -> float:
        """lambda_1 = (l1 + sqrt(l1^2 - 4 l0)) / 2, the larger root magnitude (Sec. II)."""
        return 0.5 * (self.l1 + math.sqrt(self.l1**2 - 4.0 * self.l0))

    @property
    def lambda2(self) -> float:
        """lambda_2 = (l1 - sqrt(l1^2 - 4 l0)) / 2."""
        return 0.5 * (self.l1 - math.sqrt(self.l1**2 - 4.0 * self.l0))

    @property
    def max_cycles(self) -> int:
        """Number of control steps in the horizon (paper: 100 s / 50 ms = 2000)."""
        return int(round(self.horizon / self.dt))


def scaled_arena_radius(n_agents: int, base: ArenaParams | None = None) -> float:
    """Arena radius that keeps the paper's agent density (N / R0^2) for ``n_agents`` agents.

    The free area per agent is kept: (R0 - r0)^2 / N is held at its N = 5 value.
    """
    base = base or ArenaParams()
    if n_agents < 1:
        raise ValueError(f"n_agents must be >= 1, got {n_agents!r}")
    inner = base.wall_radius * math.sqrt(n_agents / 5.0)
    return max(inner + base.agent_radius, base.arena_radius if n_agents <= 5 else 0.0)


def parse_param_overrides(
    items: list[str] | tuple[str, ...], forbidden: tuple[str, ...] = (), flag: str = "--param"
) -> dict[str, int | float]:
    """``KEY=VALUE`` strings -> ArenaParams field overrides, each VALUE converted to the field's
    type (``int`` or ``float``). Later items win. Raises ValueError (one line, naming the flag and
    the field) for a malformed item, an unknown or ``forbidden`` field, or a non-numeric value;
    range checks are ``ArenaParams``'s own, made when the overrides are applied."""
    types = {f.name: f.type for f in fields(ArenaParams)}
    out: dict[str, int | float] = {}
    for item in items:
        key, eq, text = item.partition("=")
        key, text = key.strip(), text.strip()
        if not eq or not key or not text:
            raise ValueError(f"{flag} needs KEY=VALUE, got {item!r}")
        if key not in types:
            raise ValueError(f"{flag} {key}: unknown ArenaParams field; known: {', '.join(types)}")
        if key in forbidden:
            raise ValueError(
                f"{flag} {key}: not settable here; allowed: "
                + ", ".join(k for k in types if k not in forbidden)
            )
        try:
            out[key] = int(text) if types[key] in ("int", int) else float(text)
        except ValueError:
            kind = "an integer" if types[key] in ("int", int) else "a real number"
            raise ValueError(f"{flag} {key}={text}: {key} must be {kind}") from None
    return out
def apply_param_overrides(
    params: ArenaParams,
    items: list[str] | tuple[str, ...],
    forbidden: tuple[str, ...] = (),
    flag: str = "--param",
) -> ArenaParams:
    """``params`` with the ``KEY=VALUE`` overrides of :func:`parse_param_overrides` applied;
    ArenaParams' own range errors are re-raised as one line naming ``flag``."""
    overrides = parse_param_overrides(items, forbidden=forbidden, flag=flag)
    try:
        return replace(params, **overrides)  # type: ignore[arg-type]
    except ValueError as exc:
        raise ValueError(f"{flag}: {exc}") from None


def scaled_params(
    n_agents: int, base: ArenaParams | None = None, arena_radius: float | None = None
) -> ArenaParams:
    """``base`` (paper defaults) with ``n_agents`` agents in an arena that keeps the paper's
    density: R0 = r0 + (R0_paper - r0) sqrt(N / 5) for N > 5, R0 = 11 for N <= 5
    (:func:`scaled_arena_radius`). ``arena_radius`` overrides the scaled radius.

    Every place that scales the arena with N uses this: ``cbf-marl table --n-agents``,
    ``cbf-marl bench``, the falsifier and the scale study.
    """
    base = base or ArenaParams()
    radius = scaled_arena_radius(n_agents, base) if arena_radius is None else arena_radius
    return replace(base, n_agents=n_agents, arena_radius=radius)
