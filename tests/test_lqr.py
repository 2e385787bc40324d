"""The paper's LQR nominal controller (Sec. V: Q = 0.2 I4, R = I2)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cbf_marl.envs.arena import ArenaEnv
from cbf_marl.params import ArenaParams
from cbf_marl.policies.nominal import LQR, NominalController, lqr_gain
from cbf_marl.scenarios import Scenario


@pytest.mark.parametrize(("q", "r"), [(0.2, 1.0), (1.0, 1.0), (3.0, 0.5), (0.01, 2.0)])
def test_gain_matches_closed_form(q, r):
    K = lqr_gain(q, r)
    assert K.shape == (2, 4)
    kp = math.sqrt(q / r)
    kv = math.sqrt(q / r + 2 * math.sqrt(q / r))
    expected = np.array([[kp, 0.0, kv, 0.0], [0.0, kp, 0.0, kv]])
    np.testing.assert_allclose(K, expected, rtol=1e-8, atol=1e-10)


def test_controller_output():
    lqr = LQR()
    assert isinstance(lqr, NominalController)
    with pytest.raises(RuntimeError, match="reset"):
        lqr(np.zeros((1, 2)), np.zeros((1, 2)), np.zeros((1, 2)))
    lqr.reset(np.array([[1.0, 2.0], [0.0, 0.0]]))
    p = np.array([[0.0, 0.0], [3.0, -1.0]])
    v = np.array([[0.5, 0.0], [0.0, 1.0]])
    u = lqr(p, v, np.zeros((2, 2)))
    np.testing.assert_allclose(u, -(p - lqr.goals) @ lqr.K[:, :2].T - v @ lqr.K[:, 2:].T)
    np.testing.assert_allclose(lqr(lqr.goals, np.zeros((2, 2))), 0.0)


def test_lone_agent_converges_in_the_env():
    params = ArenaParams(n_agents=1)
    sc = Scenario(starts=[[-5.0, 3.0]], goals=[[5.0, 3.0]])  # 10 units away
    env = ArenaEnv(params, scenario=sc)
    env.reset()
    lqr = LQR(params)
    lqr.reset(env.goals)
    terminated = truncated = False
    while not (terminated or truncated):
        _, _, terminated, truncated = env.step_accelerations(
            lqr(env.p, env.v, env.a_prev), observe=False
        )
    assert terminated and not truncated
    assert np.linalg.norm(env.p[0] - env.goals[0]) < params.goal_pos_tol
    assert np.linalg.norm(env.v[0]) < params.goal_vel_tol
    # a critically damped-ish axis with poles near -0.67: about 10 s from 10 units
    assert 5.0 < env.time < 20.0
    assert env.accel_clipped[0] == 0


def test_discrete_lqr_gain_close_to_continuous_and_stabilising():
    from cbf_marl.dynamics import discrete_matrices
    from cbf_marl.policies.nominal import LQR, make_nominal

    kc, kd = LQR().K, LQR(discrete=True).K
    assert np.allclose(kd, kc, atol=0.05) and not np.allclose(kd, kc, atol=1e-6)
    Ad, Bd = discrete_matrices(0.05)
    assert np.max(np.abs(np.linalg.eigvals(Ad - Bd @ kd))) < 1.0
    assert make_nominal("lqr:discrete").discrete
    with pytest.raises(ValueError, match="lqr:discrete"):
        make_nominal("pid")


def test_saturated_lqr_is_the_lqr_within_e_max_and_clipped_beyond():
    params = ArenaParams(lqr_max_speed=3.0)
    sat, plain = LQR(params), LQR()
    kp, kv = plain.K[0, 0], plain.K[0, 2]
    assert sat.max_error == pytest.approx(kv / kp * 3.0)
    assert plain.max_error == math.inf
    rng = np.random.default_rng(0)
    goals = rng.normal(size=(200, 2)) * 10
    p = goals + rng.normal(size=(200, 2)) * sat.max_error
    v = rng.normal(size=(200, 2))
    sat.reset(goals)
    plain.reset(goals)
    u_sat, u = sat(p, v), plain(p, v)
    err = np.linalg.norm(p - goals, axis=1)
    inside = err <= sat.max_error
    assert inside.any() and (~inside).any()
    np.testing.assert_array_equal(u_sat[inside], u[inside])  # the paper's LQR, bit for bit
    # beyond e_max: the position term has norm k_p e_max and points at the goal
    pos = -(u_sat + kv * v)
    np.testing.assert_allclose(np.linalg.norm(pos[~inside], axis=1), kp * sat.max_error)
    cos = np.sum(pos * (p - goals), axis=1) / (np.linalg.norm(pos, axis=1) * err)
    np.testing.assert_allclose(cos[~inside], 1.0)


def test_saturated_lqr_bounds_the_speed_from_rest():
    v_max = 4.0
    params = ArenaParams(n_agents=1, lqr_max_speed=v_max)
    lqr, plain = LQR(params), LQR(ArenaParams(n_agents=1))
    goal = np.array([[200.0, 0.0]])
    for ctrl, bounded in ((lqr, True), (plain, False)):
        ctrl.reset(goal)
        p, v, top = np.zeros((1, 2)), np.zeros((1, 2)), 0.0
        for _ in range(4000):  # 200 s at dt = 0.05, exact double-integrator steps
            u = ctrl(p, v)
            p, v = p + params.dt * v + 0.5 * params.dt**2 * u, v + params.dt * u
            top = max(top, float(np.linalg.norm(v)))
        assert np.linalg.norm(p - goal) < 0.1  # still converges
        assert (top <= v_max + 1e-9) == bounded
    assert top > 50.0  # the paper's LQR from 200 m away: ~0.29 x distance


def test_default_lqr_max_speed_leaves_the_paper_lqr_unchanged():
    assert ArenaParams().lqr_max_speed == math.inf
    lqr = LQR()
    rng = np.random.default_rng(1)
    goals, p, v = (rng.normal(size=(50, 2)) * 100 for _ in range(3))
    lqr.reset(goals)
    kp, kv = lqr.K[0, 0], lqr.K[0, 2]
    np.testing.assert_array_equal(lqr(p, v), -kp * (p - goals) - kv * v)


def test_saturated_lqr_is_not_run_by_the_plain_lqr_batch():
    from cbf_marl.montecarlo.batch import batchable
    from cbf_marl.scenarios import sample_trials

    (sc,) = sample_trials(1, seed=0, params=ArenaParams())
    assert batchable("centralized", sc, ArenaParams())
    assert not batchable("centralized", sc, ArenaParams(lqr_max_speed=2.0))
