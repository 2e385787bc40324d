"""Constraint rows of a joint QP as index arrays, and their exact solution by blocks.

A joint QP over n agents' controls z_j (Centralized, CCS2, PCCA) is

    min  sum_j |z_j - zref_j|^2 + rho sum_{soft rows} s_r^2
    s.t. a_jk + b_jk ((z_j + c_j) - (z_k + c_k)) >= 0                  pair rows (hard)
         a_r + b_r (z_j(r) + cw_j(r)) (+ s_r) >= 0                     agent rows

An *agent row* acts on one agent's control: the arena wall is a soft agent row (slack s_r),
another kind of per-agent constraint (a static obstacle) is a hard agent row: one more entry
in the ``agent_*`` arrays of :class:`JointRows`, nothing else changes.

:func:`solve_rows` solves it without ever forming the dense (rows x 2n) matrix:

* exact "nominal" shortcut: when zref (s = 0) satisfies every row it is the solution;
* exact constraint generation: solve with the rows violated at zref, add every row the answer
  violates, repeat (the reduced QP's feasible set is a superset, so an answer that satisfies
  every row is the optimum of the full QP);
* exact independent blocks: the cost is separable per agent, so the reduced QP splits into the
  connected components of the graph of agents that share a row, each solved alone.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from cbf_marl.policies.base import BRAKE, LEAST_INFEASIBLE, NOMINAL, QP, least_infeasible
from cbf_marl.qp import Solution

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
) -> bool:
    """Solve the QP restricted to rows rp, ra block by block into x (n, 2), slack (M,).

    The blocks are the connected components of the graph of agents that share a pair row;
    the cost is separable per agent, so solving them one by one is exact. With ``hard_out``
    a failed block is not an error: its (H, f, A, lb, hard, agents, soft) are appended.
    """
    agents = np.unique(np.concatenate([R.pair_i[rp], R.pair_j[rp], R.agent_j[ra]]))
    m = agents.size
    H, f, A, lb, hard, soft = _block_qp(R, agents, rp, ra, zref, lbp, lba)
    loc = np.empty(R.n, dtype=np.intp)
    loc[agents] = np.arange(m)
    lab = (
        component_labels(m, loc[R.pair_i[rp]], loc[R.pair_j[rp]]) if m >= BLOCK_MIN_AGENTS else None
    )
    if lab is None or lab.max(initial=0) == 0:  # one block: the whole reduced QP
        blocks = [(np.arange(m), np.arange(lb.size), np.arange(soft.size))]
    else:
        row_lab = np.concatenate([lab[loc[R.pair_i[rp]]], lab[loc[R.agent_j[ra]]]])
        slack_lab = row_lab[rp.size + np.flatnonzero(R.agent_soft[ra])]
        blocks = [
            (np.flatnonzero(lab == b), np.flatnonzero(row_lab == b), np.flatnonzero(slack_lab == b))
            for b in np.unique(lab)
        ]
    for q, rows, st in blocks:
        if len(blocks) == 1:
            Hb, fb, Ab, lbb = H, f, A, lb
        else:
            cols = np.concatenate([np.stack([2 * q, 2 * q + 1], 1).ravel(), 2 * m + st])
            Hb, fb, Ab, lbb = H[np.ix_(cols, cols)], f[cols], A[np.ix_(rows, cols)], lb[rows]
        sol = backend(Hb, fb, Ab, lbb)
        xb = sol.solution
        if xb is None:
            if hard_out is None:
                return False
            obst = np.concatenate([np.zeros(rp.size, bool), ~R.agent_soft[ra]])[rows]
            hard_out.append((Hb, fb, Ab, lbb, hard[rows], obst, agents[q], soft[st]))
            continue
        x[agents[q]] = xb[: 2 * q.size].reshape(-1, 2)
        slack[soft[st]] = xb[2 * q.size :]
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
    """Solve the joint QP of ``R`` (module docstring) exactly.

    Args:
        zref: (n, 2) cost centre; c: (n, 2) offsets of the pair rows; cw: (n, 2) of the agent rows.
        warm: a dict kept by the caller between calls on rows with the same identity (the same
            pairs in the same order, e.g. all pairs): the rows active at the last answer start
            the working set of the next call (still exact: any start set is; it only saves
            rounds of constraint generation).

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
    for _ in range(_MAX_ROUNDS):
        x, slack = zref.copy(), np.zeros(R.agent_j.size)
        if not _solve_blocks(
            R, np.flatnonzero(work_p), np.flatnonzero(work_a), zref, lbp, lba, backend, x, slack
        ):
            break  # infeasible (or failed) on a subset: decide on the full problem
        gp, ga = _lhs(R, x, x)
        bad_p = gp < lbp - tol_p
        bad_a = ga + slack < lba - tol_a
        if not (bad_p.any() or bad_a.any()):
            np.maximum.at(slack_agent, R.agent_j, np.maximum(slack, 0.0))
            if warm is not None:  # the rows that hold with equality (to 1e-6) at the answer
                warm["p"] = work_p & (gp <= lbp + 1e3 * tol_p)
                warm["a"] = work_a & (ga + slack <= lba + 1e3 * tol_a)
            return x, slack_agent, QP, False, 0.0
        work_p |= bad_p
        work_a |= bad_a
    return _least_infeasible(R, zref, lbp, lba, backend, solver)


def _least_infeasible(
    R: JointRows,
    zref: FloatArray,
    lbp: FloatArray,
    lba: FloatArray,
    backend: Backend,
    solver: str,
) -> tuple[FloatArray, FloatArray, int, bool, float]:
    """Full problem, block by block: the QP, else its least-infeasible point (cbf_marl.qp)."""
    n = R.n
    x, slack = zref.copy(), np.zeros(R.agent_j.size)
    slack_agent = np.zeros(n)
    failed: list = []
    all_p, all_a = np.arange(R.pair_i.size), np.arange(R.agent_j.size)
    _solve_blocks(R, all_p, all_a, zref, lbp, lba, backend, x, slack, failed)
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
