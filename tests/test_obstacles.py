"""Static circular obstacles (issue 13): barrier terms, scenario validation, every filter."""

from __future__ import annotations

import numpy as np
import pytest

from cbf_marl.barriers import obstacle_h, obstacle_terms
from cbf_marl.dynamics import step
from cbf_marl.montecarlo import run_trial
from cbf_marl.params import ArenaParams
from cbf_marl.policies import POLICIES
from cbf_marl.scenarios import Scenario


@pytest.mark.parametrize("seed", range(4))
def test_obstacle_terms_match_finite_differences(seed):
    """F_ik = h'' + l1 h' + l0 h = a_ik + b_ik u_i, checked by differencing h_ik along the flow."""
    rng = np.random.default_rng(seed)
    p, v, u = rng.normal(0, 5, (3, 2)), rng.normal(0, 2, (3, 2)), rng.normal(0, 3, (3, 2))
    obst = np.column_stack([rng.normal(0, 4, (4, 2)), rng.uniform(0.5, 2.0, 4)])
    r0, l0, l1, dt = 2.0, 6.0, 5.0, 1e-4

    def h_at(t):
        pt, _ = step(p, v, u, t)
        return obstacle_h(pt, obst, r0)

    h0, hp, hm = h_at(0.0), h_at(dt), h_at(-dt)
    F_fd = (hp - 2 * h0 + hm) / dt**2 + l1 * (hp - hm) / (2 * dt) + l0 * h0
    o = obstacle_terms(p, v, obst, r0, l0, l1)
    np.testing.assert_allclose(o.a + np.einsum("nmk,nk->nm", o.b, u), F_fd, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(o.h, h0)
    assert o.h.shape == o.a.shape == (3, 4) and o.b.shape == (3, 4, 2)


#: two agents crossing at right angles, an obstacle slightly off the crossing point
CROSSING = Scenario(
    [[-7.0, 0.0], [0.0, -7.0]], [[7.0, 0.0], [0.0, 7.0]], obstacles=[[0.3, 0.2, 1.5]]
)


def test_unfiltered_agents_drive_through_the_obstacle():
    res = run_trial("none", CROSSING, record=False)
    assert res.h_obs_min < -5.0  # straight through it


@pytest.mark.parametrize("policy", list(POLICIES))
def test_every_filter_keeps_clear_of_obstacles(policy):
    res = run_trial(policy, CROSSING, record=False, max_steps=600)
    assert res.h_obs_min >= -0.05, res.h_obs_min
    assert res.h_min >= -0.05


@pytest.mark.parametrize("policy", list(POLICIES))
def test_obstacle_rows_hold_against_a_nominal_into_the_obstacle(policy):
    """One agent whose nominal pushes straight at an obstacle between it and its goal."""
    sc = Scenario(
        [[-6.0, 0.0], [0.0, 7.0]],
        [[6.0, 0.0], [0.0, 7.0]],
        obstacles=[[0.0, 0.0, 2.0], [0.0, -5.0, 1.0]],
    )
    res = run_trial(policy, sc, record=True, max_steps=300)
    h = np.array([obstacle_h(pk, sc.obstacles, 2.0).min() for pk in res.p])
    assert h.min() >= -0.05
    assert res.h_obs_min == pytest.approx(h.min())


def test_no_obstacles_is_the_paper(params):
    sc = Scenario([[-7.0, 0.0], [7.0, 0.1]], [[7.0, 0.0], [-7.0, 0.1]])
    empty = Scenario(sc.starts, sc.goals, obstacles=np.zeros((0, 3)))
    a = run_trial("pcca", sc, params)
    b = run_trial("pcca", empty, params)
    np.testing.assert_array_equal(a.p, b.p)
    assert a.h_obs_min == float("inf")


@pytest.mark.parametrize(
    "obstacles, match",
    [
        ([[0.0, 0.0]], r"obstacles must have shape \(M, 3\)"),
        ([[0.0, 0.0, -1.0]], "radius must be > 0"),
        ([[0.0, 0.0, np.nan]], "obstacles must be finite"),
    ],
)
def test_bad_obstacles_raise_one_line_errors(obstacles, match):
    with pytest.raises(ValueError, match=match):
        Scenario([[-5.0, 0.0]], [[5.0, 0.0]], obstacles=obstacles)


@pytest.mark.parametrize("where", ["starts", "goals"])
def test_agent_inside_an_obstacle_is_rejected(where):
    pts = {"starts": [[-5.0, 0.0]], "goals": [[5.0, 0.0]]}
    pts[where] = [[0.5, 0.0]]
    sc = Scenario(pts["starts"], pts["goals"], obstacles=[[0.0, 0.0, 1.0]])
    with pytest.raises(ValueError, match=f"{where}: agent 0 is inside obstacle 0"):
        sc.validate(ArenaParams(n_agents=1))


def test_scenario_json_round_trip_keeps_obstacles(tmp_path):
    from cbf_marl.montecarlo.report import load_scenario, save_scenario

    path = save_scenario(tmp_path / "s.json", CROSSING)
    back = load_scenario(path)
    np.testing.assert_array_equal(back.obstacles, CROSSING.obstacles)
    np.testing.assert_array_equal(back.starts, CROSSING.starts)
    plain = load_scenario(save_scenario(tmp_path / "p.json", Scenario([[0, 0]], [[1, 1]])))
    assert plain.obstacles.shape == (0, 3)
    assert "obstacles" not in (tmp_path / "p.json").read_text()


def test_env_observes_nearest_obstacles_and_counts_contacts():
    from cbf_marl.envs.arena import ArenaEnv

    sc = Scenario([[-6.0, 0.0], [6.0, 0.0]], [[6.0, 0.5], [-6.0, 0.5]],
                  obstacles=[[0.0, 0.0, 1.5], [-6.0, 5.0, 1.0], [6.0, 6.0, 0.5]])
    env = ArenaEnv(scenario=sc, observed_obstacles=2)
    obs, infos = env.reset(seed=0)
    assert env.obs_dim == 6 + 6 + 3 * 2
    o0 = obs["agent_0"][12:].reshape(2, 3)
    # agent 0 at (-6, 0): obstacle 1 (surface 4 away) before obstacle 0 (surface 4.5 away)
    np.testing.assert_allclose(o0, [[0.0, 5.0, 1.0], [6.0, 0.0, 1.5]])
    assert infos["agent_0"]["n_obstacle_contacts"] == 0
    assert ArenaEnv(scenario=sc).obs_dim == 12 + 9  # default: the fixed scene's obstacles
    assert ArenaEnv().obs_dim == 6 + 6 * 4  # the paper's observation without obstacles
    # drive agent 0 into obstacle 0 without a filter: it is counted in the cost
    for _ in range(60):
        env.step_accelerations(np.array([[2.0, 0.0], [0.0, 0.0]]))
        if env.violations.n_obstacle_contacts[0]:
            break
    assert env.violations.n_obstacle_contacts[0] == 1
    assert env.violations.cost[0] >= 1.0 and env.violations.depth[0] > 0.0


def test_shield_passes_obstacles_to_its_filter():
    from cbf_marl.shield import shielded_env

    sc = Scenario([[-6.0, 0.0], [6.0, 3.0]], [[6.0, 0.0], [-6.0, 3.0]], obstacles=[[0.0, 0.0, 1.5]])
    env = shielded_env("pcca", scenario=sc)
    env.reset(seed=0)
    arena = env.unwrapped
    touched, h = 0, np.inf
    for _ in range(100):
        u = np.array([[2.0, 0.0], [-2.0, 0.0]])  # agent 0 straight at the obstacle
        env.step(dict(zip(arena.possible_agents, u, strict=True)))
        touched += int(arena.violations.n_obstacle_contacts.sum())
        h = min(h, obstacle_h(arena.p, sc.obstacles, 2.0).min())
    assert h < 1.0  # it was pushed right up to the obstacle
    assert touched == 0 and h > -0.05


@pytest.mark.parametrize("policy", ["df", "dr"])
@pytest.mark.parametrize("radius", [6.0, np.inf])
def test_host_only_obstacle_row_stays_hard_with_n_minus_m_minus_1_neighbours(policy, radius):
    """Issue 20 item 11: host 0 sees N - M - 1 = 1 neighbour within the radius, so its row
    count (1 pair + 1 obstacle + wall) equals N, the count of the all-pairs block. The QP is
    infeasible (obstacle ahead, agent 1 closing from behind); the least-infeasible fallback
    must relax the pair row, never the obstacle row (old code: violated it by 103 / 69)."""
    from cbf_marl.barriers import obstacle_terms as terms
    from cbf_marl.policies import make_policy
    from cbf_marl.policies.base import LEAST_INFEASIBLE, PublicState

    prm = ArenaParams()
    p = np.array([[0.0, 0.0], [-4.5, 0.0], [-5.0, 8.0]])
    v = np.array([[3.0, 0.0], [8.0, 0.0], [0.0, 0.0]])
    obst = np.array([[3.0, 0.0, 0.3]])
    filt = make_policy(policy, prm, sensing_radius=radius)
    filt.reset(3)
    res = filt(PublicState(p, v, np.zeros((3, 2)), 0, obst), np.array([[5.0, 0], [5, 0], [0, 0]]))
    assert res.status[0] == LEAST_INFEASIBLE and res.infeasible[0]
    o = terms(p, v, obst, prm.agent_radius, prm.l0, prm.l1)
    assert o.a[0, 0] + o.b[0, 0] @ res.u[0] >= -1e-6
