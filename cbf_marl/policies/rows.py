"""Constraint rows of a joint QP as index arrays, and their solution by blocks.

A joint QP over n agents' controls z_j (Centralized, CCS2, PCCA) is

    min  sum_j |z_j - zref_j|^2 + rho sum_{soft rows} s_r^2
    s.t. a_jk + b_jk ((z_j + c_j) - (z_k + c_k)) >= 0                  pair rows (hard)
         a_r + b_r (z_j(r) + cw_j(r)) (+ s_r) >= 0                     agent rows

An *agent row* acts on one agent's control: the arena wall is a soft agent row (slack s_r),
another kind of per-agent constraint (a static obstacle) is a hard agent row: one more entry
in the ``agent_*`` arrays of :class:`JointRows`, nothing else changes.

:func:`solve_rows` solves it without ever forming the dense (rows x 2n) matrix:

* exact "nominal" shortcut: when zref (s = 0) satisfies every row it is the solution (the
  same floats);
* constraint generation: solve with the rows violated at zref, add every row the answer
  violates, repeat (the reduced QP's feasible set is a superset, so an answer that satisfies
  every row is the optimum of the full QP);
* independent blocks: the cost is separable per agent, so the reduced QP splits into the
  connected components of the graph of agents that share a row, each solved alone.

Constraint generation, blocks and warm starts reach the same optimum as the monolithic QP,
but to the solver's tolerance, not bit for bit: DAQP stops at its own tolerance from another
working set (tests/test_scale.py compares to 1e-6; ``benchmarks/warm_vs_cold.py`` prints the
warm-vs-cold gap of Centralized).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from cbf_marl.policies.base import BRAKE, LEAST_INFEASIBLE, NOMINAL, QP, least_infeasible
from cbf_marl.qp import Solution, solve_sparse

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]
Backend = Callable[[FloatArray, FloatArray, FloatArray, FloatArray], Solution]



class JointRows(NamedTuple):
    """The rows of one joint QP over ``n`` agents (local indices 0..n-1).

    Attributes:
        n: number of agents whose controls are decision variables.
        pair_i, pair_j: (P,) the two agents of each pair row; ``pair_a`` (P,), ``pair_b`` (P, 2)
            its terms (eq. h_constr: F = a + b (u_i - u_j)).
        agent_j: (M,) the agent of each agent row; ``agent_a`` (M,), ``agent_b`` (M, 2);
            ``agent_soft`` (M,) True for a row with a slack (the wall), False for a hard one.
        rho: the slack penalty (``ArenaParams.wall_weight``).
    """

    n: int
    pair_i: IntArray
    pair_j: IntArray
    pair_a: FloatArray
    pair_b: FloatArray
    agent_j: IntArray
    agent_a: FloatArray
    agent_b: FloatArray
    agent_soft: NDArray[np.bool_]
    rho: float


_ROW_TOL = 1e-9
#: reduced QPs over fewer agents are solved whole: splitting costs more Python than it saves
#: DAQP time there (measured: PCCA at N = 50, ~47 agents, 1.4x slower split)
BLOCK_MIN_AGENTS = 64
#: blocks over at least this many agents go to the sparse solver (Clarabel + exact polish)
#: when the solver is DAQP: dense DAQP grows steeply with the block, the crossover is at 100-150
#: agents (the blocks of a closed-loop N = 1000 Centralized trial, measured by
#: benchmarks/sparse_blocks.py; docs/scale.md)
SPARSE_MIN_AGENTS = 128
_MAX_ROUNDS = 20


def _lhs(R: JointRows, y: FloatArray, yw: FloatArray) -> tuple[FloatArray, FloatArray]:
    """b_jk (y_j - y_k) of the pair rows and b_r yw_j(r) of the agent rows (y, yw: (n, 2))."""
    dp = y[R.pair_i] - y[R.pair_j]
    return (
        np.add.reduce(R.pair_b * dp, axis=1),
        np.add.reduce(R.agent_b * yw[R.agent_j], axis=1),
    )


def _block_qp(
    R: JointRows,
    agents: IntArray,
    rp: IntArray,
    ra: IntArray,
    zref: FloatArray,
    lbp: FloatArray,
    lba: FloatArray,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, NDArray[np.bool_], IntArray]:
    """Dense (H, f, A, lb, hard, soft_rows) of the QP over ``agents`` with rows rp, ra.

    Variables: the agents' controls (2 per agent, in the order of ``agents``), then one slack
    per soft agent row. Pair rows come first, then agent rows (the order of rp, ra).
    """
    m = agents.size
    loc = np.empty(R.n, dtype=np.intp)
    loc[agents] = np.arange(m)
    soft = ra[R.agent_soft[ra]]
    ns = soft.size
    nz, nr = 2 * m + ns, rp.size + ra.size
    A = np.zeros((nr, nz))
    k = np.arange(rp.size)
    b = R.pair_b[rp]
    ci, cj = 2 * loc[R.pair_i[rp]], 2 * loc[R.pair_j[rp]]
    A[k, ci], A[k, ci + 1] = b[:, 0], b[:, 1]
    A[k, cj], A[k, cj + 1] = -b[:, 0], -b[:, 1]
    k = rp.size + np.arange(ra.size)
    ca = 2 * loc[R.agent_j[ra]]
    A[k, ca], A[k, ca + 1] = R.agent_b[ra, 0], R.agent_b[ra, 1]
    A[rp.size + np.flatnonzero(R.agent_soft[ra]), 2 * m + np.arange(ns)] = 1.0
    H = np.diag(np.concatenate([np.ones(2 * m), np.full(ns, R.rho)]))
    f = np.concatenate([-zref[agents].ravel(), np.zeros(ns)])
    lb = np.concatenate([lbp[rp], lba[ra]])
    hard = np.concatenate([np.ones(rp.size, bool), ~R.agent_soft[ra]])
    return H, f, A, lb, hard, soft


def component_labels(m: int, ei: IntArray, ej: IntArray) -> IntArray:
    """Connected components of the graph on m nodes with edges (ei, ej): a label per node.

    Min-label propagation with pointer jumping (a few vectorised passes on these small graphs,
    cheaper here than building a sparse matrix for scipy.sparse.csgraph).
    """
    lab = np.arange(m)
    while True:
        mn = np.minimum(lab[ei], lab[ej])
        new = lab.copy()
        np.minimum.at(new, ei, mn)
        np.minimum.at(new, ej, mn)
        new = new[new]
        if np.array_equal(new, lab):
            return lab
        lab = new


def _block_qp_sparse(
    R: JointRows,
    agents: IntArray,
    rp: IntArray,
    ra: IntArray,
    zref: FloatArray,
    lbp: FloatArray,
    lba: FloatArray,
) -> tuple[FloatArray, FloatArray, sp.csr_matrix, FloatArray]:
    """(diag H, f, A sparse, lb) of the same QP as :func:`_block_qp` (same variable and row
    order), never dense: a pair row has 4 entries, an agent row 2 (+ 1 for its slack)."""
    m = agents.size
    loc = np.empty(R.n, dtype=np.intp)
    loc[agents] = np.arange(m)
    soft_rows = np.flatnonzero(R.agent_soft[ra])
    ns, np_ = soft_rows.size, rp.size
    b, ci, cj = R.pair_b[rp], 2 * loc[R.pair_i[rp]], 2 * loc[R.pair_j[rp]]
    ba, ca = R.agent_b[ra], 2 * loc[R.agent_j[ra]]
    kp, ka = np.arange(np_), np_ + np.arange(ra.size)
    rows = np.concatenate([np.repeat(kp, 4), np.repeat(ka, 2), np_ + soft_rows])
    cols = np.concatenate(
        [
            np.stack([ci, ci + 1, cj, cj + 1], 1).ravel(),
            np.stack([ca, ca + 1], 1).ravel(),
            2 * m + np.arange(ns),
        ]
    )
    vals = np.concatenate([np.concatenate([b, -b], 1).ravel(), ba.ravel(), np.ones(ns)])
    A = sp.csr_matrix((vals, (rows, cols)), shape=(np_ + ra.size, 2 * m + ns))
    hdiag = np.concatenate([np.ones(2 * m), np.full(ns, R.rho)])
    f = np.concatenate([-zref[agents].ravel(), np.zeros(ns)])
    return hdiag, f, A, np.concatenate([lbp[rp], lba[ra]])


def _blocks(R: JointRows, rp: IntArray, ra: IntArray) -> list[tuple[IntArray, IntArray, IntArray]]:
    """(agents, pair rows, agent rows) of each independent block of the QP over rows rp, ra:
    the connected components of the graph of agents sharing a pair row (the cost is
    separable, so solving them one by one gives the same optimum, to solver tolerance); one
    block below ``BLOCK_MIN_AGENTS``."""
    agents = np.unique(np.concatenate([R.pair_i[rp], R.pair_j[rp], R.agent_j[ra]]))
    m = agents.size
    if m < BLOCK_MIN_AGENTS:
        return [(agents, rp, ra)]
    loc = np.empty(R.n, dtype=np.intp)
    loc[agents] = np.arange(m)
    lab = component_labels(m, loc[R.pair_i[rp]], loc[R.pair_j[rp]])
    if lab.max(initial=0) == 0:
        return [(agents, rp, ra)]
    lab_p, lab_a = lab[loc[R.pair_i[rp]]], lab[loc[R.agent_j[ra]]]
    return [(agents[lab == b], rp[lab_p == b], ra[lab_a == b]) for b in np.unique(lab)]


def _solve_blocks(
    R: JointRows,
    rp: IntArray,
    ra: IntArray,
    zref: FloatArray,
    lbp: FloatArray,
    lba: FloatArray,
    backend: Backend,
    x: FloatArray,
    slack: FloatArray,
    hard_out: list | None = None,
    sparse_min: int = 0,
) -> bool:
    """Solve the QP restricted to rows rp, ra block by block (:func:`_blocks`) into x (n, 2),
    slack (M,). A block over ``sparse_min`` (> 0) agents or more goes to the sparse solver
    (:func:`cbf_marl.qp.solve_sparse`; if it neither solves nor proves infeasibility, to
    ``backend``), the others to ``backend``. With ``hard_out`` a failed
    block is not an error: its dense (H, f, A, lb, hard, obstacle mask, agents, soft) are
    appended."""
    for ag, bp, ba in _blocks(R, rp, ra):
        soft = ba[R.agent_soft[ba]]
        sol = None
        if 0 < sparse_min <= ag.size:
            sol = solve_sparse(*_block_qp_sparse(R, ag, bp, ba, zref, lbp, lba))
            if not (sol.found or sol.status == "infeasible"):
                sol = None  # Clarabel not converged or not polished (rare): the dense solver
        if sol is None:
            sol = backend(*_block_qp(R, ag, bp, ba, zref, lbp, lba)[:4])
        xb = sol.solution
        if xb is None:
            if hard_out is None:
                return False
            H, f, A, lb, hard, _ = _block_qp(R, ag, bp, ba, zref, lbp, lba)
            obst = np.concatenate([np.zeros(bp.size, bool), ~R.agent_soft[ba]])
            hard_out.append((H, f, A, lb, hard, obst, ag, soft))
            continue
        x[ag] = xb[: 2 * ag.size].reshape(-1, 2)
        slack[soft] = xb[2 * ag.size :]
    return True


def solve_rows(
    R: JointRows,
    zref: FloatArray,
    c: FloatArray,
    cw: FloatArray,
    backend: Backend,
    solver: str,
    warm: dict | None = None,
) -> tuple[FloatArray, FloatArray, int, bool, float]:
    """Solve the joint QP of ``R`` (module docstring), to the solver's tolerance.

    Args:
        zref: (n, 2) cost centre; c: (n, 2) offsets of the pair rows; cw: (n, 2) of the agent rows.
        warm: a dict kept by the caller between calls on rows with the same identity (the same
            pairs in the same order, e.g. all pairs): the rows active at the last answer start
            the working set of the next call (the same optimum to solver tolerance: any start
            set reaches it; it only saves rounds of constraint generation).

    Returns:
        (z (n, 2), slack (n,) per agent the largest slack of its soft rows, status, infeasible,
        violation). With status BRAKE (the solver failed twice) z is meaningless.
    """
    n = R.n
    slack_agent = np.zeros(n)
    lp, la = _lhs(R, zref + c, zref + cw)
    vp, va = R.pair_a + lp, R.agent_a + la  # row values at the unconstrained optimum
    if (vp.size == 0 or vp.min() >= 0.0) and (va.size == 0 or va.min() >= 0.0):
        if warm is not None:
            warm.clear()
        return zref.copy(), slack_agent, NOMINAL, False, 0.0
    # rows as  b.z (- b.z_k) (+ s) >= lb  with the offsets moved to the bound
    lbp = -R.pair_a - np.add.reduce(R.pair_b * (c[R.pair_i] - c[R.pair_j]), axis=1)
    lba = -R.agent_a - np.add.reduce(R.agent_b * cw[R.agent_j], axis=1)
    tol_p = _ROW_TOL * (1.0 + np.abs(lbp))
    tol_a = _ROW_TOL * (1.0 + np.abs(lba))
    work_p, work_a = vp < 0.0, va < 0.0
    if warm and warm["p"].size == vp.size and warm["a"].size == va.size:
        work_p |= warm["p"]
        work_a |= warm["a"]
    sparse_min = SPARSE_MIN_AGENTS if solver == "daqp" else 0
    for _ in range(_MAX_ROUNDS):
        x, slack = zref.copy(), np.zeros(R.agent_j.size)
        wp, wa = np.flatnonzero(work_p), np.flatnonzero(work_a)
        if not _solve_blocks(R, wp, wa, zref, lbp, lba, backend, x, slack, None, sparse_min):
            break  # infeasible (or failed) on a subset: decide on the full problem
        gp, ga = _lhs(R, x, x)
        # rows outside the working set that the answer violates (the working rows were the
        # solver's, held to its tolerance)
        bad_p = (gp < lbp - tol_p) & ~work_p
        bad_a = (ga + slack < lba - tol_a) & ~work_a
        if not (bad_p.any() or bad_a.any()):
            np.maximum.at(slack_agent, R.agent_j, np.maximum(slack, 0.0))
            if warm is not None:  # the rows that hold with equality (to 1e-6) at the answer
                warm["p"] = work_p & (gp <= lbp + 1e3 * tol_p)
                warm["a"] = work_a & (ga + slack <= lba + 1e3 * tol_a)
            return x, slack_agent, QP, False, 0.0
        work_p |= bad_p
        work_a |= bad_a
    return _least_infeasible(R, zref, lbp, lba, backend, solver, sparse_min)


def _least_infeasible(
    R: JointRows,
    zref: FloatArray,
    lbp: FloatArray,
    lba: FloatArray,
    backend: Backend,
    solver: str,
    sparse_min: int = 0,
) -> tuple[FloatArray, FloatArray, int, bool, float]:
    """Full problem, block by block: the QP, else its least-infeasible point (cbf_marl.qp)."""
    n = R.n
    x, slack = zref.copy(), np.zeros(R.agent_j.size)
    slack_agent = np.zeros(n)
    failed: list = []
    all_p, all_a = np.arange(R.pair_i.size), np.arange(R.agent_j.size)
    _solve_blocks(R, all_p, all_a, zref, lbp, lba, backend, x, slack, failed, sparse_min)
    status, infeasible, viol = QP, False, 0.0
    for H, f, A, lb, hard, obst, agents, soft in failed:
        # obstacle (hard agent) rows stay exact first, as policies.base.least_infeasible
        sol, v = least_infeasible(H, f, A, lb, solver, hard, obst)
        xb = sol.solution
        if xb is None:
            return np.zeros((n, 2)), slack_agent, BRAKE, True, float("inf")
        # stage 1 may find the rows satisfiable after all (a solver's false alarm)
        status = LEAST_INFEASIBLE
        infeasible = infeasible or v > 1e-6
        viol = max(viol, v)
        x[agents] = xb[: 2 * agents.size].reshape(-1, 2)
        slack[soft] = xb[2 * agents.size :]
    np.maximum.at(slack_agent, R.agent_j, np.maximum(slack, 0.0))
    return x, slack_agent, status, infeasible, viol
