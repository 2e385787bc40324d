"""Barrier functions and their relative-degree-2 CBF constraint terms, vectorised over pairs.

Agent-to-agent (paper eq. h_ij and h_constr), for the relative motion xi_ij = p_i - p_j,
v_ij = v_i - v_j (eq. diff_motion):

    h_ij  = xi_ij^T xi_ij - r^2
    F_ij  = h'' + l1 h' + l0 h = a_ij + b_ij (u_i - u_j) >= 0
    a_ij  = 2 v_ij^T v_ij + 2 l1 xi_ij^T v_ij + l0 (xi_ij^T xi_ij - r^2)
    b_ij  = 2 xi_ij^T

Arena wall (our choice; the paper only says "a static outer circle ... acts as an additional
(soft) barrier constraint"). Agent i must stay fully inside the circle of radius R0, i.e. its
centre inside R_w = R0 - r0. We use the same distance-squared form and the same l0, l1:

    h_w,i = R_w^2 - p_i^T p_i
    F_w,i = a_w,i + b_w,i u_i + s_i >= 0,   s_i >= 0 penalised by rho s_i^2 in the QP cost
    a_w,i = -2 v_i^T v_i - 2 l1 p_i^T v_i + l0 (R_w^2 - p_i^T p_i)
    b_w,i = -2 p_i^T

Static circular obstacle k with centre c_k and radius rho_k (not in the paper; same
relative-degree-2 form as h_ij, issue 13). The obstacle takes no responsibility, so the row acts
on agent i's own control only and is a hard row of every filter:

    h_ik  = |p_i - c_k|^2 - (r0 + rho_k)^2
    F_ik  = a_ik + b_ik u_i >= 0
    a_ik  = 2 v_i^T v_i + 2 l1 (p_i - c_k)^T v_i + l0 h_ik
    b_ik  = 2 (p_i - c_k)^T
"""

from __future__ import annotations

from functools import lru_cache
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]


@lru_cache(maxsize=64)
def pair_index(n_agents: int) -> tuple[IntArray, IntArray]:
    """Indices (i, j), i < j, of all agent pairs; each of shape (N (N - 1) / 2,)."""
    iu, ju = np.triu_indices(n_agents, 1)
    iu.setflags(write=False)
    ju.setflags(write=False)
    return iu, ju


@lru_cache(maxsize=64)
def difference_matrix(n_agents: int) -> FloatArray:
    """D of shape (P, n_agents) with D @ x = x[i] - x[j] for every pair (i, j), i < j."""
    iu, ju = pair_index(n_agents)
    D = np.zeros((iu.size, n_agents))
    D[np.arange(iu.size), iu] = 1.0
    D[np.arange(iu.size), ju] = -1.0
    D.setflags(write=False)
    return D


class PairTerms(NamedTuple):
    """Constraint terms for every pair (i, j), i < j (arrays of length P = N(N-1)/2).

    ``F_ij = a[k] + b[k] @ (u_i - u_j)`` for pair k = (iu[k], ju[k]).
    """

    iu: IntArray
    ju: IntArray
    h: FloatArray  # (P,) h_ij with the policy's r^2
    a: FloatArray  # (P,) a_ij
    b: FloatArray  # (P, 2) b_ij = 2 xi_ij


class WallTerms(NamedTuple):
    """Wall constraint terms for every agent: ``F_w,i = a[i] + b[i] @ u_i`` (arrays of length N)."""

    h: FloatArray  # (N,)
    a: FloatArray  # (N,)
    b: FloatArray  # (N, 2)


class ObstacleTerms(NamedTuple):
    """Obstacle constraint terms ``F_ik = a[i, k] + b[i, k] @ u_i`` for agent i, obstacle k."""

    h: FloatArray  # (N, M) h_ik
    a: FloatArray  # (N, M) a_ik
    b: FloatArray  # (N, M, 2) b_ik = 2 (p_i - c_k)


#: no obstacles: an (0, 3) array of [x, y, radius] rows
NO_OBSTACLES: FloatArray = np.zeros((0, 3))
NO_OBSTACLES.setflags(write=False)


def obstacle_h(p: FloatArray, obstacles: FloatArray, r0: float) -> FloatArray:
    """h_ik = |p_i - c_k|^2 - (r0 + rho_k)^2 for every agent and obstacle, shape (N, M)."""
    d = p[:, None, :] - obstacles[None, :, :2]
    return np.add.reduce(d * d, axis=2) - (r0 + obstacles[:, 2]) ** 2


def obstacle_terms(
    p: FloatArray, v: FloatArray, obstacles: FloatArray, r0: float, l0: float, l1: float
) -> ObstacleTerms:
    """a_ik, b_ik of the obstacle barrier (module docstring); obstacles (M, 3) [x, y, radius]."""
    d = p[:, None, :] - obstacles[None, :, :2]  # p_i - c_k, (N, M, 2)
    h = np.add.reduce(d * d, axis=2) - (r0 + obstacles[:, 2]) ** 2
    vv = np.add.reduce(v * v, axis=1)[:, None]  # (N, 1)
    dv = np.einsum("nmk,nk->nm", d, v)
    a = 2.0 * vv + (2.0 * l1) * dv + l0 * h
    return ObstacleTerms(h, a, 2.0 * d)


def nearest_obstacles(p: FloatArray, obstacles: FloatArray, k: int) -> FloatArray:
    """Per agent, its k nearest obstacles (by surface distance |p_i - c| - rho) as rows
    (c_x - p_x, c_y - p_y, rho), nearest first; zero rows where there are fewer. (N, k, 3)."""
    n, m = p.shape[0], obstacles.shape[0]
    out = np.zeros((n, k, 3))
    if m == 0 or k == 0:
        return out
    rel = obstacles[None, :, :2] - p[:, None, :]  # (N, M, 2)
    surface = np.sqrt(np.add.reduce(rel * rel, axis=2)) - obstacles[:, 2]
    order = np.argsort(surface, axis=1, kind="stable")[:, :k]  # (N, min(k, M))
    rows = np.arange(n)[:, None]
    kk = order.shape[1]
    out[:, :kk, :2] = rel[rows, order]
    out[:, :kk, 2] = obstacles[order, 2]
    return out


def pair_terms(
    p: FloatArray,
    v: FloatArray,
    r_sq: float,
    l0: float,
    l1: float,
    pairs: tuple[IntArray, IntArray] | None = None,
) -> PairTerms:
    """a_ij, b_ij (eq. h_constr) for all pairs i < j, or only ``pairs`` = (iu, ju).

    p, v of shape (n_agents, 2).
    """
    iu, ju = pair_index(p.shape[0]) if pairs is None else pairs
    # p_i - p_j by gathering: bit for bit D @ p (one rounding either way), without the
    # (P, N) matrix D that would take 4 GB at N = 1000
    X = np.concatenate([p, v], axis=1)
    X = X[iu] - X[ju]  # rows (xi_ij, v_ij)
    xi, vij = X[:, :2], X[:, 2:]
    xx = np.add.reduce(xi * xi, axis=1)
    h = xx - r_sq  # eq. h_ij
    # eq. h_constr: a_ij = 2 v_ij.v_ij + 2 l1 xi_ij.v_ij + l0 h_ij
    a = np.add.reduce(vij * (2.0 * vij + (2.0 * l1) * xi), axis=1) + l0 * h
    return PairTerms(iu, ju, h, a, 2.0 * xi)


def wall_terms(p: FloatArray, v: FloatArray, wall_radius: float, l0: float, l1: float) -> WallTerms:
    """Arena-wall constraint terms for every agent (module docstring)."""
    h = wall_radius * wall_radius - np.add.reduce(p * p, axis=1)
    # a_w = -2 v.v - 2 l1 p.v + l0 h_w
    a = l0 * h - np.add.reduce(v * (2.0 * v + (2.0 * l1) * p), axis=1)
    return WallTerms(h, a, -2.0 * p)


def pair_h(p: FloatArray, r_sq: float) -> FloatArray:
    """h_ij = |p_i - p_j|^2 - r^2 for all pairs i < j, shape (P,)."""
    iu, ju = pair_index(p.shape[0])
    xi = p[iu] - p[ju]  # bit for bit D @ p (see pair_terms)
    return np.add.reduce(xi * xi, axis=1) - r_sq


def h_min_per_agent(p: FloatArray, r_sq: float) -> FloatArray:
    """For each agent, min over its partners of h_ij; +inf for a lone agent. Shape (n_agents,)."""
    n = p.shape[0]
    out = np.full(n, np.inf)
    if n < 2:
        return out
    iu, ju = pair_index(n)
    h = pair_h(p, r_sq)
    np.minimum.at(out, iu, h)
    np.minimum.at(out, ju, h)
    return out


def pair_constraint_values(terms: PairTerms, u: FloatArray) -> FloatArray:
    """F_ij = a_ij + b_ij (u_i - u_j) for all pairs given every agent's control u (n_agents, 2)."""
    du = u[terms.iu] - u[terms.ju]
    return terms.a + np.einsum("ij,ij->i", terms.b, du)
