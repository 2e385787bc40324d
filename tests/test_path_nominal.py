"""The path nominal (issue 21): shortest paths around the inflated obstacles, tracked by the LQR."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cbf_marl.montecarlo import run_trial
from cbf_marl.params import scaled_params
from cbf_marl.policies.nominal import LQR, PathNominal, make_nominal, reset_nominal
from cbf_marl.policies.path import DEFAULT_MARGIN, Roadmap, path_length
from cbf_marl.scenarios import Scenario, sample_trials


def _field(seed: int, n_obst: int, params):
    """Random overlapping-allowed obstacles and a start/goal clear of their inflated discs."""
    rng = np.random.default_rng(seed)
    Rw, r0 = params.wall_radius, params.agent_radius
    obst = np.column_stack([rng.uniform(-0.6 * Rw, 0.6 * Rw, (n_obst, 2)),
                            rng.uniform(0.5, 2.0, n_obst)])
    infl = obst[:, 2] + r0 + DEFAULT_MARGIN
    pts = []
    while len(pts) < 2:
        q = rng.uniform(-Rw, Rw, 2)
        if np.linalg.norm(q) <= Rw and np.all(np.linalg.norm(q - obst[:, :2], axis=1) > infl):
            pts.append(q)
    return obst, pts[0], pts[1]


def _dense(start, waypoints, step=0.01):
    pts = np.vstack([start[None], waypoints])
    out = [pts[:1]]
    for a, b in zip(pts[:-1], pts[1:], strict=True):
        k = max(2, int(np.linalg.norm(b - a) / step))
        out.append(a + np.linspace(0, 1, k)[:, None] * (b - a))
    return np.vstack(out)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10**6), n_obst=st.integers(1, 9))
def test_the_path_avoids_every_inflated_obstacle_and_ends_at_the_goal(seed, n_obst):
    params = scaled_params(8)
    obst, start, goal = _field(seed, n_obst, params)
    rm = Roadmap(obst, params)
    wp = rm.plan(start, goal)
    if wp is None:  # the inflated discs may wall the goal off; then no path may exist
        return
    np.testing.assert_array_equal(wp[-1], goal)
    dense = _dense(start, wp)
    d = np.linalg.norm(dense[:, None, :] - obst[None, :, :2], axis=2)
    infl = obst[:, 2] + params.agent_radius + DEFAULT_MARGIN
    assert np.all(d >= infl - 1e-6), float(np.min(d - infl))
    assert np.all(np.linalg.norm(dense, axis=1) <= params.wall_radius + 1e-9)
    # no shorter than the straight line, which is only taken when it is clear
    L = path_length(start, wp)
    assert L >= np.linalg.norm(goal - start) - 1e-9
    if len(wp) == 1:
        assert rm.clear(start[None], goal[None])[0]


def test_the_path_goes_around_a_blocking_obstacle():
    params = scaled_params(1)
    obst = np.array([[0.0, 0.0, 2.0]])
    rm = Roadmap(obst, params)
    wp = rm.plan(np.array([-8.0, 0.0]), np.array([8.0, 0.0]))
    assert wp is not None and len(wp) > 1  # not the straight line through the obstacle
    # the shortest path around a disc of radius R: two tangents and an arc (16-gon: within 2 %)
    R = 2.0 + params.agent_radius + DEFAULT_MARGIN
    tangent = np.sqrt(8.0**2 - R**2)
    exact = 2 * tangent + 2 * R * (np.pi / 2 - np.arccos(R / 8.0))
    assert exact <= path_length(np.array([-8.0, 0.0]), wp) <= 1.02 * exact


def test_without_obstacles_it_is_the_lqr_bit_for_bit():
    params = scaled_params(5)
    for sc in sample_trials(3, 0, params, 5):
        a = run_trial("pcca", sc, params, nominal="path", max_steps=300)
        b = run_trial("pcca", sc, params, nominal="lqr", max_steps=300)
        np.testing.assert_array_equal(a.p, b.p)
        np.testing.assert_array_equal(a.u, b.u)
    nom, lqr = make_nominal("path", params), LQR(params)
    assert isinstance(nom, PathNominal)
    rng = np.random.default_rng(1)
    goals, p, v = (rng.normal(size=(5, 2)) for _ in range(3))
    reset_nominal(nom, goals, np.zeros((0, 3)))
    lqr.reset(goals)
    np.testing.assert_array_equal(nom(p, v, v), lqr(p, v, v))


def test_on_its_last_leg_an_agent_gets_the_saturated_lqr():
    from dataclasses import replace

    params = scaled_params(2)
    obst = np.array([[0.0, 5.0, 1.0]])  # off every straight path below
    nom, lqr = PathNominal(params, max_speed=2.5), LQR(replace(params, lqr_max_speed=2.5))
    goals = np.array([[6.0, -2.0], [-6.0, -3.0]])
    reset_nominal(nom, goals, obst)
    lqr.reset(goals)
    p = np.array([[-6.0, -2.0], [6.0, -3.0]])
    v = np.zeros((2, 2))
    np.testing.assert_array_equal(nom(p, v, v), lqr(p, v, v))


def test_a_blocked_agent_reaches_its_goal_with_the_path_nominal_only():
    params = scaled_params(1)
    sc = Scenario([[-8.0, 0.0]], [[8.0, 0.0]], obstacles=[[0.0, 0.0, 2.0]])
    stuck = run_trial("pcca", sc, params, nominal="lqr", record=False)
    free = run_trial("pcca", sc, params, nominal="path", record=False)
    assert not stuck.converged
    assert free.converged and free.h_obs_min >= -0.05


def test_path_nominal_errors():
    with pytest.raises(ValueError, match="margin must be a number >= 0"):
        PathNominal(margin=-1.0)
    with pytest.raises(ValueError, match="n_sides must be an integer >= 6"):
        PathNominal(n_sides=3)
    with pytest.raises(ValueError, match="'path'"):
        make_nominal("paths")
    with pytest.raises(RuntimeError, match="reset"):
        PathNominal()(np.zeros((1, 2)), np.zeros((1, 2)))


# ----- the compiled per-step loops (path_kernels): the numpy bits, faster -------------------

def _coo_plan(rm, start, goal):
    """Roadmap.plan as it was first written: the graph through scipy's COO constructor."""
    import scipy.sparse
    from scipy.sparse.csgraph import dijkstra

    if rm.clear(start[None], goal[None])[0]:
        return goal[None].copy()
    V = len(rm.nodes)
    s_idx = np.flatnonzero(rm.clear(np.broadcast_to(start, (V, 2)), rm.nodes))
    g_idx = np.flatnonzero(rm.clear(rm.nodes, np.broadcast_to(goal, (V, 2))))
    if s_idx.size == 0 or g_idx.size == 0:
        return None
    rows, cols, w = rm._edges
    ws = np.linalg.norm(rm.nodes[s_idx] - start, axis=1)
    wg = np.linalg.norm(rm.nodes[g_idx] - goal, axis=1)
    graph = scipy.sparse.csr_matrix(
        (np.concatenate([w, ws, wg]),
         (np.concatenate([rows, np.full(s_idx.size, V), g_idx]),
          np.concatenate([cols, s_idx, np.full(g_idx.size, V + 1)]))),
        shape=(V + 2, V + 2))
    dist, pred = dijkstra(graph, directed=True, indices=V, return_predecessors=True)
    if not np.isfinite(dist[V + 1]):
        return None
    chain, k = [], int(pred[V + 1])
    while k != V:
        chain.append(k)
        k = int(pred[k])
    return np.vstack([rm.nodes[chain[::-1]], goal[None]])


@pytest.mark.parametrize("compiled", [False, True])
def test_plans_are_those_of_the_coo_graph_with_and_without_numba(compiled, monkeypatch):
    from cbf_marl.policies import path, path_kernels
    from cbf_marl.scenes import scene_trials

    kern = path_kernels.compiled_kernels() if compiled else path_kernels.NUMPY_KERNELS
    if kern is None:
        pytest.skip("numba is not installed")
    monkeypatch.setattr(path, "kernels", lambda: kern)
    rng = np.random.default_rng(3)
    n_paths = 0
    for scene, n in (("obstacles_dense", 8), ("doorway", 8), ("obstacles_dense", 16)):
        sc = scene_trials(scene, 1, 5, n_agents=n)[0]
        prm = sc.default_params()
        rm = Roadmap(sc.obstacles, prm)
        for _ in range(150):
            a, b = rng.uniform(-prm.wall_radius, prm.wall_radius, (2, 2))
            want, got = _coo_plan(rm, a, b), rm.plan(a, b)
            assert (want is None) == (got is None)
            if want is not None:
                np.testing.assert_array_equal(got, want)
                n_paths += len(want) > 1
    assert n_paths > 100  # most pairs need a detour: the search itself was compared


def test_compiled_kernels_give_the_numpy_bits():
    from cbf_marl.policies.path_kernels import NUMPY_KERNELS, compiled_kernels

    nb = compiled_kernels()
    if nb is None:
        pytest.skip("numba is not installed")
    rng = np.random.default_rng(11)
    for _ in range(300):
        n = int(rng.integers(1, 30))
        scale = 10.0 ** rng.uniform(-2, 2)
        p, v, g, t, T = (rng.normal(size=(n, 2)) * scale for _ in range(5))
        e_max = float(rng.uniform(0.1, 10))
        np.testing.assert_array_equal(nb.saturated_lqr(p, v, g, e_max, 0.447, 1.046),
                                      NUMPY_KERNELS.saturated_lqr(p, v, g, e_max, 0.447, 1.046))
        c, leg2 = rng.normal(size=n) * scale, rng.uniform(0, 2, n) * scale**2
        c[::3], leg2[::4] = np.inf, np.inf  # agents on their last leg
        for x, y in zip(nb.corner_check(p, t, c, T, leg2),
                        NUMPY_KERNELS.corner_check(p, t, c, T, leg2), strict=True):
            np.testing.assert_array_equal(x, y)
        m = int(rng.integers(0, 6))
        centres, radii = rng.normal(size=(m, 2)) * 5, rng.uniform(0.5, 4, m)
        a, b = rng.normal(size=(n, 2)) * 6, rng.normal(size=(n, 2)) * 6
        b[::5] = a[::5]  # zero-length segments
        for aa, bb in ((a, b), (a[:1], b), (a, b[:1])):  # and one point against many
            want = NUMPY_KERNELS.segments_clear(aa, bb, centres, radii)
            np.testing.assert_array_equal(nb.segments_clear(aa, bb, centres, radii), want)
            assert want.shape == (n,)


def test_a_scene_trial_is_the_same_with_and_without_numba(monkeypatch):
    from cbf_marl.policies import path, path_kernels
    from cbf_marl.scenes import scene_trials

    if path_kernels.compiled_kernels() is None:
        pytest.skip("numba is not installed")
    sc = scene_trials("obstacles_dense", 1, 2, n_agents=8)[0]
    fast = run_trial("pcca", sc, nominal="path", max_steps=400, deadlock_resolution=True)
    monkeypatch.setattr(path_kernels, "kernels", lambda: path_kernels.NUMPY_KERNELS)
    monkeypatch.setattr(path, "kernels", lambda: path_kernels.NUMPY_KERNELS)
    import cbf_marl.policies.nominal as nominal_mod

    monkeypatch.setattr(nominal_mod, "kernels", lambda: path_kernels.NUMPY_KERNELS)
    slow = run_trial("pcca", sc, nominal="path", max_steps=400, deadlock_resolution=True)
    np.testing.assert_array_equal(fast.p, slow.p)
    np.testing.assert_array_equal(fast.u, slow.u)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10**6), n_obst=st.integers(1, 9))
def test_an_edge_cost_of_the_length_plans_the_shortest_path(seed, n_obst):
    params = scaled_params(8)
    obst, start, goal = _field(seed, n_obst, params)
    plain = Roadmap(obst, params).plan(start, goal)
    costed = Roadmap(obst, params, edge_cost=lambda a, b: np.linalg.norm(b - a, axis=1))
    wp = costed.plan(start, goal)
    assert (plain is None) == (wp is None)
    if wp is not None:
        assert path_length(start, wp) == pytest.approx(path_length(start, plain), rel=1e-9)


def test_a_directed_edge_cost_sends_the_path_round_the_other_side():
    params = scaled_params(1)
    obst = np.array([[0.0, 0.0, 2.0]])
    start, goal = np.array([-8.0, 0.1]), np.array([8.0, 0.1])  # the short way is above

    def no_upper_half(a, b):  # an edge above the line y = 0 costs ten times its length
        L = np.linalg.norm(b - a, axis=1)
        return L * np.where(0.5 * (a[:, 1] + b[:, 1]) > 0.0, 10.0, 1.0)

    up = Roadmap(obst, params).plan(start, goal)
    down = Roadmap(obst, params, edge_cost=no_upper_half).plan(start, goal)
    assert up is not None and down is not None
    assert up[:-1, 1].max() > 0.0 and down[:-1, 1].max() < 0.0
    nom = PathNominal(params, edge_cost=no_upper_half)
    nom.set_obstacles(obst)
    assert nom.roadmap is not None and nom.roadmap.edge_cost is no_upper_half
    with pytest.raises(ValueError, match="edge_cost must return"):
        Roadmap(obst, params, edge_cost=lambda a, b: -np.ones(len(a)))
