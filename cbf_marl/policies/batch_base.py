"""The batched filters' common part (:mod:`cbf_marl.policies.batch`): :class:`BatchFilter`, its
output :class:`BatchStep` and the constraint terms of B trials at once (:func:`batch_terms`,
the per-trial floats of :func:`cbf_marl.barriers.pair_terms` and ``wall_terms``)."""

from __future__ import annotations

import abc
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from cbf_marl.barriers import PairTerms, WallTerms, pair_index
from cbf_marl.policies.base import SafetyFilter
from cbf_marl.qp import get_backend, solve_stack
from cbf_marl.qp_batch import check_batch_solver, solve_stack_pdas

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]


class BatchStep(NamedTuple):
    """What the batched filter returns for B trials (the per-trial FilterResult fields).
    u (B, N, 2); status (B, N) int8; infeasible (B, N) bool; wall_slack (B, N); violation
    (B, N), FilterResult.violation (non-zero only where the per-trial code ran)."""

    u: FloatArray
    status: NDArray[np.int8]
    infeasible: NDArray[np.bool_]
    wall_slack: FloatArray
    violation: FloatArray


def batch_terms(
    p: FloatArray,
    v: FloatArray,
    X: FloatArray,
    xx: FloatArray,
    r_sq: float,
    l0: float,
    l1: float,
    wall_radius: float,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """:func:`cbf_marl.barriers.pair_terms` and ``wall_terms`` of B trials, the per-trial
    floats: p, v (B, N, 2); X (B, P, 4) the pairs' (xi_ij, v_ij) and xx (B, P) = |xi_ij|^2 as
    pair_terms computes them. Returns (h, a (B, P), b (B, P, 2), wall h, a (B, N), b (B, N, 2))."""
    xi, vij = X[..., :2], X[..., 2:]
    h = xx - r_sq
    a = sum2(vij * (2.0 * vij + (2.0 * l1) * xi)) + l0 * h
    hw = wall_radius * wall_radius - sum2(p * p)
    aw = l0 * hw - sum2(v * (2.0 * v + (2.0 * l1) * p))
    return h, a, 2.0 * xi, hw, aw, -2.0 * p


def sum2(x: FloatArray) -> FloatArray:
    """``np.add.reduce(x, axis=-1)`` for a last axis of length 2: x[..., 0] + x[..., 1], the
    same float (a sum of two terms has one rounding), ~100x faster than numpy's reduce over a
    short inner axis at B = 1024."""
    return x[..., 0] + x[..., 1]


def row_min(r: FloatArray) -> FloatArray:
    """``r.min(axis=-1)`` (NaN propagated alike) by np.minimum over the last axis' columns: the
    same floats (min is exact), ~4x faster than numpy's reduce over a short inner axis."""
    m = r[..., 0].copy()
    for j in range(1, r.shape[-1]):
        np.minimum(m, r[..., j], out=m)
    return m


def pair_differences(p: FloatArray, v: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(X, xx) of :func:`batch_terms`: rows (xi_ij, v_ij) gathered as pair_terms does."""
    iu, ju = pair_index(p.shape[1])
    X = np.concatenate([p, v], axis=2)
    X = X[:, iu] - X[:, ju]
    xi = X[..., :2]
    return X, sum2(xi * xi)


class BatchFilter(abc.ABC):
    """One policy's filter over B trials in lock step (module docstring).

    ``reset(B)`` at the start, ``step(p, v, a_prev, u_nom, k, X, xx)`` each sample (k: the
    sample index, an int for all B or an int array (B,) of each trial's own index; X, xx:
    :func:`pair_differences` of p, v), ``keep(rows)`` when trials finish (memory of the kept
    trials, in that order), ``reset_at(mask)`` when the trials ``mask`` (B,) bool start again
    (their memory as after ``reset``; the vector env's autoreset).

    ``batch_solver`` (:data:`cbf_marl.qp_batch.BATCH_SOLVERS`): ``"loop"`` (default) solves
    every QP with the filter's own solver, the per-trial floats bit for bit; ``"pdas"`` solves
    them all at once (:func:`cbf_marl.qp_batch.solve_stack_pdas`): the same optimum to solver
    tolerance, not the same floats. Infeasible QPs take the filter's fallback either way.
    """

    def __init__(self, filt: SafetyFilter, n_agents: int, batch_solver: str = "loop") -> None:
        self.filt = filt
        self.params = filt.params
        self.n = n_agents
        self.batch_solver = check_batch_solver(batch_solver)
        get_backend(filt.solver)  # fail early on an unknown solver
        filt.reset(n_agents)  # the per-trial objects the exceptional cases are handed to
        self.iu, self.ju = pair_index(n_agents)

    def reset(self, batch: int) -> None:
        self.batch = batch

    def keep(self, rows: IntArray) -> None:
        self.batch = rows.size

    def reset_at(self, mask: NDArray[np.bool_]) -> None:
        """Forget the memory of the trials ``mask`` (B,) (none here: memoryless filters)."""
        del mask

    def _terms(self, p: FloatArray, v: FloatArray, X: FloatArray, xx: FloatArray) -> None:
        prm = self.params
        self.h, self.a, self.b, self.hw, self.aw, self.bw = batch_terms(
            p, v, X, xx, prm.r_sq, prm.l0, prm.l1, prm.wall_radius
        )

    def solve_qps(
        self,
        H: FloatArray,
        f: FloatArray,
        A: FloatArray,
        lb: FloatArray,
        item: NDArray[np.intp] | None = None,
    ) -> tuple[NDArray[np.bool_], FloatArray]:
        """(found, X) of the K QPs min 1/2 z'Hz + f[k]'z s.t. A[item[k]] z >= lb[k] (item None:
        A[k]) by ``batch_solver``; a QP not found is left to the caller's fallback."""
        if self.batch_solver == "pdas":
            return solve_stack_pdas(H, f, A, lb, self.filt.solver, item)
        return solve_stack(H, f, A if item is None else A[item], lb, self.filt.solver)

    def item_terms(self, t: int) -> tuple[PairTerms, WallTerms]:
        """Trial t's PairTerms and WallTerms (contiguous copies, the per-trial floats)."""
        pairs = PairTerms(
            self.iu, self.ju, self.h[t].copy(), self.a[t].copy(), self.b[t].copy()
        )
        return pairs, WallTerms(self.hw[t].copy(), self.aw[t].copy(), self.bw[t].copy())

    @abc.abstractmethod
    def step(
        self,
        p: FloatArray,
        v: FloatArray,
        a_prev: FloatArray,
        u_nom: FloatArray,
        k: int | IntArray,
        X: FloatArray,
        xx: FloatArray,
    ) -> BatchStep:
        """The B trials' filter outputs at sample k (an int, or (B,) per trial)."""
