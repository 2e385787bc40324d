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
