"""The path nominal's per-step arithmetic, compiled with numba when it is installed (issue 21).

:class:`cbf_marl.policies.nominal.PathNominal` spends its samples in three small loops over the
agents: the saturated LQR towards the virtual goals, the corner check and (every second) the
segment check of :func:`cbf_marl.policies.path.segments_clear`. In numpy each is ten to thirty
ufunc calls on (N, 2) arrays, and on such tiny arrays a call costs what the arithmetic does not:
the numpy versions cost 4-5x the paper's LQR (four ufunc calls). Each loop here is one compiled
call doing the *same IEEE operations in the same order* (no fastmath, no fused multiply-add),
so the numba and numpy versions give the same bits (``tests/test_path_nominal.py`` checks them
against each other); without numba (an optional dependency: the ``fast`` extra, and a
dependency of Tianshou) the numpy versions run.

``CBF_MARL_NO_NUMBA=1`` in the environment forces the numpy versions.
"""

from __future__ import annotations

import math
import os
from functools import lru_cache
from types import SimpleNamespace

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
#: the relative tolerance of :func:`cbf_marl.policies.path.segments_clear`
CLEAR_TOL = 1e-9


def saturated_lqr_numpy(
    p: FloatArray, v: FloatArray, g: FloatArray, e_max: float, kp: float, kv: float
) -> FloatArray:
    """u_i = -k_p sat(p_i - g_i) - k_v v_i, sat(e) = e e_max / max(|e|, e_max) (the saturated
    LQR of :class:`~cbf_marl.policies.nominal.LQR`, the clip written without a norm)."""
    err = p - g
    e2 = np.add.reduce(err * err, axis=1)
    err = err * (e_max / np.sqrt(np.maximum(e2, e_max * e_max)))[:, None]
    return -kp * err - kv * v


def corner_check_numpy(
    p: FloatArray, tangent: FloatArray, c: FloatArray, target: FloatArray, leg2: FloatArray
) -> tuple[NDArray[np.bool_], NDArray[np.bool_], int]:
    """(passed, off, n_hit): p_i . t_i > c_i (past the corner), |p_i - T_i|^2 > leg2_i (pushed
    back) and how many agents are either, the path nominal's corner check."""
    passed = np.add.reduce(p * tangent, axis=1) > c
    d = p - target
    off = np.add.reduce(d * d, axis=1) > leg2
    return passed, off, int(np.count_nonzero(passed | off))


def segments_clear_numpy(
    a: FloatArray, b: FloatArray, centres: FloatArray, radii: FloatArray
) -> NDArray[np.bool_]:
    """Whether each segment a_p -> b_p misses every disc (c_k, R_k); a disc that contains an
    endpoint only blocks where the segment comes closer to c_k than that endpoint. Shape (P,);
    ``a`` or ``b`` may be one point (shape (1, 2)), the start or end of every segment."""
    if len(centres) == 0 or len(a) == 0 or len(b) == 0:
        return np.ones(max(len(a), len(b)) if min(len(a), len(b)) else 0, dtype=bool)
    # component arithmetic on (P, M) arrays (einsum and clip cost more on these tiny arrays)
    ax, ay, bx, by = a[:, :1], a[:, 1:], b[:, :1], b[:, 1:]
    cx, cy = centres[:, 0], centres[:, 1]
    abx, aby = bx - ax, by - ay
    acx, acy = cx - ax, cy - ay  # c_k - a_p
    L2 = np.maximum(abx * abx + aby * aby, 1e-300)
    t = np.minimum(np.maximum((acx * abx + acy * aby) / L2, 0.0), 1.0)
    dx, dy = acx - t * abx, acy - t * aby  # c_k - (a + t (b - a))
    d2 = dx * dx + dy * dy
    bcx, bcy = cx - bx, cy - by
    r = np.minimum(radii, np.sqrt(np.minimum(acx * acx + acy * acy, bcx * bcx + bcy * bcy)))
    lim = np.maximum(r - CLEAR_TOL * (1.0 + r), 0.0)
    return np.all(d2 >= lim * lim, axis=1)


NUMPY_KERNELS = SimpleNamespace(
    saturated_lqr=saturated_lqr_numpy,
    corner_check=corner_check_numpy,
    segments_clear=segments_clear_numpy,
    plan_path=None,  # Roadmap.plan in numpy, searched by scipy.sparse.csgraph.dijkstra
    compiled=False,
)


def _compile() -> SimpleNamespace:  # pragma: no cover - exercised only with numba installed
    import numba  # optional (the fast extra), slow to import: only when the kernels are compiled

    jit = numba.njit(cache=True, nogil=True)

    @jit
    def saturated_lqr(p, v, g, e_max, kp, kv):  # noqa: ANN001, ANN202
        n = p.shape[0]
        u = np.empty((n, 2))
        e_max2 = e_max * e_max
        nkp = -kp  # the numpy version's -kp * err is (-kp) * err
        for i in range(n):
            ex = p[i, 0] - g[i, 0]
            ey = p[i, 1] - g[i, 1]
            e2 = ex * ex + ey * ey
            s = e_max / math.sqrt(e_max2 if e2 < e_max2 else e2)  # np.maximum(e2, e_max2)
            u[i, 0] = nkp * (ex * s) - kv * v[i, 0]
            u[i, 1] = nkp * (ey * s) - kv * v[i, 1]
        return u

    @jit
    def corner_check(p, tangent, c, target, leg2):  # noqa: ANN001, ANN202
        n = p.shape[0]
        passed, off = np.empty(n, dtype=np.bool_), np.empty(n, dtype=np.bool_)
        n_hit = 0
        for i in range(n):
            passed[i] = p[i, 0] * tangent[i, 0] + p[i, 1] * tangent[i, 1] > c[i]
            dx = p[i, 0] - target[i, 0]
            dy = p[i, 1] - target[i, 1]
            off[i] = dx * dx + dy * dy > leg2[i]
            if passed[i] or off[i]:
                n_hit += 1
        return passed, off, n_hit

    @jit
    def _seg_clear(ax, ay, bx, by, centres, radii, tol):  # noqa: ANN001, ANN202
        # segments_clear_numpy for one segment, operation for operation; np.maximum(x, y) is
        # x if x >= y or x is NaN, else y, and np.minimum likewise
        abx, aby = bx - ax, by - ay
        L2 = abx * abx + aby * aby
        if L2 < 1e-300:
            L2 = 1e-300
        for k in range(centres.shape[0]):
            acx, acy = centres[k, 0] - ax, centres[k, 1] - ay  # c_k - a_p
            t = (acx * abx + acy * aby) / L2
            if t < 0.0:
                t = 0.0
            if t > 1.0:
                t = 1.0
            dx, dy = acx - t * abx, acy - t * aby  # c_k - (a + t (b - a))
            d2 = dx * dx + dy * dy
            bcx, bcy = centres[k, 0] - bx, centres[k, 1] - by
            a2, b2 = acx * acx + acy * acy, bcx * bcx + bcy * bcy
            r = math.sqrt(b2 if b2 < a2 else a2)
            rk = radii[k]
            if rk <= r or rk != rk:
                r = rk
            lim = r - tol * (1.0 + r)
            if lim < 0.0:
                lim = 0.0
            if not d2 >= lim * lim:
                return False
        return True

    @jit
    def _segments_clear(a, b, centres, radii, tol, out):  # noqa: ANN001, ANN202
        one_a, one_b = a.shape[0] == 1, b.shape[0] == 1  # one point against many: broadcast
        for q in range(out.shape[0]):
            qa, qb = 0 if one_a else q, 0 if one_b else q
            out[q] = _seg_clear(a[qa, 0], a[qa, 1], b[qb, 0], b[qb, 1], centres, radii, tol)

    def segments_clear(a, b, centres, radii):  # noqa: ANN001, ANN202
        n = max(len(a), len(b)) if min(len(a), len(b)) else 0
        out = np.ones(n, dtype=bool)
        if len(centres) and n:
            _segments_clear(a, b, centres, radii, CLEAR_TOL, out)
        return out

    @jit
    def plan_path(nodes, indptr, indices, data, centres, radii, tol, sx, sy, gx, gy):  # noqa: ANN001, ANN202
        # Roadmap.plan in one call: (1, _) when the straight segment is clear, (0, _) when the
        # roadmap does not connect start and goal, else (2, the path's node indices). The
        # search is Dijkstra from node V (the start: edges to the nodes it sees, weighted
        # |n_v - s| = sqrt(dx dx + dy dy), np.linalg.norm's sum) to node V + 1 (the goal) with
        # scipy's relaxation (dist_v = dist_u + w_uv, updated when strictly shorter), by
        # scanning (V < ~100)
        no_path = np.zeros(0, dtype=np.int64)
        if _seg_clear(sx, sy, gx, gy, centres, radii, tol):
            return 1, no_path
        V = nodes.shape[0]
        if V == 0:
            return 0, no_path
        ws = np.full(V, -1.0)  # -1: no edge
        wg = np.full(V, -1.0)
        any_s, any_g = False, False
        for v in range(V):
            nx_, ny_ = nodes[v, 0], nodes[v, 1]
            if _seg_clear(sx, sy, nx_, ny_, centres, radii, tol):
                dx, dy = nx_ - sx, ny_ - sy
                ws[v] = math.sqrt(dx * dx + dy * dy)
                any_s = True
            if _seg_clear(nx_, ny_, gx, gy, centres, radii, tol):
                dx, dy = nx_ - gx, ny_ - gy
                wg[v] = math.sqrt(dx * dx + dy * dy)
                any_g = True
        if not (any_s and any_g):
            return 0, no_path
        dist = np.full(V + 2, np.inf)
        pred = np.full(V + 2, -1)
        done = np.zeros(V + 2, dtype=np.bool_)
        dist[V] = 0.0
        while True:
            u, best = -1, np.inf
            for k in range(V + 2):
                if not done[k] and dist[k] < best:
                    u, best = k, dist[k]
            if u < 0 or u == V + 1:
                break
            done[u] = True
            if u == V:
                for t in range(V):
                    if ws[t] >= 0.0:
                        nxt = best + ws[t]
                        if not done[t] and dist[t] > nxt:
                            dist[t], pred[t] = nxt, u
                continue
            for j in range(indptr[u], indptr[u + 1]):
                t, nxt = indices[j], best + data[j]
                if not done[t] and dist[t] > nxt:
                    dist[t], pred[t] = nxt, u
            if wg[u] >= 0.0:
                nxt = best + wg[u]
                if dist[V + 1] > nxt:
                    dist[V + 1], pred[V + 1] = nxt, u
        if not dist[V + 1] < np.inf:
            return 0, no_path
        n_hops = 0
        k = pred[V + 1]
        while k != V:
            n_hops += 1
            k = pred[k]
        chain = np.empty(n_hops, dtype=np.int64)
        k = pred[V + 1]
        for j in range(n_hops - 1, -1, -1):
            chain[j] = k
            k = pred[k]
        return 2, chain

    return SimpleNamespace(saturated_lqr=saturated_lqr, corner_check=corner_check,
                           segments_clear=segments_clear, plan_path=plan_path,
                           compiled=True)


@lru_cache(maxsize=1)
def compiled_kernels() -> SimpleNamespace | None:
    """The numba versions (compiled on first use, cached on disk), or None without numba."""
    if os.environ.get("CBF_MARL_NO_NUMBA", "") not in ("", "0"):
        return None
    try:
        import numba  # noqa: F401  # optional (the fast extra): is it installed?
    except ImportError:  # pragma: no cover - numba is optional
        return None
    return _compile()


def kernels() -> SimpleNamespace:
    """The kernels in use: :func:`compiled_kernels`, else :data:`NUMPY_KERNELS`."""
    return compiled_kernels() or NUMPY_KERNELS
