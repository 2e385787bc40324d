"""Many small QPs at once: a primal-dual active set vectorised over the batch (opt-in).

The batched filters (:mod:`cbf_marl.policies.batch`) solve thousands of QPs per lock-step
sample, each of the form of :mod:`cbf_marl.qp`

    minimise    1/2 z' diag(hd) z + f'z
    subject to  A z >= lb

with the *same* diagonal H for all of them and a few rows active at the optimum (DF/DR: 3
variables and N rows; Centralized/CCS2/PCCA at N = 5: 15 variables, 15 rows; measured on
random-action states: 1-3 active rows, rarely 6). :func:`solve_batch` solves them all at once in
numpy, through the dual. With z* = -f / hd the unconstrained minimiser, G = A H^-1 A' and
r0 = A z* - lb (the rows' values at z*), every z = z* + H^-1 A' lam gives A z - lb = r0 + G lam,
and the KKT conditions are

    lam >= 0,   r = r0 + G lam >= 0,   lam_i r_i = 0.

A primal-dual active set (Hintermueller, Ito & Kunisch 2002, for this LCP) guesses the active
set S (first the rows violated at z*), solves G_SS lam_S = -r0_S (a small Cholesky, vectorised
over the batch), and updates S <- {i in S: lam_i > 0} | {i not in S: r_i < 0} until it stops
changing. Each item that converges is **checked** on its own rows with its explicit z:
``A z - lb >= -tol (1 + |lb|)``, ``lam >= -tol (1 + max lam)``, ``|A_S z - lb_S| <= tol (1 +
|lb_S|)`` (tol = 1e-9): the KKT conditions of a strictly convex QP, so z is its unique optimum
to that tolerance (the same optimum as DAQP's to solver tolerance, not the same floats).

Items that do not converge in ``max_iter`` rounds, need more than ``max_active`` active rows, hit
a singular G_SS (linearly dependent active rows) or fail the check are **not** answered here
(``found`` False): :func:`solve_stack_pdas` hands them to :func:`cbf_marl.qp.solve_stack`
(DAQP), and what DAQP cannot solve either (infeasible QPs) goes to the filters' documented
least-infeasible / braking fallback as before.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from cbf_marl.qp import solve_stack

FloatArray = NDArray[np.float64]

#: KKT tolerance of the final check (relative to 1 + |lb| for rows, 1 + max lam for lam)
KKT_TOL = 1e-9
#: a Cholesky pivot below this times its diagonal: linearly dependent active rows (singular)
_PIVOT_TOL = 1e-12


def _zeros(shape: tuple[int, ...]) -> FloatArray:
    """np.zeros by malloc and a fill: fresh zero pages (calloc) fault on first write, which
    measured 1.5 ms against 0.26 ms for a (15361, 15) buffer here, step after step."""
    a = np.empty(shape)
    a.fill(0.0)
    return a


class BatchSolution(NamedTuple):
    """found (K,) bool; X (K, nz) the optima where found (zeros elsewhere); lam (K, m) the rows'
    multipliers where found; iterations (K,) rounds used (0: not found)."""

    found: NDArray[np.bool_]
    X: FloatArray
    lam: FloatArray
    iterations: NDArray[np.int64]


def _cholesky_solve(
    G: FloatArray, rhs: FloatArray
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Solve G x = rhs for K symmetric (q, q) systems laid out batch-last (G (q, q, K), rhs
    (q, K)) by a vectorised Cholesky. Returns (x (q, K), ok (K,)): ok False where a pivot is
    below ``_PIVOT_TOL`` times its diagonal (not positive definite: x is meaningless there)."""
    q, K = rhs.shape
    L = _zeros((q, q, K))
    ok = np.ones(K, dtype=bool)
    for j in range(q):
        Lj = L[j, :j]
        d = G[j, j] - np.add.reduce(Lj * Lj, axis=0) if j else G[j, j].copy()
        ok &= d > _PIVOT_TOL * G[j, j]
        Ljj = np.sqrt(np.where(ok, d, 1.0))
        L[j, j] = Ljj
        if j + 1 < q:
            col = G[j + 1 :, j]
            if j:
                col = col - np.add.reduce(L[j + 1 :, :j] * Lj[None], axis=1)
            L[j + 1 :, j] = col / Ljj
    y = np.empty((q, K))
    for j in range(q):  # L y = rhs
        s = rhs[j] - np.add.reduce(L[j, :j] * y[:j], axis=0) if j else rhs[j]
        y[j] = s / L[j, j]
    x = np.empty((q, K))
    for j in range(q - 1, -1, -1):  # L' x = y
        s = y[j] - np.add.reduce(L[j + 1 :, j] * x[j + 1 :], axis=0) if j + 1 < q else y[j]
        x[j] = s / L[j, j]
    return x, ok


def _slots(
    S: NDArray[np.bool_], q: int
) -> tuple[NDArray[np.intp], NDArray[np.bool_], tuple[NDArray[np.intp], ...]]:
    """The active rows of each item as (idx (K, q), valid (K, q), (k, i, slot)): row indices
    in ascending order in the first |S_k| slots (row 0 in the padding); item k's row i is in
    slot ``slot`` (the nonzeros of S, for scattering back)."""
    K = S.shape[0]
    k, i = np.nonzero(S)
    slot = (np.cumsum(S, axis=1) - 1)[k, i]
    idx = np.zeros((K, q), dtype=np.intp)
    idx[k, slot] = i
    return idx, np.arange(q) < np.count_nonzero(S, axis=1)[:, None], (k, i, slot)


class ItemGroups:
    """Items k -> their matrix A[item[k]] (T matrices), for products without gathering A per
    item: the items of one matrix get columns 0, 1, ... (``slot``) of one (T, n, c) block."""

    def __init__(self, item: NDArray[np.intp], T: int) -> None:
        K = item.size
        self.item, self.T = item, T
        self.identity = K == T and bool(np.all(item == np.arange(K)))
        if self.identity:
            self.slot, self.c = np.zeros(K, dtype=np.intp), 1
            return
        if K > 1 and bool(np.all(item[1:] >= item[:-1])):  # sorted (the filters' np.nonzero)
            self.slot = np.arange(K) - np.searchsorted(item, item)
        else:
            order = np.argsort(item, kind="stable")
            first = np.searchsorted(item[order], np.arange(T))
            self.slot = np.empty(K, dtype=np.intp)
            self.slot[order] = np.arange(K) - first[item[order]]
        self.c = int(self.slot.max(initial=0)) + 1

    def matvec(self, A: FloatArray, V: FloatArray) -> FloatArray:
        """(K, rows) = A[item[k]] @ V[k] for A (T, rows, cols), V (K, cols)."""
        if self.identity:
            return np.matmul(A, V[..., None])[..., 0]
        Vg = _zeros((self.T, V.shape[1], self.c))
        Vg[self.item, :, self.slot] = V
        return np.matmul(A, Vg)[self.item, :, self.slot]


class _Batch:
    """The data of :func:`solve_batch`: products on a set of active rows for items w."""

    def __init__(self, hd: FloatArray, f: FloatArray, A: FloatArray, lb: FloatArray,
                 item: NDArray[np.intp]) -> None:
        T, m, nz = A.shape
        self.A, self.item, self.lb, self.m = A, item, lb, m
        self.K = f.shape[0]
        self.grp = ItemGroups(item, T)
        self.hinv = 1.0 / hd
        self.sqrt_hinv = np.sqrt(self.hinv)
        # the rows scaled by H^-1/2, flat, and a zero row (index T m) for padded slots
        self.rows = np.empty((T * m + 1, nz))
        self.rows[-1] = 0.0
        np.multiply(A.reshape(T * m, nz), self.sqrt_hinv, out=self.rows[:-1])
        self.zs = -f * self.hinv
        self.r0 = self.grp.matvec(A, self.zs) - lb  # row values at z*
        self.rtol = KKT_TOL * (1.0 + np.abs(lb))

    def on_set(
        self, w: NDArray[np.intp], S: NDArray[np.bool_]
    ) -> tuple[FloatArray, FloatArray, FloatArray, NDArray[np.bool_]]:
        """For items w with active sets S (Kw, m): lam with G_SS lam_S = -r0_S (0 off S),
        z = z* + H^-1 A_S' lam_S, r = A z - lb, ok (False: G_SS singular). Items are solved
        in groups of equal |S| (no padding work)."""
        every = w.size == self.K  # w = arange(K): no copies
        cnt = np.count_nonzero(S, axis=1)
        lam = _zeros((w.size, self.m))
        ok = np.ones(w.size, dtype=bool)
        dz = _zeros((w.size, self.zs.shape[1]))  # H^-1/2 A_S' lam_S
        r0w = self.r0 if every else self.r0[w]
        k, i = np.nonzero(S)  # item-major, rows ascending
        base = ((self.item if every else self.item[w]) * self.m)[k] + i  # flat row index
        offs = np.cumsum(cnt) - cnt  # item j's nonzeros: offs[j], ..., offs[j] + cnt[j] - 1
        for q in np.unique(cnt):
            if q == 0:
                continue
            sel = np.flatnonzero(cnt == q)  # items with q active rows, in order
            nq = sel.size
            take = (offs[sel][:, None] + np.arange(q)).ravel()
            kt, itk = k[take], i[take]
            As = np.take(self.rows, base[take], axis=0).reshape(nq, q, -1)
            Gs = np.matmul(As, As.transpose(0, 2, 1))  # G_SS = A_S H^-1 A_S'
            rhs = -r0w[kt, itk].reshape(nq, q)
            if q == 1:
                g = Gs[:, 0, 0]
                good = g > _PIVOT_TOL
                lq = (rhs[:, 0] / np.where(good, g, 1.0))[:, None]
            else:
                x, good = _cholesky_solve(np.ascontiguousarray(Gs.transpose(1, 2, 0)), rhs.T)
                lq = x.T
            ok[sel] = good
            lam[kt, itk] = lq.ravel()
            dz[sel] = np.matmul(lq[:, None, :], As)[:, 0]
        z = (self.zs if every else self.zs[w]) + self.sqrt_hinv * dz
        if every:
            r = self.grp.matvec(self.A, z) - self.lb
        else:
            r = np.matmul(self.A[self.item[w]], z[..., None])[..., 0] - self.lb[w]
        return lam, z, r, ok

    def kkt(
        self, w: NDArray[np.intp], S: NDArray[np.bool_], lam: FloatArray, z: FloatArray,
        r: FloatArray,
    ) -> NDArray[np.bool_]:
        """The KKT conditions on each item's own rows with its explicit z (module docstring)."""
        rt = self.rtol if w.size == self.K else self.rtol[w]
        ltol = KKT_TOL * (1.0 + lam.max(axis=1, initial=0.0))
        # off S: r >= -tol; on S: |r| <= tol (NaN fails both)
        rows_ok = np.all(np.where(S, np.abs(r), -r) <= rt, axis=1)
        return rows_ok & (lam.min(axis=1, initial=0.0) >= -ltol) & np.isfinite(z).all(axis=1)


def solve_batch(
    hd: FloatArray,
    f: FloatArray,
    A: FloatArray,
    lb: FloatArray,
    item: NDArray[np.intp] | None = None,
    max_iter: int = 20,
    max_active: int = 8,
    pdas_rounds: int = 4,
    min_batch: int = 64,
) -> BatchSolution:
    """K QPs min 1/2 z' diag(hd) z + f[k]'z s.t. A[item[k]] z >= lb[k] (module docstring).

    Args:
        hd: (nz,) the diagonal of H, > 0, shared by all items.
        f: (K, nz); lb: (K, m).
        A: (T, m, nz) constraint matrices; item (K,) the matrix of each QP (None: A[k], T = K).
            Items sharing a matrix (PCCA's hosts of one trial) share its products (no
            per-item copy of A).
        max_iter: rounds of the Lawson-Hanson phase before an item is given up.
        max_active: the largest active set tried (larger: given up).
        pdas_rounds: rounds of the primal-dual active set; the items it leaves (it may cycle)
            start again from lam = 0 with Lawson & Hanson's one-row-at-a-time rule on the
            dual (finite on a positive definite G), vectorised the same way.
        min_batch: once fewer items than this are left, they are left (``found`` False): a
            round of numpy calls costs more than DAQP on a handful of QPs.
    """
    K, nz = f.shape
    m = lb.shape[1]
    X = _zeros((K, nz))
    lam_out = _zeros((K, m))
    iters = np.zeros(K, dtype=np.int64)
    found = np.zeros(K, dtype=bool)
    if K == 0:
        return BatchSolution(found, X, lam_out, iters)
    if item is not None:
        item = np.asarray(item, dtype=np.intp)
        used, inv = np.unique(item, return_inverse=True)
        if used.size < A.shape[0] // 2:  # only the matrices some item uses
            A, item = A[used], inv
    else:
        item = np.arange(K)
    bt = _Batch(hd, f, A, lb, item)

    def done(w: NDArray[np.intp], lam: FloatArray, z: FloatArray, it: int) -> None:
        X[w], lam_out[w], iters[w], found[w] = z, lam, it, True

    # primal-dual active set from the rows violated at z*
    w = np.arange(K)
    S = bt.r0 < 0.0
    it = 0
    for it in range(1, pdas_rounds + 1):
        small = np.count_nonzero(S, axis=1) <= max_active
        w, S = w[small], S[small]
        if w.size == 0:
            break
        lam, z, r, ok = bt.on_set(w, S)
        conv = ok & bt.kkt(w, S, lam, z, r)
        done(w[conv], lam[conv], z[conv], it)
        S = (S & (lam > 0.0)) | (~S & (r < -bt.rtol[w]))
        w, S = w[~conv], S[~conv]
        if w.size < max(min_batch, 1):
            return BatchSolution(found, X, lam_out, iters)
    # Lawson-Hanson on the dual for the rest, from lam = 0
    w = np.flatnonzero(~found)
    S = np.zeros((w.size, m), dtype=bool)
    lam = _zeros((w.size, m))
    for it2 in range(1, max_iter + 1):
        if w.size < max(min_batch, 1):
            break
        s, z, r, ok = bt.on_set(w, S)
        rows = np.arange(w.size)
        full = ok & np.all(~S | (s > 0.0), axis=1)  # the solution on S is dual feasible
        conv = full & bt.kkt(w, S, s, z, r)
        done(w[conv], s[conv], z[conv], it + it2)
        j = np.argmin(r, axis=1)  # the most violated row joins S
        add = full & ~conv & (r[rows, j] < -bt.rtol[w][rows, j]) & ~S[rows, j]
        lam = np.where(full[:, None], s, lam)
        S[rows[add], j[add]] = True
        part = ok & ~full  # step from lam towards s until an S row's multiplier reaches 0
        if part.any():
            lp, sp, Sp = lam[part], s[part], S[part]
            block = Sp & (sp <= 0.0)
            ratio = np.where(block, lp / np.where(block, lp - sp, 1.0), np.inf)
            i0 = np.argmin(ratio, axis=1)
            alpha = ratio[np.arange(i0.size), i0][:, None]
            lp = lp + alpha * (sp - lp)
            lp[np.arange(i0.size), i0] = 0.0
            Sp &= lp > 0.0
            lam[part], S[part] = np.where(Sp, lp, 0.0), Sp
        keep = (add | part) & (np.count_nonzero(S, axis=1) <= max_active)
        w, S, lam = w[keep], S[keep], lam[keep]
    return BatchSolution(found, X, lam_out, iters)


def solve_stack_pdas(
    H: FloatArray,
    f: FloatArray,
    A: FloatArray,
    lb: FloatArray,
    solver: str = "daqp",
    item: NDArray[np.intp] | None = None,
) -> tuple[NDArray[np.bool_], FloatArray]:
    """:func:`cbf_marl.qp.solve_stack`'s (found, X) by :func:`solve_batch`, the items it does
    not answer by ``solve_stack(..., solver)`` (DAQP by default). ``A`` (T, m, n) with ``item``
    (K,) as in :func:`solve_batch` (None: A (K, m, n)). The same optimum as ``solve_stack`` to
    solver tolerance (not the same floats); a problem not found is infeasible or failed in
    ``solver`` too."""
    sol = solve_batch(np.diag(H).copy(), f, A, lb, item)
    found, X = sol.found, sol.X
    rest = np.flatnonzero(~found)
    if rest.size:
        Ar = A[rest] if item is None else A[np.asarray(item)[rest]]
        fr, Xr = solve_stack(H, f[rest], Ar, lb[rest], solver)
        X[rest[fr]] = Xr[fr]
        found = found.copy()
        found[rest[fr]] = True
    return found, X


#: the QP paths of the batched filters: "loop" (the filter's own solver on every QP, the
#: per-trial floats bit for bit) or "pdas" (:func:`solve_stack_pdas`)
BATCH_SOLVERS: tuple[str, ...] = ("loop", "pdas")


def check_batch_solver(batch_solver: str) -> str:
    """``batch_solver`` if it is one of :data:`BATCH_SOLVERS`, else ValueError."""
    if batch_solver not in BATCH_SOLVERS:
        raise ValueError(
            f"batch_solver must be one of {', '.join(BATCH_SOLVERS)}, got {batch_solver!r}"
        )
    return batch_solver
