"""The path nominal (issue 21): the LQR tracking each agent's shortest path around the obstacles.

The LQR nominal steers straight at the goal, and a CBF filter stops an agent in front of an
obstacle that lies on that line (the filter's local minimum; docs/scenes.md). The path nominal
plans, once per trial (and again when a goal changes or an agent is pushed off its path), each
agent's shortest collision-free path through the static map and hands the LQR a point on it.

Planning (:func:`plan_paths`): every obstacle k is inflated to the radius
R_k = rho_k + r0 + ``margin`` (the disc an agent's centre must stay out of, plus a margin) and
approximated from outside by a regular polygon of ``n_sides`` vertices at radius
R_k / cos(pi / n_sides), whose edges lie outside the inflated disc. The roadmap is the
visibility graph of these vertices (those inside no other inflated disc and inside the arena's
disc |p| <= R0 - r0), the start and the goal: an edge joins two nodes whose segment meets no
inflated disc (:func:`segments_clear`), weighted by its length; the shortest path is
:func:`scipy.sparse.csgraph.dijkstra` (the visibility-graph method of Lozano-Perez & Wesley,
"An algorithm for planning collision-free paths among polyhedral obstacles", CACM 22(10), 1979,
on polygons that contain the inflated circles; as n_sides grows it tends to the tangent graph of
the circles). A start or goal inside an inflated disc (but outside the obstacle's r0 disc) may
leave it: an edge from such a point is only blocked by the disc through the point itself.

Tracking (:class:`cbf_marl.policies.nominal.PathNominal`, ``nominal="path"``; it subclasses the
LQR, so it lives next to it): agent i's path is its waypoints w_1, ..., w_K = g_i (the corners
after its start). With T_i the current corner, L_i the path length from T_i to the goal and n_i
the unit vector from where the agent was when it took T_i towards T_i, the LQR (paper Sec. V,
u_0i = -K (x_i - x_goal_i)) is handed the *virtual goal*

    G_i = T_i + L_i n_i,

the corner pushed on along the leg by the length of the rest of the path: the agent heads for
its corner as the LQR would for a goal the remaining path length away (the same speeds), and the
nominal costs what the LQR costs (u_0i = -K [p_i - G_i; v_i]). On the last leg (T_i = g_i,
L_i = 0) G_i = g_i: the LQR itself; without obstacles every path is the straight line and the
nominal *is* the LQR (the same floats: Tables I/II unchanged). Every ``check_every`` samples
(default 2: 0.1 s) each agent checks whether it is past its corner, (p_i - T_i) . t_i >
-``switch`` with t_i the unit direction of the next leg (then T_i becomes the next corner), and
whether it has been pushed more than r0 further from T_i than the leg was long; every
``check_every * 10`` samples (1 s) whether its segment to T_i (on the last leg: to its goal)
is still clear. A pushed or blocked agent
is replanned from where it is.

Row i depends only on agent i's own position, velocity and goal and on the static map (public):
legal for the decentralized policies.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import scipy.sparse
from numpy.typing import NDArray
from scipy.sparse.csgraph import dijkstra

from cbf_marl.params import ArenaParams
from cbf_marl.policies.path_kernels import CLEAR_TOL, kernels

FloatArray = NDArray[np.float64]

#: default clearance added to r0 + rho_k when inflating the obstacles for planning
DEFAULT_MARGIN = 0.3
#: default speed bound of the path nominal among obstacles (the saturated LQR's v_max, m/s)
DEFAULT_MAX_SPEED = 3.0
#: default number of polygon vertices per inflated obstacle
DEFAULT_SIDES = 16
_TOL = CLEAR_TOL

#: a directed edge's weight from its endpoints a -> b, shapes (P, 2) each -> (P,) (>= 0)
EdgeCost = Callable[[FloatArray, FloatArray], FloatArray]


def segments_clear(
    a: FloatArray, b: FloatArray, centres: FloatArray, radii: FloatArray
) -> NDArray[np.bool_]:
    """Whether each segment a_p -> b_p (shape (P, 2) each) misses every disc (c_k, R_k).

    A disc that contains an endpoint only blocks the segment where it comes closer to c_k than
    that endpoint is (so a segment may leave a disc it starts in). Shape (P,). One compiled
    loop with numba, else numpy: the same bits (:mod:`cbf_marl.policies.path_kernels`).
    """
    return kernels().segments_clear(a, b, centres, radii)


def roadmap_nodes(
    obstacles: FloatArray, inflate: float, wall_radius: float, n_sides: int = DEFAULT_SIDES
) -> FloatArray:
    """The polygon vertices around every inflated obstacle that lie in free space, shape (V, 2)."""
    if len(obstacles) == 0:
        return np.zeros((0, 2))
    R = obstacles[:, 2] + inflate
    th = 2.0 * np.pi * (np.arange(n_sides) + 0.5) / n_sides
    ring = np.column_stack([np.cos(th), np.sin(th)])
    pts = (obstacles[:, None, :2] + (R / math.cos(math.pi / n_sides))[:, None, None] * ring)
    pts = pts.reshape(-1, 2)
    d = np.linalg.norm(pts[:, None, :] - obstacles[None, :, :2], axis=2)
    free = np.all(d >= R[None, :] * (1.0 - _TOL), axis=1)
    free &= np.linalg.norm(pts, axis=1) <= wall_radius
    return pts[free]


class Roadmap:
    """The visibility graph of a static map (module docstring), searched per start and goal.

    Attributes:
        nodes: the polygon vertices, shape (V, 2).
        graph: their visibility edges, a (V, V) sparse matrix of segment lengths (with
            ``edge_cost``: of its weights, directed).
        edge_cost: None (the default): an edge weighs its length, the shortest path. Else a
            function of the directed edges' endpoints (a, b) -> weights >= 0, used for every
            edge, those from the start and to the goal and the straight segment included (a
            traffic rule's costs, e.g. scripts/field_rules_tune.py); the search is then
            scipy's Dijkstra, not the compiled one.
    """

    def __init__(
        self,
        obstacles: FloatArray,
        params: ArenaParams,
        margin: float = DEFAULT_MARGIN,
        n_sides: int = DEFAULT_SIDES,
        edge_cost: EdgeCost | None = None,
    ) -> None:
        self.edge_cost = edge_cost
        self.obstacles = np.asarray(obstacles, dtype=float).reshape(-1, 3)
        self.centres = np.ascontiguousarray(self.obstacles[:, :2])
        self.radii = self.obstacles[:, 2] + params.agent_radius + margin
        self.nodes = roadmap_nodes(self.obstacles, params.agent_radius + margin,
                                   params.wall_radius, n_sides)
        V = len(self.nodes)
        iu, ju = np.triu_indices(V, 1)
        ok = segments_clear(self.nodes[iu], self.nodes[ju], self.centres, self.radii)
        iu, ju = iu[ok], ju[ok]
        w = np.linalg.norm(self.nodes[iu] - self.nodes[ju], axis=1)
        self._edges = (np.concatenate([iu, ju]), np.concatenate([ju, iu]), np.concatenate([w, w]))
        if edge_cost is not None:
            a, b = self.nodes[self._edges[0]], self.nodes[self._edges[1]]
            self._edges = (*self._edges[:2], self._cost(a, b))
        self.graph = scipy.sparse.csr_matrix((self._edges[2], self._edges[:2]), shape=(V, V))

    def clear(self, a: FloatArray, b: FloatArray) -> NDArray[np.bool_]:
        """:func:`segments_clear` against this map's inflated discs."""
        return segments_clear(a, b, self.centres, self.radii)

    def plan(self, start: FloatArray, goal: FloatArray) -> FloatArray | None:
        """The waypoints after ``start`` of the shortest path to ``goal`` (the last row is the
        goal), shape (K, 2); ``[goal]`` when the straight segment is clear; None when the
        roadmap does not connect them."""
        start = np.asarray(start, dtype=float)
        goal = np.asarray(goal, dtype=float)
        if self.edge_cost is not None:
            return self._plan_costed(start, goal)
        fused = kernels().plan_path
        if fused is not None:  # compiled: the same tests, weights and relaxations, one call
            code, chain = fused(self.nodes, self.graph.indptr, self.graph.indices,
                                self.graph.data, self.centres, self.radii, CLEAR_TOL,
                                float(start[0]), float(start[1]), float(goal[0]),
                                float(goal[1]))
            if code == 1:
                return goal[None].copy()
            return None if code == 0 else np.vstack([self.nodes[chain], goal[None]])
        if self.clear(start[None], goal[None])[0]:
            return goal[None].copy()
        V = len(self.nodes)
        if V == 0:
            return None
        s_ok = self.clear(start[None], self.nodes)  # one point against every node
        g_ok = self.clear(self.nodes, goal[None])
        s_idx, g_idx = np.flatnonzero(s_ok), np.flatnonzero(g_ok)
        if s_idx.size == 0 or g_idx.size == 0:
            return None
        ws = np.linalg.norm(self.nodes[s_idx] - start, axis=1)
        wg = np.linalg.norm(self.nodes[g_idx] - goal, axis=1)
        # node V: the start (edges out only), node V + 1: the goal (edges in only). The CSR
        # matrix is built directly, in the canonical form (sorted columns per row) that the
        # COO constructor would give: the same matrix, so the same search, at a third the cost.
        base = self.graph
        ends = base.indptr[1:][g_idx]  # the edge into the goal closes each row of g_idx
        indices = np.concatenate([np.insert(base.indices, ends, V + 1), s_idx])
        data = np.concatenate([np.insert(base.data, ends, wg), ws])
        counts = np.diff(base.indptr)
        counts[g_idx] += 1
        indptr = np.zeros(V + 3, dtype=base.indptr.dtype)
        np.cumsum(counts, out=indptr[1:V + 1])
        indptr[V + 1] = indptr[V] + s_idx.size
        indptr[V + 2] = indptr[V + 1]
        graph = scipy.sparse.csr_matrix(
            (data, indices.astype(base.indices.dtype, copy=False), indptr), shape=(V + 2, V + 2)
        )
        dist, pred = dijkstra(graph, directed=True, indices=V, return_predecessors=True)
        if not np.isfinite(dist[V + 1]):
            return None
        return self._chain(pred, goal)

    def _cost(self, a: FloatArray, b: FloatArray) -> FloatArray:
        assert self.edge_cost is not None
        w = np.asarray(self.edge_cost(a, b), dtype=float)
        if w.shape != (len(a),) or not (np.isfinite(w).all() and (w >= 0).all()):
            raise ValueError(f"edge_cost must return {len(a)} finite weights >= 0")
        return w

    def _plan_costed(self, start: FloatArray, goal: FloatArray) -> FloatArray | None:
        """:meth:`plan` with ``edge_cost``: the straight segment is one more edge (it is taken
        only when it is the cheapest way), searched with the rest."""
        V = len(self.nodes)
        direct = bool(self.clear(start[None], goal[None])[0])
        s_idx = np.flatnonzero(self.clear(start[None], self.nodes)) if V else np.zeros(0, int)
        g_idx = np.flatnonzero(self.clear(self.nodes, goal[None])) if V else np.zeros(0, int)
        rows, cols, ws = [self._edges[0]], [self._edges[1]], [self._edges[2]]
        for r, c, a, b in (
            (np.full(s_idx.size, V), s_idx, np.broadcast_to(start, (s_idx.size, 2)),
             self.nodes[s_idx]),
            (g_idx, np.full(g_idx.size, V + 1), self.nodes[g_idx],
             np.broadcast_to(goal, (g_idx.size, 2))),
        ):
            if r.size:
                rows.append(r)
                cols.append(c)
                ws.append(self._cost(np.ascontiguousarray(a), np.ascontiguousarray(b)))
        if direct:
            rows.append(np.array([V]))
            cols.append(np.array([V + 1]))
            ws.append(self._cost(start[None], goal[None]))
        graph = scipy.sparse.csr_matrix(
            (np.concatenate(ws), (np.concatenate(rows), np.concatenate(cols))),
            shape=(V + 2, V + 2),
        )
        dist, pred = dijkstra(graph, directed=True, indices=V, return_predecessors=True)
        if not np.isfinite(dist[V + 1]):
            return None
        if pred[V + 1] == V:
            return goal[None].copy()
        return self._chain(pred, goal)

    def _chain(self, pred: NDArray[np.intp], goal: FloatArray) -> FloatArray:
        """The waypoints from the predecessors of nodes 0..V + 1 (V: the start, V + 1: the
        goal)."""
        V = len(self.nodes)
        chain = []
        k = int(pred[V + 1])
        while k != V:
            chain.append(k)
            k = int(pred[k])
        return np.vstack([self.nodes[chain[::-1]], goal[None]])


def path_length(start: FloatArray, waypoints: FloatArray) -> float:
    """Length of the polyline start -> waypoints."""
    pts = np.vstack([np.asarray(start, float)[None], waypoints])
    return float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1)))
