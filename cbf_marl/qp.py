"""The one module that talks to QP solvers.

Every CBF filter of the package reduces to the small dense QP

    minimise    1/2 z^T H z + f^T z
    subject to  A z >= lb

with H diagonal positive definite. :func:`solve` returns a :class:`Solution`; solver errors
never leak (they become ``status="failed"`` or a :class:`QPError`).

When the QP is infeasible, :func:`solve_least_infeasible` returns the least-infeasible point,
lexicographically: first the smallest sum of squared violations of the hard rows, then the best
cost among the points that achieve it (two QPs, both always feasible):

    stage 1:  min_{z,e} |e|^2 + eps (z - z*)^T H (z - z*)   s.t.  A z + e >= lb
    stage 2:  min_z 1/2 z^T H z + f^T z                       s.t.  A z >= lb - e* - tol

where z* = -H^{-1} f is the unconstrained minimiser. (The paper used the ODYS solver's "least
infeasible" mode, whose exact definition it does not give.)

Solvers, selectable by name (:data:`SOLVERS`): ``"daqp"`` (DAQP's native API: dual active set,
exact on these problems, the default and the fastest measured here, see ``benchmarks/``), and any
solver known to qpsolvers by its qpsolvers name (``"clarabel"``, ``"quadprog"``, ``"osqp"``...),
used as cross-checks.

:func:`solve_sparse` is the path for large sparse QPs (a joint QP's block over hundreds of
agents, where dense DAQP costs seconds): Clarabel's interior point on scipy.sparse matrices at
tight tolerances, then an exact *polish* on the rows it finds active (one sparse KKT solve,
kept only when its multipliers and every row check out), so the answer equals the dense one to
round-off (tests/test_scale.py).
"""

from __future__ import annotations

import ctypes
import importlib.metadata
import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import clarabel
import daqp
import numpy as np
import qpsolvers
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

_INF = 1e30  # DAQP's "no upper bound"


class QPError(RuntimeError):
    """Base error of the QP layer."""


class UnknownSolverError(QPError, ValueError):
    """A solver name that is not available."""


@dataclass
class Solution:
    """Result of one QP.

    Attributes:
        x: the primal solution, shape (n,), or None when none was found.
        status: ``"optimal"``, ``"infeasible"`` or ``"failed"`` (any other solver outcome).
        iterations: solver iterations (-1 when the backend does not say).
    """

    x: FloatArray | None
    status: str
    iterations: int = -1

    @property
    def found(self) -> bool:
        return self.status == "optimal" and self.x is not None

    @property
    def solution(self) -> FloatArray | None:
        """``x`` when an optimum was found, else None (one check that also narrows the type)."""
        return self.x if self.found else None


_UB: dict[int, FloatArray] = {}


def _solve_daqp(H: FloatArray, f: FloatArray, A: FloatArray, lb: FloatArray) -> Solution:
    m = lb.shape[0]
    ub = _UB.get(m)
    if ub is None:
        ub = _UB[m] = np.full(m, _INF)
    try:
        x, _fval, exitflag, info = daqp.solve(H, f, A, ub, lb)
    except Exception as exc:  # noqa: BLE001 - backend errors must not leak
        return Solution(None, f"failed: {exc}")
    if exitflag == 1:
        return Solution(np.asarray(x, dtype=float), "optimal", int(info.get("iterations", -1)))
    if exitflag == -1:
        return Solution(None, "infeasible", int(info.get("iterations", -1)))
    return Solution(None, f"failed: daqp exitflag {exitflag}", int(info.get("iterations", -1)))


def solve_daqp_warm(
    H: FloatArray, f: FloatArray, A: FloatArray, lb: FloatArray, sense: NDArray[np.int32]
) -> tuple[FloatArray | None, FloatArray | None]:
    """Native DAQP with its own warm start: ``sense`` 3 marks a row of the start working set
    (active at its lower bound), 0 a free one; any start set gives the same optimum. Returns
    (x, the rows' multipliers: non-zero on the active rows), or (None, None) when DAQP finds
    no optimum (infeasible or failed)."""
    m = lb.shape[0]
    ub = _UB.get(m)
    if ub is None:
        ub = _UB[m] = np.full(m, _INF)
    try:
        x, _fval, exitflag, info = daqp.solve(H, f, A, ub, lb, sense)
    except Exception:  # noqa: BLE001 - backend errors must not leak
        return None, None
    if exitflag != 1:
        return None, None
    return x, info["lam"]


#: extra settings per qpsolvers backend: high accuracy, as these are used as references
_QPSOLVERS_SETTINGS: dict[str, dict[str, Any]] = {
    "clarabel": {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10},
}


def _qpsolvers_raw(
    name: str,
) -> Callable[[FloatArray, FloatArray, FloatArray, FloatArray], Solution]:
    def _solve(H: FloatArray, f: FloatArray, A: FloatArray, lb: FloatArray) -> Solution:
        problem = qpsolvers.Problem(H, f, G=-A, h=-lb)
        try:
            sol = qpsolvers.solve_problem(problem, solver=name, **_QPSOLVERS_SETTINGS.get(name, {}))
        except Exception as exc:  # noqa: BLE001 - backend errors must not leak
            return Solution(None, f"failed: {exc}")
        if sol.found and sol.x is not None and np.all(np.isfinite(sol.x)):
            return Solution(np.asarray(sol.x, dtype=float), "optimal")
        return Solution(None, "failed")

    return _solve


def _qpsolvers_backend(
    name: str,
) -> Callable[[FloatArray, FloatArray, FloatArray, FloatArray], Solution]:
    raw = _qpsolvers_raw(name)

    def _solve(H: FloatArray, f: FloatArray, A: FloatArray, lb: FloatArray) -> Solution:
        sol = raw(H, f, A, lb)
        if sol.found:
            return sol
        # qpsolvers does not report infeasibility uniformly: decide it with stage 1
        rows = np.arange(A.shape[0])
        z, e = _stage1(A, lb, np.diag(H).copy(), np.zeros(A.shape[1]), rows, raw)
        infeasible = z is not None and float(np.max(e, initial=0.0)) > 1e-7
        return Solution(None, "infeasible" if infeasible else sol.status)

    return _solve


def _clarabel_settings() -> clarabel.DefaultSettings:
    s = clarabel.DefaultSettings()
    s.verbose = False
    s.max_threads = 1  # the machine is shared; one thread is also reproducible
    # tight: the objective of a large block is ~1e6, so the default relative gap is ~1e-2 in
    # the controls (measured); these give ~1e-7 before the polish
    s.tol_gap_abs, s.tol_gap_rel, s.tol_feas, s.tol_ktratio = 1e-12, 1e-14, 1e-12, 1e-12
    s.max_iter = 100
    return s


_POLISH_TOL = 1e-9


def _polish(
    hdiag: FloatArray, f: FloatArray, A: sp.csr_matrix, lb: FloatArray, x: FloatArray, y: FloatArray
) -> FloatArray | None:
    """The exact optimum on the rows an interior-point answer (x, duals y) finds active, or None.

    With H = diag(d), active rows S and z* = -f / d: (A_S D^-1 A_S') lam = lb_S - A_S z*,
    z = z* + D^-1 A_S' lam, kept only when lam >= 0 and every row holds (the KKT conditions, to
    round-off). S: the rows whose dual exceeds their slack; if that fails, also the rows with a
    slack below 1e-6 (relative). A singular system (degenerate rows) fails.
    """
    slack = A @ x - lb
    zstar = -f / hdiag
    scale = 1.0 + np.abs(lb)
    first = y > slack
    for S in (first, first | (slack <= 1e-6 * scale)):
        idx = np.flatnonzero(S)
        lam, z = np.zeros(0), zstar
        if idx.size:
            As = A[idx]
            M = (As @ sp.diags(1.0 / hdiag) @ As.T).tocsc()
            try:
                lam = spla.splu(M).solve(lb[idx] - As @ zstar)
            except RuntimeError:  # singular: degenerate active rows
                continue
            z = zstar + (As.T @ lam) / hdiag
        lam_tol = _POLISH_TOL * (1.0 + np.abs(lam).max(initial=0.0))
        if (
            np.all(np.isfinite(z))
            and lam.min(initial=0.0) >= -lam_tol
            and np.all(A @ z - lb >= -_POLISH_TOL * scale)
        ):
            return z
    return None


def solve_sparse(hdiag: FloatArray, f: FloatArray, A: sp.spmatrix, lb: FloatArray) -> Solution:
    """Solve min 1/2 z' diag(hdiag) z + f'z s.t. A z >= lb, A sparse (module docstring).

    Status ``"optimal"`` (the polished answer, else Clarabel's to its tolerance),
    ``"infeasible"`` (Clarabel's certificate) or ``"failed"``; never raises.
    """
    Ar = sp.csr_matrix(A)
    try:
        solver = clarabel.DefaultSolver(
            sp.diags(hdiag, format="csc"),
            f,
            sp.csc_matrix(-Ar),
            -lb,
            [clarabel.NonnegativeConeT(lb.size)],
            _clarabel_settings(),
        )
        r = solver.solve()
    except Exception as exc:  # noqa: BLE001 - backend errors must not leak
        return Solution(None, f"failed: {exc}")
    status = str(r.status)
    if status == "PrimalInfeasible":
        return Solution(None, "infeasible", int(r.iterations))
    if status not in ("Solved", "AlmostSolved"):
        return Solution(None, f"failed: clarabel {status}", int(r.iterations))
    x = np.asarray(r.x, dtype=float)
    z = _polish(hdiag, f, Ar, lb, x, np.asarray(r.z, dtype=float))
    if z is None:
        if status != "Solved" or np.any(Ar @ x - lb < -1e-7 * (1.0 + np.abs(lb))):
            return Solution(None, f"failed: clarabel {status}, not polished", int(r.iterations))
        z = x
    return Solution(z, "optimal", int(r.iterations))


#: solver registry: name -> backend. Any other name is tried through qpsolvers.
SOLVERS: dict[str, Callable[[FloatArray, FloatArray, FloatArray, FloatArray], Solution]] = {
    "daqp": _solve_daqp,
}


def available_solvers() -> list[str]:
    """Names accepted by :func:`solve`: the native ones and those qpsolvers has installed."""
    return sorted(set(SOLVERS) | set(qpsolvers.available_solvers))


def get_backend(
    solver: str,
) -> Callable[[FloatArray, FloatArray, FloatArray, FloatArray], Solution]:
    """The backend function for ``solver``; raises UnknownSolverError listing the known names."""
    if solver in SOLVERS:
        return SOLVERS[solver]
    if solver in qpsolvers.available_solvers:
        backend = _qpsolvers_backend(solver)
        SOLVERS[solver] = backend
        return backend
    raise UnknownSolverError(f"solver must be one of {available_solvers()}, got {solver!r}")


def solve(
    H: FloatArray, f: FloatArray, A: FloatArray, lb: FloatArray, solver: str = "daqp"
) -> Solution:
    """Solve min 1/2 z'Hz + f'z s.t. A z >= lb with the named solver.

    Args:
        H: (n, n) positive definite; f: (n,); A: (m, n); lb: (m,).
    """
    return get_backend(solver)(H, f, A, lb)


#: criteria of the least-infeasible stage 1: the sum of squared violations (the default), or
#: the largest violation (L-infinity)
LEAST_INFEASIBLE_CRITERIA: tuple[str, ...] = ("sum_sq", "linf")


def check_criterion(criterion: str) -> str:
    """``criterion`` if it is one of :data:`LEAST_INFEASIBLE_CRITERIA`, else ValueError."""
    if criterion not in LEAST_INFEASIBLE_CRITERIA:
        raise ValueError(
            f"least_infeasible must be one of {', '.join(LEAST_INFEASIBLE_CRITERIA)}, "
            f"got {criterion!r}"
        )
    return criterion


def _stage1(
    A: FloatArray,
    lb: FloatArray,
    Hdiag: FloatArray,
    z_ref: FloatArray,
    rows: NDArray[np.intp],
    backend: Callable[[FloatArray, FloatArray, FloatArray, FloatArray], Solution],
    linf: bool = False,
    eps: float = 1e-6,
) -> tuple[FloatArray | None, FloatArray]:
    """Stage 1: min |e|^2 + eps (z - z_ref)' diag(Hdiag) (z - z_ref) s.t. A z + E e >= lb.

    ``rows`` are the rows that get a violation variable (the others stay hard): one e_r per
    row (the sum of squared violations), or with ``linf`` one bound t shared by all of them
    (A z + t >= lb: the largest violation), and then e_r = t on every such row, so that stage 2
    relaxes each by the least largest violation. Returns (z, e_full) with e_full of shape (m,)
    (zeros outside ``rows``), or (None, inf).
    """
    m, n = A.shape
    k = 1 if linf else rows.size
    H1 = np.zeros((n + k, n + k))
    H1[np.arange(n), np.arange(n)] = eps * Hdiag
    H1[np.arange(n, n + k), np.arange(n, n + k)] = 2.0
    f1 = np.concatenate([-eps * Hdiag * z_ref, np.zeros(k)])
    E = np.zeros((m, k))
    E[rows, 0 if linf else np.arange(k)] = 1.0
    x = backend(H1, f1, np.hstack([A, E]), lb).solution
    if x is None:
        return None, np.full(m, np.inf)
    e = np.zeros(m)
    e[rows] = np.maximum(x[n:], 0.0)  # broadcast: t on every row with linf
    return x[:n], e


def solve_least_infeasible(
    H: FloatArray,
    f: FloatArray,
    A: FloatArray,
    lb: FloatArray,
    solver: str = "daqp",
    hard: NDArray[np.bool_] | None = None,
    tol: float = 1e-9,
    criterion: str = "sum_sq",
) -> tuple[Solution, float]:
    """The least-infeasible point of min 1/2 z'Hz + f'z s.t. A z >= lb (module docstring).

    Args:
        H: diagonal positive definite (n, n); f: (n,); A: (m, n); lb: (m,).
        hard: mask of the rows whose violation is minimised in stage 1; the other rows stay
            hard in both stages (default: every row may be violated).
        tol: relative slack added in stage 2 so that it stays feasible despite round-off.
        criterion: what stage 1 minimises: ``"sum_sq"``, the sum of squared violations (the
            default), or ``"linf"``, the largest violation; stage 2 then minimises the cost
            within those violations.

    Returns:
        (solution, violation): violation is the largest violation max(lb - A z, 0) over rows.
    """
    backend = get_backend(solver)
    Hdiag = np.diag(H).copy()
    z_ref = -f / Hdiag  # unconstrained minimiser (H diagonal)
    rows = np.arange(A.shape[0]) if hard is None else np.flatnonzero(hard)
    z1, e = _stage1(A, lb, Hdiag, z_ref, rows, backend, check_criterion(criterion) == "linf")
    if z1 is None:
        return Solution(None, "failed: least-infeasible stage 1"), float("inf")
    s2 = backend(H, f, A, lb - e - tol * (1.0 + np.abs(lb)))
    x2 = s2.solution
    x = z1 if x2 is None else x2
    violation = float(np.max(lb - A @ x, initial=0.0))
    return Solution(x, "optimal", s2.iterations), max(violation, 0.0)


def solve_stack(
    H: FloatArray, f: FloatArray, A: FloatArray, lb: FloatArray, solver: str = "daqp"
) -> tuple[NDArray[np.bool_], FloatArray]:
    """K QPs with one H (f (K, n), A (K, m, n), lb (K, m)): (found (K,), X (K, n)) with
    ``X[k] = solve(H, f[k], A[k], lb[k], solver).solution`` where it is not None, with less
    wrapping per problem for DAQP (solutions copied into one array: measured 2-3 us less per
    problem than keeping each solver output alive).

    A problem not found (infeasible or failed) carries no status: ask :func:`solve` for it.
    """
    K, n = f.shape
    found = np.zeros(K, dtype=bool)
    X = np.zeros((K, n))
    backend = get_backend(solver)
    if backend is not _solve_daqp:
        for k in range(K):
            x = backend(H, f[k], A[k], lb[k]).solution
            if x is not None:
                X[k], found[k] = x, True
        return found, X
    m = lb.shape[1]
    ub = _UB.get(m)
    if ub is None:
        ub = _UB[m] = np.full(m, _INF)
    if (
        K
        and A.shape == (K, m, n)
        and H.shape == (n, n)
        and lb.shape == (K, m)
        and _float64_rows(H, f, A, lb)
        and _daqp_c() is not None
    ):
        return _daqp_c_stack(H, f, A, lb, ub)
    daqp_solve = daqp.solve
    for k in range(K):
        try:
            x, _fval, exitflag, _info = daqp_solve(H, f[k], A[k], ub, lb[k])
        except Exception:  # noqa: BLE001, S112 - as in _solve_daqp: no solution
            continue
        if exitflag == 1:
            X[k], found[k] = x, True
    return found, X


# DAQP's C entry point in a tight loop (solve_stack). daqp.solve builds a DAQPProblem, the
# default DAQPSettings and a DAQPResult around the caller's arrays and calls daqp_quadprog;
# _daqp_c_stack builds them once and, per problem, points them at row k of the caller's stacks
# and calls daqp_quadprog through ctypes: the same C call on the same bytes, so the same floats
# (bit for bit, checked against daqp.solve when first used), with ~1 us of Python per problem
# instead of ~4 us. Only for the DAQP versions whose struct layouts are written below (the
# layout is not part of DAQP's Python API); any other version takes daqp.solve.

#: DAQP versions whose DAQPProblem / DAQPSettings / DAQPResult layouts are those below
_DAQP_C_VERSIONS = ("0.11.0",)


class _DaqpProblem(ctypes.Structure):
    _fields_ = [
        ("n", ctypes.c_int), ("m", ctypes.c_int), ("ms", ctypes.c_int),
        ("H", ctypes.c_void_p), ("f", ctypes.c_void_p), ("A", ctypes.c_void_p),
        ("bupper", ctypes.c_void_p), ("blower", ctypes.c_void_p), ("sense", ctypes.c_void_p),
        ("break_points", ctypes.c_void_p), ("nh", ctypes.c_int), ("problem_type", ctypes.c_int),
    ]


class _DaqpSettings(ctypes.Structure):
    _fields_ = [
        *[(k, ctypes.c_double) for k in ("primal_tol", "dual_tol", "zero_tol", "pivot_tol",
                                         "progress_tol")],
        ("cycle_tol", ctypes.c_int), ("iter_limit", ctypes.c_int),
        *[(k, ctypes.c_double) for k in ("fval_bound", "eps_prox", "eta_prox", "rho_soft",
                                         "rel_subopt", "abs_subopt", "sing_tol", "refactor_tol",
                                         "time_limit", "w_soft")],
        ("eq_reduction", ctypes.c_int), ("presolve", ctypes.c_int),
        ("_spare", ctypes.c_char * 256),  # room should a build's struct be longer
    ]


class _DaqpResult(ctypes.Structure):
    _fields_ = [
        ("x", ctypes.c_void_p), ("lam", ctypes.c_void_p), ("fval", ctypes.c_double),
        ("soft_slack", ctypes.c_double), ("exitflag", ctypes.c_int), ("iter", ctypes.c_int),
        ("nodes", ctypes.c_int), ("solve_time", ctypes.c_double),
        ("setup_time", ctypes.c_double), ("_spare", ctypes.c_char * 256),
    ]


#: [the C entry (function, settings) or None once decided; decided?]
_DAQP_C: list[Any] = [None, False]


def _daqp_c() -> Any:
    """(daqp_quadprog, default settings) if DAQP's C entry is usable here, else None (decided
    once: the installed version's layout is known and a check against daqp.solve agrees)."""
    if _DAQP_C[1]:
        return _DAQP_C[0]
    _DAQP_C[1] = True
    if os.environ.get("CBF_MARL_DAQP_C", "1") == "0":
        return None
    try:
        if importlib.metadata.version("daqp") not in _DAQP_C_VERSIONS:
            return None
        lib = ctypes.CDLL(daqp.__file__)
        quadprog = lib.daqp_quadprog
        quadprog.argtypes = (ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p)
        quadprog.restype = None
        defaults = lib.daqp_default_settings
        defaults.argtypes = (ctypes.c_void_p,)
        defaults.restype = None
        settings = _DaqpSettings()
        defaults(ctypes.addressof(settings))
    except Exception:  # noqa: BLE001 - no C entry: daqp.solve
        return None
    _DAQP_C[0] = (quadprog, settings)
    if not _daqp_c_agrees():
        _DAQP_C[0] = None
    return _DAQP_C[0]


def _daqp_c_agrees() -> bool:
    """The C loop gives daqp.solve's exit flags and bits on a few random QPs (with infeasible
    and inactive ones)."""
    rng = np.random.default_rng(0)
    K, n, m = 24, 6, 8
    H = np.diag(rng.uniform(0.5, 2.0, n))
    f = rng.normal(size=(K, n))
    A = rng.normal(size=(K, m, n))
    lb = rng.normal(size=(K, m))
    A[:4, 1] = -A[:4, 0]  # infeasible: a'z >= 1 and -a'z >= 1
    lb[:4, :2] = 1.0
    lb[4:8] -= 50.0  # no active row
    ub = np.full(m, _INF)
    found, X = _daqp_c_stack(H, f, A, lb, ub)
    for k in range(K):
        x, _fval, exitflag, _info = daqp.solve(H, f[k], A[k], ub, lb[k])
        if found[k] != (exitflag == 1) or (found[k] and x.tobytes() != X[k].tobytes()):
            return False
    return bool(found.any() and not found.all())


def _float64_rows(*arrays: FloatArray) -> bool:
    """All float64 and C-contiguous (what the C loop reads as it is)."""
    return all(
        isinstance(a, np.ndarray) and a.dtype == np.float64 and a.flags.c_contiguous
        for a in arrays
    )


def _struct_dtype(struct: type[ctypes.Structure], names: tuple[str, ...]) -> np.dtype:
    """A numpy dtype laid out as ``struct`` (its size, the fields ``names`` at their offsets):
    K structs filled at once in numpy."""
    fields = {k: getattr(struct, k) for k in names}
    formats = [np.uint64 if f.size == 8 else np.int32 for f in fields.values()]
    return np.dtype({
        "names": list(names), "formats": formats,
        "offsets": [f.offset for f in fields.values()], "itemsize": ctypes.sizeof(struct),
    })


_PROBLEM_DTYPE = _struct_dtype(
    _DaqpProblem, ("n", "m", "ms", "H", "f", "A", "bupper", "blower", "sense")
)
_RESULT_DTYPE = _struct_dtype(_DaqpResult, ("x", "lam", "exitflag"))


def _daqp_c_stack(
    H: FloatArray, f: FloatArray, A: FloatArray, lb: FloatArray, ub: FloatArray
) -> tuple[NDArray[np.bool_], FloatArray]:
    """solve_stack's DAQP loop through daqp_quadprog (the comment above): K DAQPProblem and
    DAQPResult structs filled in numpy (problem k on row k of f, A, lb, its solution into row k
    of X), then one C call per problem."""
    quadprog, settings = _DAQP_C[0]
    K, n = f.shape
    m = lb.shape[1]
    X = np.zeros((K, n))
    sense = np.zeros(m, dtype=np.intc)  # read, not written, by daqp_quadprog (no warm start)
    lam = np.empty(m)  # every problem's multipliers, not kept
    k = np.arange(K, dtype=np.uint64)
    prob = np.zeros(K, _PROBLEM_DTYPE)
    prob["n"], prob["m"], prob["ms"] = n, m, m - A.shape[1]
    prob["H"], prob["bupper"], prob["sense"] = H.ctypes.data, ub.ctypes.data, sense.ctypes.data
    prob["f"] = f.ctypes.data + k * (8 * n)
    prob["A"] = A.ctypes.data + k * (8 * m * n)
    prob["blower"] = lb.ctypes.data + k * (8 * m)
    res = np.zeros(K, _RESULT_DTYPE)
    res["x"] = X.ctypes.data + k * (8 * n)
    res["lam"] = lam.ctypes.data
    sp = ctypes.addressof(settings)
    rps = (res.ctypes.data + k * _RESULT_DTYPE.itemsize).tolist()
    pps = (prob.ctypes.data + k * _PROBLEM_DTYPE.itemsize).tolist()
    for rp, pp in zip(rps, pps, strict=True):
        quadprog(rp, pp, sp)
    found = res["exitflag"] == 1
    X[~found] = 0.0  # as solve_stack leaves them
    return found, X
