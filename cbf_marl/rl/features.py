"""The shared policy's interface (pure numpy): observation features and action scaling.

:class:`RLSpec` describes it, and :func:`rl_features` is the *only* implementation of the
observation: the training env (:mod:`cbf_marl.rl.env`) and the nominal adapter
(:class:`cbf_marl.policies.rl.RLNominal`) both call it, so a model sees at test time exactly
what it saw in training.

Observation of agent i (``RLSpec.dim = 13 + 6 K`` floats, all O(1), clipped to ``±clip``):

| Index        | Feature                                              | Scale                     |
|--------------|------------------------------------------------------|---------------------------|
| 0:2          | goal offset e_i = g_i - p_i                          | / pos_scale               |
| 2:4          | e_i, fine: e_i / (fine_pos + |e_i|)                  | ~ e_i / fine_pos near goal|
| 4:6          | own velocity v_i                                     | / vel_scale               |
| 6:8          | v_i, fine: v_i / (fine_vel + |v_i|)                  | ~ v_i / fine_vel when slow|
| 8:10         | own position p_i (the wall's direction)              | / pos_scale               |
| 10           | distance to the arena wall, (R0 - r0) - |p_i|        | / pos_scale               |
| 11:13        | own last applied acceleration a_i (shows the shield) | / accel_scale             |
| 13 + 6k ...  | k-th nearest other agent, k = 0..K-1:                |                           |
|   +0         |   present (1) or padding (0)                         |                           |
|   +1:+3      |   relative position p_j - p_i                        | / pos_scale               |
|   +3:+5      |   relative velocity v_j - v_i                        | / vel_scale               |
|   +5         |   gap to contact, |p_j - p_i| - 2 r0                 | / pos_scale               |

Others are sorted by distance (nearest first), so the features do not depend on how the agents
are numbered. With fewer than K others the missing slots are padding (present 0, zeros, and the
gap of an agent across the arena, 2 R0 - 2 r0). The fine goal and velocity terms give the
policy resolution at the scale of the convergence tolerance (0.1) without blowing up far away.
No agent sees another agent's goal or nominal control.

Action: a normalized ``a_i`` in [-1, 1]^2; the nominal acceleration is
``u_0i = accel_scale * clip(a_i, -1, 1)``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cbf_marl.barriers import nearest_obstacles
from cbf_marl.params import ArenaParams

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class RLSpec:
    """The observation and action interface of a shared policy (module docstring).

    Attributes:
        k_neighbors: K, how many nearest other agents the policy observes.
        pos_scale: positions and distances are divided by this (m).
        vel_scale: velocities are divided by this (m/s).
        fine_pos: length scale of the fine goal-offset feature (m).
        fine_vel: speed scale of the fine velocity feature (m/s).
        accel_scale: nominal acceleration of a unit action (m/s^2), per component (of the
            residual when ``residual_q`` is set).
        clip: every feature is clipped to [-clip, clip].
        residual_q: None for a plain policy; else the policy is a *residual* on the LQR with
            Q = residual_q I4, R = I2: u_0i = u_LQR,i + gate_i accel_scale a_i
            (:func:`nominal_accel`).
        residual_qv: None: Q = residual_q I4; else the two-weight base LQR
            Q = diag(residual_q, residual_q, residual_qv, residual_qv) (the gains of
            :func:`lqr_axis_gains`; ``ArenaParams.lqr_qv``'s LQR). Needs ``residual_q``.
        residual_gate: the residual is scaled by gate_i = min(1, |e_i|^2 / residual_gate^2),
            so it vanishes near the goal, where the parking is the LQR's (m).
        residual_contact: None (off), or the contact gate's threshold eps (m^2, in units of
            h_ij = |p_j - p_i|^2 - (2 r0)^2): for every observed neighbour j (the K nearest)
            with h_ij < eps, the residual may not point into j; it is projected onto
            {r : (p_j - p_i) . r <= 0 for all such j} (:func:`contact_gate`). Only the
            residual is gated, never the LQR part, unless ``residual_contact_lqr``.
        residual_contact_lqr: the contact gate acts on the whole nominal u_0 = u_LQR +
            residual instead of the residual alone, so u_0 itself never pushes into a
            neighbour in contact (needs ``residual_contact``).
        residual_contact_off: in contact (some observed neighbour j with h_ij <
            ``residual_contact``) agent i's residual is zero, so its nominal there is the
            (gated) LQR's alone and cannot cancel the LQR's slide around j (needs
            ``residual_contact``).
        residual_park: None (off), or the park gate's radius (m): within it of the goal the
            residual's component pointing away from the goal is scaled by
            min(1, |v_i| / residual_park_speed), so a slow agent is never held off its goal
            by its own residual (:func:`park_gate`; at v_i = 0 the LQR's pull k_p e_i is the
            only radial term, so no rest point but the goal lies within the radius).
        residual_park_speed: the park gate's speed scale (m/s).
        k_obstacles: how many nearest static obstacles the policy observes (the map in the
            observation; 0: none, the observation of every earlier model). Per obstacle k,
            after the neighbours: (c_k - p_i) / pos_scale and the gap to its surface,
            (|c_k - p_i| - rho_k - r0) / pos_scale (padding: zeros and a gap of 2 R0).
        residual_base: the nominal the residual is added to: ``"lqr"`` (the LQR of
            ``residual_q``) or ``"path"`` (:class:`cbf_marl.policies.path.PathNominal`, the
            arena's LQR along the shortest path around the obstacles; ``residual_q`` then only
            marks the policy as a residual and is not used).
    """

    k_neighbors: int = 4
    pos_scale: float = 10.0
    vel_scale: float = 5.0
    fine_pos: float = 0.1
    fine_vel: float = 0.1
    accel_scale: float = 5.0
    clip: float = 10.0
    residual_q: float | None = None
    residual_qv: float | None = None
    residual_gate: float = 0.3
    residual_contact: float | None = None
    residual_contact_lqr: bool = False
    residual_contact_off: bool = False
    residual_park: float | None = None
    residual_park_speed: float = 0.5
    k_obstacles: int = 0
    residual_base: str = "lqr"

    def __post_init__(self) -> None:
        for name in ("k_neighbors", "k_obstacles"):
            k = getattr(self, name)
            if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 0:
                raise ValueError(f"{name} must be an integer >= 0, got {k!r}")
        if self.residual_base not in RESIDUAL_BASES:
            raise ValueError(
                f"residual_base must be one of {', '.join(RESIDUAL_BASES)}, "
                f"got {self.residual_base!r}"
            )
        if self.residual_base != "lqr" and self.residual_q is None:
            raise ValueError("residual_base needs a residual policy (residual_q)")
        eps = self.residual_contact
        if eps is not None:
            if isinstance(eps, bool) or not isinstance(eps, (int, float)) or not eps >= 0:
                raise ValueError(f"residual_contact must be a number >= 0 or None, got {eps!r}")
            if not math.isfinite(eps):
                raise ValueError(f"residual_contact must be finite, got {eps!r}")
            if self.residual_q is None:
                raise ValueError("residual_contact needs a residual policy (residual_q)")
        for flag in ("residual_contact_lqr", "residual_contact_off"):
            if not isinstance(getattr(self, flag), (bool, np.bool_)):
                raise ValueError(f"{flag} must be True or False, got {getattr(self, flag)!r}")
            if getattr(self, flag) and eps is None:
                raise ValueError(f"{flag} needs residual_contact (the gate's threshold)")
        if self.residual_park is not None and self.residual_q is None:
            raise ValueError("residual_park needs a residual policy (residual_q)")
        if self.residual_qv is not None and self.residual_q is None:
            raise ValueError("residual_qv needs a residual policy (residual_q)")
        for f in dataclasses.fields(self):
            if f.name in (
                "k_neighbors", "k_obstacles", "residual_base", "residual_contact",
                "residual_contact_lqr", "residual_contact_off",
            ) or (
                f.name in ("residual_q", "residual_qv", "residual_park")
                and getattr(self, f.name) is None
            ):
                continue
            x = getattr(self, f.name)
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
                raise ValueError(f"{f.name} must be a finite number, got {x!r}")
            if x <= 0:
                raise ValueError(f"{f.name} must be > 0, got {x!r}")

    @property
    def dim(self) -> int:
        """Observation size per agent, 13 + 6 K (+ 3 k_obstacles)."""
        return OWN_DIM + NEIGHBOR_DIM * self.k_neighbors + OBSTACLE_DIM * self.k_obstacles

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RLSpec:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown RLSpec fields {unknown}")
        return cls(**d)


def parse_spec_fields(items: list[str], flag: str = "--set") -> dict[str, float | bool | None]:
    """``FIELD=VALUE`` items (``cbf-marl train --deploy-spec``, ``scripts/rl_respec.py --set``)
    as a dict: VALUE is a number, ``true``/``false`` or ``none``; FIELD must be an RLSpec
    field. Errors name ``flag``."""
    words = {"none": None, "true": True, "false": False}
    names = {f.name for f in dataclasses.fields(RLSpec)}
    out: dict[str, float | bool | None] = {}
    for item in items:
        key, eq, val = item.partition("=")
        key, v = key.strip(), val.strip().lower()
        if not eq:
            raise ValueError(f"{flag} needs FIELD=NUMBER|true|false|none, got {item!r}")
        if key in ("residual_base",):
            raise ValueError(f"{flag}: {key} cannot be set here (the base of the training env)")
        if key not in names:
            known = ", ".join(sorted(names))
            raise ValueError(f"{flag}: unknown RLSpec field {key!r}; known: {known}")
        try:
            out[key] = words[v] if v in words else float(v)
        except ValueError:
            raise ValueError(f"{flag} needs FIELD=NUMBER|true|false|none, got {item!r}") from None
    return out


#: features of the agent itself, and per observed neighbour (module docstring)
OWN_DIM = 13
NEIGHBOR_DIM = 6
OBSTACLE_DIM = 3

#: the nominals a residual policy can be added to (RLSpec.residual_base)
RESIDUAL_BASES = ("lqr", "path")


def rl_features(
    p: FloatArray,
    v: FloatArray,
    goals: FloatArray,
    a_prev: FloatArray,
    params: ArenaParams,
    spec: RLSpec | None = None,
    obstacles: FloatArray | None = None,
) -> NDArray[np.float32]:
    """Every agent's observation for the shared policy (module docstring), shape (N, spec.dim)
    (leading batch axes broadcast: (B, N, 2) arrays give (B, N, spec.dim), the same floats).

    Args:
        p, v: positions and velocities, shape (N, 2).
        goals: goal positions, shape (N, 2).
        a_prev: accelerations applied at the previous sample, shape (N, 2).
        params: the arena (``agent_radius``, ``arena_radius``).
        spec: the interface (default :class:`RLSpec()`).
        obstacles: the static obstacles (M, 3) rows (c_x, c_y, rho), observed when
            ``spec.k_obstacles`` > 0 (one map for the whole batch; default none; the vector
            env calls it per sub-env when the maps differ).
    """
    spec = spec or RLSpec()
    p = np.asarray(p, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    lead, n = p.shape[:-2], p.shape[-2]
    K = spec.k_neighbors
    ips, ivs = 1.0 / spec.pos_scale, 1.0 / spec.vel_scale
    e = np.asarray(goals, dtype=np.float64) - p
    e_norm = np.sqrt(np.einsum("...j,...j->...", e, e))[..., None]
    v_norm = np.sqrt(np.einsum("...j,...j->...", v, v))[..., None]
    p_norm = np.sqrt(np.einsum("...j,...j->...", p, p))[..., None]
    parts = [
        e * ips,
        e / (spec.fine_pos + e_norm),
        v * ivs,
        v / (spec.fine_vel + v_norm),
        p * ips,
        (params.wall_radius - p_norm) * ips,
        np.asarray(a_prev, dtype=np.float64) * (1.0 / spec.accel_scale),
    ]
    m = min(K, n - 1)
    contact = 2.0 * params.agent_radius
    if m > 0:
        order, off, dist = nearest_others(p, K)  # nearest first
        # per pair (present, p_j - p_i, v_j - v_i, gap), gathered in distance order
        v_order = np.take_along_axis(v[..., None, :, :], order[..., None], axis=-2)
        pair = np.concatenate(
            [
                np.ones((*lead, n, m, 1)),
                off * ips,
                (v_order - v[..., :, None, :]) * ivs,
                ((dist - contact) * ips)[..., None],
            ],
            axis=-1,
        )
        parts.append(pair.reshape(*lead, n, m * NEIGHBOR_DIM))
    if K > m:  # padding: an absent agent, as far as two agents can be inside the arena
        pad = np.zeros((K - m, NEIGHBOR_DIM))
        pad[:, 5] = (2.0 * params.arena_radius - contact) * ips
        parts.append(np.broadcast_to(pad.reshape(-1), (*lead, n, (K - m) * NEIGHBOR_DIM)))
    if spec.k_obstacles:
        parts.append(obstacle_features(p, obstacles, params, spec))
    out = np.concatenate(parts, axis=-1)
    np.clip(out, -spec.clip, spec.clip, out=out)
    return out.astype(np.float32)


def obstacle_features(
    p: FloatArray, obstacles: FloatArray | None, params: ArenaParams, spec: RLSpec
) -> FloatArray:
    """The map part of :func:`rl_features`: per agent its ``spec.k_obstacles`` nearest
    obstacles (:func:`cbf_marl.barriers.nearest_obstacles`) as (c_k - p_i) / pos_scale and
    (|c_k - p_i| - rho_k - r0) / pos_scale; absent ones (0, 0, 2 R0 / pos_scale). Shape
    (..., N, 3 k_obstacles)."""
    k = spec.k_obstacles
    lead, n = p.shape[:-2], p.shape[-2]
    obst = np.zeros((0, 3)) if obstacles is None else np.asarray(obstacles, float).reshape(-1, 3)
    near = nearest_obstacles(p.reshape(-1, 2), obst, k).reshape(*lead, n, k, 3)
    rel = near[..., :2]
    present = near[..., 2] > 0.0
    gap = np.sqrt(np.einsum("...j,...j->...", rel, rel)) - near[..., 2] - params.agent_radius
    gap = np.where(present, gap, 2.0 * params.arena_radius)
    out = np.concatenate([rel, gap[..., None]], axis=-1) * (1.0 / spec.pos_scale)
    return out.reshape(*lead, n, OBSTACLE_DIM * k)


def rl_state(
    p: FloatArray,
    v: FloatArray,
    goals: FloatArray,
    a_prev: FloatArray,
    spec: RLSpec | None = None,
) -> NDArray[np.float32]:
    """The global state of the shared-policy env, normalised like :func:`rl_features`: per
    agent ``(p_i / pos_scale, v_i / vel_scale, g_i / pos_scale, a_i / accel_scale)``, the
    arena's ``state()`` layout, concatenated over the agents and clipped to ``±clip``: shape
    (..., 8 N) float32 for inputs (..., N, 2) (leading batch axes kept)."""
    spec = spec or RLSpec()
    ips = 1.0 / spec.pos_scale
    cols = (
        np.asarray(p, dtype=np.float64) * ips,
        np.asarray(v, dtype=np.float64) * (1.0 / spec.vel_scale),
        np.asarray(goals, dtype=np.float64) * ips,
        np.asarray(a_prev, dtype=np.float64) * (1.0 / spec.accel_scale),
    )
    out = np.concatenate(cols, axis=-1)
    np.clip(out, -spec.clip, spec.clip, out=out)
    return out.reshape(*out.shape[:-2], -1).astype(np.float32)


def count_clipped(actions: NDArray[Any]) -> NDArray[np.int64]:
    """Components of the normalized actions (..., N, 2) outside [-1, 1], per agent (..., N):
    what :func:`actions_to_accel` clips (``infos[agent]["action_clipped"]`` sums them)."""
    return np.count_nonzero(np.abs(np.asarray(actions, dtype=np.float64)) > 1.0, axis=-1)


def actions_to_accel(actions: NDArray[Any], spec: RLSpec) -> FloatArray:
    """Normalized actions (N, 2) -> nominal accelerations ``accel_scale * clip(a, -1, 1)``."""
    return spec.accel_scale * np.clip(np.asarray(actions, dtype=np.float64), -1.0, 1.0)


def lqr_axis_gains(q: float, qv: float | None = None) -> tuple[float, float]:
    """(k_p, k_v) of the LQR with Q = q I4 (or, with ``qv``, Q = diag(q, q, qv, qv)), R = I2 on
    the double integrator, per axis: the closed form of
    :func:`cbf_marl.policies.nominal.lqr_gain`, k_p = sqrt(q), k_v = sqrt(qv + 2 sqrt(q))
    (imported there would be a cycle through policies.rl)."""
    kp = math.sqrt(q)
    return kp, math.sqrt((q if qv is None else qv) + 2.0 * kp)


def nearest_others(p: FloatArray, k: int) -> tuple[NDArray[np.intp], FloatArray, FloatArray]:
    """The ``m = min(k, N - 1)`` nearest others of every agent, nearest first (the order of
    :func:`rl_features`): indices (N, m), offsets p_j - p_i (N, m, 2), distances (N, m)
    (leading batch axes broadcast)."""
    n = p.shape[-2]
    m = min(k, n - 1)
    D = p[..., None, :, :] - p[..., :, None, :]  # D[i, j] = p_j - p_i
    dist = np.sqrt(np.einsum("...ijk,...ijk->...ij", D, D))
    ranked = dist + np.diag(np.full(n, np.inf))  # never oneself
    order = np.argsort(ranked, axis=-1, kind="stable")[..., :m]
    off = np.take_along_axis(D, order[..., None], axis=-2)
    return order, off, np.take_along_axis(dist, order, axis=-1)


def project_cone(r: FloatArray, normals: FloatArray) -> FloatArray:
    """Euclidean projection of a 2-vector ``r`` onto the cone {x : n_k . x <= 0 for all k}
    (``normals`` (M, 2), unit rows), exactly: in 2-D the nearest point of the cone is ``r``
    itself, its projection onto one face's line n_k . x = 0 that satisfies the others, or 0."""
    tol = 1e-12
    if np.all(normals @ r <= tol):
        return r
    best, best_d = np.zeros(2), float(r @ r)  # the apex is always in the cone
    for n_k in normals:
        x = r - (n_k @ r) * n_k
        if np.all(normals @ x <= tol) and float((x - r) @ (x - r)) < best_d:
            best, best_d = x, float((x - r) @ (x - r))
    return best


def _touching(
    p: FloatArray, spec: RLSpec, params: ArenaParams
) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """Offsets and distances of every agent's K nearest, and which are in contact
    (h_ij < ``spec.residual_contact``)."""
    _, off, dist = nearest_others(p, spec.k_neighbors)
    assert spec.residual_contact is not None
    touching = (dist**2 - params.true_r_sq < spec.residual_contact) & (dist > 0.0)
    return off, dist, touching


def contact_gate(
    residual: FloatArray,
    p: FloatArray,
    spec: RLSpec,
    params: ArenaParams,
    touching: tuple[FloatArray, FloatArray, NDArray[np.bool_]] | None = None,
) -> FloatArray:
    """The residuals (N, 2) with no component into a neighbour in contact: for agent i and
    each of its K nearest others j with h_ij = |p_j - p_i|^2 - (2 r0)^2 < eps
    (``spec.residual_contact``), ``residual_i`` is projected onto {r : (p_j - p_i) . r <= 0}
    (all such j at once, :func:`project_cone`). Uses only what agent i observes (positions of
    its K nearest), so it is valid behind the decentralized filters. One contact: exactly
    ``r - max(0, n . r) n`` with n the unit vector from i to j. ``touching``: this step's
    ``_touching(p, spec, params)`` when the caller has it already."""
    out = np.array(residual, dtype=np.float64)
    if spec.residual_contact is None or p.shape[-2] < 2:
        return out
    off, dist, contact = touching or _touching(p, spec, params)
    for idx in np.argwhere(contact.any(axis=-1)):  # agent (..., i) of a leading batch axis
        i = tuple(idx)
        normals = off[i][contact[i]] / dist[i][contact[i]][:, None]
        out[i] = project_cone(out[i], normals)
    return out


def park_gate(residual: FloatArray, e: FloatArray, v: FloatArray, spec: RLSpec) -> FloatArray:
    """The park gate (``spec.residual_park``): for every agent within ``residual_park`` of its
    goal (0 < |e_i| < radius) the residual's radial component away from the goal,
    min(0, residual_i . e_i / |e_i|), is scaled by w_i = min(1, |v_i| / residual_park_speed),
    i.e. removed in the fraction 1 - w_i; braking at speed stays possible, holding off the goal
    at rest does not. Returns a new array, or ``residual`` itself when no agent is near."""
    dist = np.sqrt(np.einsum("...j,...j->...", e, e))
    near = (dist > 0.0) & (dist < spec.residual_park)
    if not near.any():
        return residual
    out = residual.copy()
    ehat = e[near] / dist[near][:, None]
    away = np.minimum(np.einsum("ij,ij->i", out[near], ehat), 0.0)
    speed = np.sqrt(np.einsum("ij,ij->i", v[near], v[near]))
    cut = 1.0 - np.minimum(speed / spec.residual_park_speed, 1.0)
    out[near] -= (cut * away)[:, None] * ehat
    return out


def nominal_accel(
    actions: NDArray[Any],
    p: FloatArray,
    v: FloatArray,
    goals: FloatArray,
    spec: RLSpec,
    params: ArenaParams | None = None,
    u_base: FloatArray | None = None,
) -> FloatArray:
    """The nominal accelerations u_0 (N, 2) of normalized actions (N, 2): the one place that
    turns the policy's output into u_0, for the training env, the vector env (arrays
    (B, N, 2), the same floats) and :class:`RLNominal` alike.

    Plain: ``accel_scale * clip(a_i, -1, 1)``. Residual (``spec.residual_q``): the LQR's
    ``k_p e_i - k_v v_i`` (e_i = g_i - p_i) plus ``gate_i * accel_scale * clip(a_i, -1, 1)``
    with ``gate_i = min(1, |e_i|^2 / residual_gate^2)``: quadratic in e_i near the goal, so
    the LQR's linear parking dominates there and the goal stays the resting point; with
    ``spec.residual_contact`` the residual (with ``residual_contact_lqr`` the whole u_0) then
    passes :func:`contact_gate` (``params``: the arena whose r0 defines contact, default
    :class:`ArenaParams()`); with ``spec.residual_park`` the residual first passes
    :func:`park_gate`. ``u_base``: the base nominal's u_0 (N, 2) in place of the LQR's (needed
    with ``spec.residual_base = "path"``: the path nominal keeps state, so its caller runs it).
    """
    u = actions_to_accel(actions, spec)
    if spec.residual_q is None:
        return u
    e = np.asarray(goals, dtype=np.float64) - np.asarray(p, dtype=np.float64)
    gate = np.minimum(np.einsum("...j,...j->...", e, e) / spec.residual_gate**2, 1.0)[..., None]
    if u_base is not None:
        u_lqr = np.asarray(u_base, dtype=np.float64)
    elif spec.residual_base != "lqr":
        raise ValueError(f"residual_base {spec.residual_base!r} needs the base's u_0 (u_base)")
    else:
        kp, kv = lqr_axis_gains(spec.residual_q, spec.residual_qv)
        u_lqr = kp * e - kv * np.asarray(v, dtype=np.float64)
    residual = gate * u
    if spec.residual_park is not None:
        residual = park_gate(residual, e, np.asarray(v, dtype=np.float64), spec)
    if spec.residual_contact is None:
        return u_lqr + residual
    p = np.asarray(p, dtype=np.float64)
    params = params or ArenaParams()
    near = _touching(p, spec, params) if p.shape[-2] > 1 else None  # once per call
    if spec.residual_contact_off and near is not None:  # in contact: the LQR's nominal alone
        residual = np.where(np.any(near[2], axis=-1)[..., None], 0.0, residual)
    if spec.residual_contact_lqr:  # the whole nominal may not push into a contact
        return contact_gate(u_lqr + residual, p, spec, params, near)
    return u_lqr + contact_gate(residual, p, spec, params, near)
