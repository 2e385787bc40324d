"""ORCA as a nominal (``nominal="orca"``, cbf_marl/policies/orca.py): the wrapper against RVO2
directly, free-space goals, obstacles as polygons, determinism, every filter, the missing extra."""

from __future__ import annotations

import math
import pickle
import sys

import numpy as np
import pytest

from cbf_marl.montecarlo import run_trial
from cbf_marl.params import ArenaParams
from cbf_marl.policies import POLICIES
from cbf_marl.policies.nominal import make_nominal
from cbf_marl.policies.orca import OBSTACLE_SIDES, ORCAConfig, ORCANominal, circle_polygon
from cbf_marl.scenarios import Scenario, sample_trials

rvo2 = pytest.importorskip("rvo2")


def _state():
    p = np.array([[0.0, 0.0], [4.3, 0.2], [-3.0, 5.0], [6.0, -6.0], [-7.0, -2.0]])
    v = np.array([[1.0, 0.0], [-1.0, 0.1], [0.5, -1.5], [0.0, 0.0], [2.0, 0.3]])
    goals = np.array([[8.0, 0.0], [-8.0, 0.0], [3.0, -6.0], [-6.0, 6.0], [7.0, 1.0]])
    obstacles = np.array([[0.0, -5.0, 1.5], [-2.0, 3.0, 1.0]])
    return p, v, goals, obstacles


def test_the_wrapper_gives_rvo2s_own_velocities_for_the_same_preferred_ones():
    p, v, goals, obstacles = _state()
    prm = ArenaParams()
    cfg = ORCAConfig()
    nom = ORCANominal(prm, cfg)
    nom.set_obstacles(obstacles)
    nom.reset(goals)
    v_pref = nom.preferred_velocity(p)
    # RVO2 directly, set up by hand with the documented settings
    sim = rvo2.PyRVOSimulator(prm.dt, cfg.neighbor_dist, cfg.max_neighbors, cfg.time_horizon,
                              cfg.time_horizon_obst, prm.agent_radius + cfg.radius_margin,
                              cfg.max_speed)
    for i in range(len(p)):
        sim.addAgent(tuple(p[i]))
        sim.setAgentVelocity(i, tuple(v[i]))
        sim.setAgentPrefVelocity(i, tuple(v_pref[i]))
    for cx, cy, rho in obstacles:
        R = rho / math.cos(math.pi / 16)
        sim.addObstacle([(cx + R * math.cos(2 * math.pi * k / 16),
                          cy + R * math.sin(2 * math.pi * k / 16)) for k in range(16)])
    sim.processObstacles()
    sim.doStep()
    direct = np.array([sim.getAgentVelocity(i) for i in range(len(p))])
    np.testing.assert_array_equal(nom.orca_velocity(p, v, v_pref), direct)
    # agents 0 and 1 approach head on: ORCA changed their velocities, so the check has teeth
    assert not np.allclose(direct[:2], v_pref[:2], atol=1e-3)
    u = nom(p, v)
    u_expected = cfg.k_v * (direct - v)
    norm = np.linalg.norm(u_expected, axis=1)
    u_expected[norm > cfg.a_max] *= (cfg.a_max / norm[norm > cfg.a_max])[:, None]
    np.testing.assert_allclose(u, u_expected, rtol=0, atol=1e-12)
    assert np.all(np.linalg.norm(u, axis=1) <= cfg.a_max + 1e-12)


def test_preferred_velocity_is_capped_far_and_critically_damped_near_the_goal():
    nom = ORCANominal()
    nom.reset(np.array([[10.0, 0.0], [0.3, 0.4]]))
    vp = nom.preferred_velocity(np.zeros((2, 2)))
    np.testing.assert_allclose(vp[0], [nom.config.max_speed, 0.0])
    np.testing.assert_allclose(vp[1], np.array([0.3, 0.4]) / nom.config.tau_goal)
    assert nom.config.tau_goal == pytest.approx(4.0 / nom.config.k_v)


def test_orca_alone_reaches_the_goals_in_free_space():
    # three parallel lanes 6 m apart: free space (nobody within ORCA's reach of another's path)
    starts = np.array([[-8.0, -6.0], [-8.0, 0.0], [-8.0, 6.0]])
    sc = Scenario(starts=starts, goals=starts + [16.0, 0.5])
    r = run_trial("none", sc, ArenaParams(n_agents=3, arena_radius=20.0), nominal="orca")
    # 16 m at v_max = 3 m/s is 5.3 s, plus the critically damped parking (tau_g = 0.8 s)
    assert r.converge_time is not None and 5.3 < r.converge_time < 9.0
    assert r.h_min > 0


def test_same_seed_same_numbers():
    for sc in sample_trials(2, seed=3):
        r = run_trial("pcca", sc, nominal="orca", max_steps=300)
        again = run_trial("pcca", sc, nominal="orca", max_steps=300)
        assert again.h_min == r.h_min
        np.testing.assert_array_equal(again.p, r.p)


def test_orca_avoids_a_static_obstacle_on_the_straight_path():
    sc = Scenario(starts=np.array([[-8.0, 0.05]]), goals=np.array([[8.0, 0.0]]),
                  obstacles=np.array([[0.0, 0.0, 2.0]]))
    r = run_trial("none", sc, ArenaParams(n_agents=1), nominal="orca")
    assert r.converge_time is not None
    assert r.h_obs_min > -0.05  # it goes around the disc (h_obs < 0 is overlap)


def test_obstacle_polygons_circumscribe_the_circle_counterclockwise():
    poly = np.array(circle_polygon(1.0, -2.0, 1.5))
    assert len(poly) == OBSTACLE_SIDES == 16
    area = 0.5 * np.sum(poly[:, 0] * np.roll(poly[:, 1], -1) - np.roll(poly[:, 0], -1) * poly[:, 1])
    assert area > 0  # counterclockwise, RVO2's order for an obstacle
    mid = 0.5 * (poly + np.roll(poly, -1, axis=0))  # every edge touches the circle at its middle
    np.testing.assert_allclose(np.linalg.norm(mid - [1.0, -2.0], axis=1), 1.5)


@pytest.mark.parametrize("policy", list(POLICIES))
def test_orca_runs_behind_every_filter(policy):
    sc = sample_trials(1, seed=5)[0]
    r = run_trial(policy, sc, nominal="orca", max_steps=40)
    assert np.isfinite(r.h_min)


def test_orca_pickles_and_rebuilds_its_simulator():
    p, v, goals, obstacles = _state()
    nom = ORCANominal()
    nom.set_obstacles(obstacles)
    nom.reset(goals)
    u = nom(p, v)
    copy = pickle.loads(pickle.dumps(nom))
    np.testing.assert_array_equal(copy(p, v), u)


def test_orca_spec_settings_and_their_errors():
    nom = make_nominal("orca:max_speed=2,time_horizon=4,max_neighbors=5")
    assert isinstance(nom, ORCANominal)
    assert (nom.config.max_speed, nom.config.time_horizon, nom.config.max_neighbors) == (2, 4, 5)
    with pytest.raises(ValueError, match="max_speed, time_horizon"):
        make_nominal("orca:speed=2")
    with pytest.raises(ValueError, match="k_v must be > 0"):
        make_nominal("orca:k_v=0")
    with pytest.raises(ValueError, match="max_neighbors must be a number"):
        make_nominal("orca:max_neighbors=2.5")


def test_a_missing_extra_is_a_clear_import_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "rvo2", None)  # import rvo2 -> ImportError
    with pytest.raises(ImportError, match=r"pip install -e '\.\[orca\]'.*pyrvo2-danieldugas"):
        make_nominal("orca")
