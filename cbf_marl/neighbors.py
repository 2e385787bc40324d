"""Local sensing: which agents (and pairs) are within an agent's sensing radius.

``sensing_radius`` (default infinity, the paper's all-to-all semantics) limits what agent i's
QP contains to the agents whose centre is within that distance of its own. Neighbours are found
with a k-d tree (:class:`scipy.spatial.cKDTree`) in O(N log N); with an infinite radius every
function here returns the all-pairs index of :func:`cbf_marl.barriers.pair_index`.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from cbf_marl.barriers import pair_h, pair_index

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]


def radius_for_closing_speed(w: float, r: float, lambda1: float) -> float:
    """The smallest sensing radius R at which a pair first seen at centre distance R, closing at
    speed w, is inside the safe set C* of Proposition 1 (h >= 0 and h' + lambda1 h >= 0 with
    h = d^2 - r^2, h' = -2 d w): lambda1 (R^2 - r^2) >= 2 R w, i.e.
    R = (w + sqrt(w^2 + lambda1^2 r^2)) / lambda1.
    """
    return (w + math.sqrt(w * w + lambda1 * lambda1 * r * r)) / lambda1


#: the recommended radius: radius_for_closing_speed(12, 4, 3) = 9.66 m rounded up, i.e. two
#: agents closing head-on at the paper's top speed (~6 m/s each, N = 5) enter C*; docs/scale.md
RECOMMENDED_SENSING_RADIUS = 10.0
#: for large N (paper density) the radius goes with a bound on the nominal's speed, the speed
#: the radius was sized for: ``ArenaParams(lqr_max_speed=RECOMMENDED_LQR_MAX_SPEED)`` (the plain
#: LQR reaches ~0.29 x the distance to the goal, tens of m/s in an arena of radius 129 m)
RECOMMENDED_LQR_MAX_SPEED = 6.0


def check_sensing_radius(value: object) -> float:
    """``value`` as a float > 0 (``inf`` allowed); a one-line ValueError otherwise."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"sensing_radius must be a number > 0 (or inf), got {value!r}")
    r = float(value)
    if math.isnan(r) or r <= 0.0:
        raise ValueError(f"sensing_radius must be > 0 (or inf), got {value!r}")
    return r


def radius_pairs(p: FloatArray, radius: float) -> tuple[IntArray, IntArray]:
    """Pairs (i, j), i < j, with centre distance <= radius, sorted as :func:`pair_index`."""
    n = p.shape[0]
    if math.isinf(radius):
        return pair_index(n)
    from scipy.spatial import cKDTree  # slow to import (0.3 s), only for a finite radius

    pairs = cKDTree(p).query_pairs(radius, output_type="ndarray")
    if pairs.size == 0:
        empty = np.zeros(0, dtype=np.intp)
        return empty, empty.copy()
    pairs = np.sort(pairs.astype(np.intp), axis=1)
    order = np.lexsort((pairs[:, 1], pairs[:, 0]))
    return pairs[order, 0], pairs[order, 1]


def neighbour_lists(p: FloatArray, radius: float) -> list[IntArray]:
    """For every agent i, the sorted agents within ``radius`` of it, i itself included."""
    n = p.shape[0]
    if math.isinf(radius):
        everyone = np.arange(n)
        return [everyone] * n
    from scipy.spatial import cKDTree  # slow to import (0.3 s), only for a finite radius

    lists = cKDTree(p).query_ball_point(p, radius, return_sorted=True)
    return [np.asarray(nb, dtype=np.intp) for nb in lists]


#: below this many agents :func:`min_pair_h_below` computes every pair (cheaper than a tree)
MIN_TREE_AGENTS = 128
#: relative and absolute slack on the tree's query radius: pairs within round-off of the bound
#: are computed too, so the tree's own float distances cannot drop the minimising pair
_TREE_SLACK = 1e-9


def min_pair_h_below(p: FloatArray, r_sq: float, bound: float) -> float:
    """min over pairs i < j of h_ij = |p_i - p_j|^2 - r_sq (:func:`cbf_marl.barriers.pair_h`),
    exact where it matters for a running minimum: when that minimum is below ``bound`` the very
    same float is returned (bit for bit, the same expression on the same pair), otherwise some
    value >= ``bound`` (inf when no pair is close).

    From ``MIN_TREE_AGENTS`` agents on, with a finite ``bound`` and finite positions, only the
    pairs with centre distance <= sqrt(bound + r_sq) (plus round-off slack) are computed, found
    with a k-d tree in O(N log N) instead of all N (N - 1) / 2 pairs.
    """
    n = p.shape[0]
    if n < 2:
        return math.inf
    if n < MIN_TREE_AGENTS or not math.isfinite(bound) or not np.isfinite(p).all():
        return float(pair_h(p, r_sq).min())
    reach_sq = bound + r_sq
    if reach_sq <= 0.0:  # every h_ij >= -r_sq >= bound
        return math.inf
    from scipy.spatial import cKDTree  # slow to import (0.3 s), only for many agents

    reach = math.sqrt(reach_sq) * (1.0 + _TREE_SLACK) + _TREE_SLACK
    pairs = cKDTree(p).query_pairs(reach, output_type="ndarray")
    if pairs.size == 0:
        return math.inf
    i, j = np.minimum(pairs[:, 0], pairs[:, 1]), np.maximum(pairs[:, 0], pairs[:, 1])
    xi = p[i] - p[j]  # as pair_h: the first index of the pair minus the second
    return float((np.add.reduce(xi * xi, axis=1) - r_sq).min())
