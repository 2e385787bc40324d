"""The arena env: PettingZoo conformance, determinism, action checks, episode end, layouts."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from pettingzoo.test import (
    api_test,
    max_cycles_test,
    parallel_api_test,
    parallel_seed_test,
    render_test,
    state_test,
)

from cbf_marl import arena_v0
from cbf_marl.envs.arena import DEFAULT_MAX_ACCEL, ArenaEnv
from cbf_marl.envs.infos import ARENA_INFO_KEYS
from cbf_marl.params import ArenaParams
from cbf_marl.scenarios import Scenario

# unbounded positions/velocities are intentional (the arena wall is soft): see the docstring
pytestmark = pytest.mark.filterwarnings(
    "ignore:.*space value is -?infinity:UserWarning",
    "ignore:render_mode='human' needs an interactive:UserWarning",
)

# three agents far apart, each starting at rest on its goal
AT_GOAL = Scenario(
    starts=[[-5.0, 0.0], [0.0, 0.0], [5.0, 0.0]],
    goals=[[-5.0, 0.0], [0.0, 0.0], [5.0, 0.0]],
)
# agent 1 has somewhere to go
ONE_AWAY = Scenario(
    starts=[[-5.0, 0.0], [0.0, 0.0], [5.0, 0.0]],
    goals=[[-5.0, 0.0], [0.0, 6.0], [5.0, 0.0]],
)


def zeros(env: ArenaEnv) -> dict[str, np.ndarray]:
    return {a: np.zeros(2, np.float32) for a in env.agents}


# ----- PettingZoo's own tests ---------------------------------------------------------------
def test_parallel_api():
    parallel_api_test(arena_v0.parallel_env(), num_cycles=300)


def test_parallel_seed():
    parallel_seed_test(arena_v0.parallel_env, num_cycles=100)


def test_aec_api():
    api_test(arena_v0.env(), num_cycles=100)


def test_max_cycles():
    max_cycles_test(arena_v0)


def test_render():
    render_test(arena_v0.env)


def test_state():
    state_test(arena_v0.env(), arena_v0.parallel_env())


def test_raw_env_is_aec_without_order_enforcing():
    from pettingzoo.utils.wrappers import OrderEnforcingWrapper

    raw = arena_v0.raw_env()
    assert not isinstance(raw, OrderEnforcingWrapper)
    assert isinstance(arena_v0.env(), OrderEnforcingWrapper)
    assert isinstance(raw.unwrapped, ArenaEnv)


# ----- determinism ----------------------------------------------------------------------------
def rollout(seed: int, n_steps: int = 50):
    env = ArenaEnv(n_agents=4)
    obs, infos = env.reset(seed=seed)
    rng = np.random.default_rng(1234)
    out = [(obs, infos)]
    for _ in range(n_steps):
        actions = {a: rng.uniform(-40, 40, 2) for a in env.agents}  # some get clipped
        out.append(env.step(actions))
    return out, env.state()


def test_same_seed_same_rollout():
    (r1, s1), (r2, s2) = rollout(7), rollout(7)
    np.testing.assert_array_equal(s1, s2)
    for a, b in zip(r1, r2, strict=True):
        for d1, d2 in zip(a, b, strict=True):
            assert d1.keys() == d2.keys()
            for k in d1:
                if isinstance(d1[k], np.ndarray):
                    np.testing.assert_array_equal(d1[k], d2[k])
                else:
                    assert d1[k] == d2[k]


def test_different_seed_different_trial():
    (r1, _), (r2, _) = rollout(7, 1), rollout(8, 1)
    assert not np.array_equal(r1[0][0]["agent_0"], r2[0][0]["agent_0"])


def test_unseeded_resets_continue_the_generator():
    env = ArenaEnv()
    env.reset(seed=3)
    first = env.starts.copy()
    env.reset()
    assert not np.array_equal(first, env.starts)
    env.reset(seed=3)
    np.testing.assert_array_equal(first, env.starts)


# ----- actions ------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("action", "match"),
    [
        (np.array([np.nan, 0.0]), "agent_1.*not finite"),
        (np.array([0.0, np.inf]), "agent_1.*not finite"),
        (np.zeros(3), r"agent_1 must have shape \(2,\)"),
        (np.zeros((1, 2)), r"agent_1 must have shape \(2,\)"),
        ("up", "agent_1 must be a numeric array"),
    ],
)
def test_bad_action_raises(action, match):
    env = ArenaEnv()
    env.reset(seed=0)
    actions = zeros(env)
    actions["agent_1"] = action
    with pytest.raises(ValueError, match=match):
        env.step(actions)


def test_unknown_and_missing_agents_raise():
    env = ArenaEnv()
    env.reset(seed=0)
    actions = zeros(env)
    actions["agent_9"] = np.zeros(2)
    with pytest.raises(ValueError, match=r"unknown agents \['agent_9'\]"):
        env.step(actions)
    actions = zeros(env)
    del actions["agent_3"]
    with pytest.raises(ValueError, match=r"no action for live agents \['agent_3'\]"):
        env.step(actions)
    with pytest.raises(ValueError, match="must be a dict"):
        env.step([np.zeros(2)] * 5)


def test_step_accelerations_checks_shape_and_values():
    env = ArenaEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(5, 2\)"):
        env.step_accelerations(np.zeros((4, 2)))
    u = np.zeros((5, 2))
    u[2, 0] = np.nan
    with pytest.raises(ValueError, match=r"\['agent_2'\].*not finite"):
        env.step_accelerations(u)
    assert env.num_steps == 0  # nothing was applied


def test_step_order_errors():
    env = ArenaEnv(max_cycles=1)
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})
    env.reset(seed=0)
    env.step(zeros(env))
    assert env.agents == []
    with pytest.raises(RuntimeError, match="episode is over"):
        env.step({})


def test_clipping_is_applied_and_counted():
    env = ArenaEnv(scenario=ONE_AWAY, max_accel=30.0)
    params = env.params
    env.reset()
    actions = zeros(env)
    actions["agent_1"] = np.array([100.0, -100.0])
    actions["agent_2"] = np.array([31.0, 5.0])
    _, _, _, _, infos = env.step(actions)
    np.testing.assert_array_equal(env.a_prev[1], [30.0, -30.0])
    np.testing.assert_array_equal(env.a_prev[2], [30.0, 5.0])
    np.testing.assert_allclose(env.v[1], np.array([30.0, -30.0]) * params.dt)
    assert [infos[a]["accel_clipped"] for a in env.possible_agents] == [0, 2, 1]
    actions["agent_2"] = np.array([0.0, 0.0])
    _, _, _, _, infos = env.step(actions)
    assert [infos[a]["accel_clipped"] for a in env.possible_agents] == [0, 4, 1]


def test_dict_step_matches_array_step():
    e1, e2 = ArenaEnv(), ArenaEnv()
    e1.reset(seed=5)
    e2.reset(seed=5)
    rng = np.random.default_rng(0)
    for _ in range(10):
        u = rng.normal(size=(5, 2))
        obs1, rew1, *_ = e1.step(dict(zip(e1.agents, u, strict=True)))
        obs2, rew2, *_ = e2.step_accelerations(u)
        np.testing.assert_array_equal(np.stack(list(obs1.values())), obs2)
        np.testing.assert_array_equal(list(rew1.values()), rew2)
    np.testing.assert_array_equal(e1.p, e2.p)
    assert e2.step_accelerations(np.zeros((5, 2)), observe=False)[0] is None


# ----- episode end ----------------------------------------------------------------------------
def test_terminates_when_all_converged():
    env = ArenaEnv(scenario=AT_GOAL)
    env.reset()
    assert env.converged.all()
    obs, rew, term, trunc, infos = env.step(zeros(env))
    assert all(term.values()) and not any(trunc.values())
    assert env.agents == []
    assert all(infos[a]["converged"] for a in env.possible_agents)
    # no arrival bonus for an agent that never left its goal, no progress, no effort
    assert rew == dict.fromkeys(env.possible_agents, 0.0)


def test_no_termination_while_one_agent_is_away():
    env = ArenaEnv(scenario=ONE_AWAY, max_cycles=5)
    env.reset()
    for _ in range(4):
        _, _, term, trunc, infos = env.step(zeros(env))
        assert not any(term.values()) and not any(trunc.values())
    assert [infos[a]["converged"] for a in env.possible_agents] == [True, False, True]


def test_truncation_at_max_cycles():
    env = ArenaEnv(max_cycles=3)
    env.reset(seed=1)
    for k in range(3):
        _, _, term, trunc, _ = env.step(zeros(env))
        assert all(trunc.values()) == (k == 2)
        assert not any(term.values())
    assert env.agents == [] and env.num_steps == 3
    assert env.time == pytest.approx(3 * env.params.dt)


def test_arrival_reward_once():
    # agent 0 drifts slowly through its goal, turns round and drifts through it again;
    # agent 1 stays put away from its goal so the episode does not end
    sc = Scenario(
        starts=[[0.0, 0.0], [5.0, 0.0]],
        goals=[[0.3, 0.0], [5.0, 5.0]],
        velocities=[[0.05, 0.0], [0.0, 0.0]],
    )
    env = ArenaEnv(scenario=sc, reward_progress=0.0, reward_effort=0.0)
    env.reset()
    rewards, conv = [], []
    u = np.zeros((2, 2))
    for _ in range(400):
        _, rew, term, _ = env.step_accelerations(u)
        rewards.append(rew[0])
        conv.append(bool(env.converged[0]))
        u[0, 0] = -2.0 if env.p[0, 0] > 0.45 and env.v[0, 0] > 0 else 0.0  # turn round
        assert not term
    conv = np.array(conv)
    entries = np.flatnonzero(conv[1:] & ~conv[:-1]) + 1
    assert len(entries) == 2  # it did converge twice ...
    assert rewards[entries[0]] == 5.0  # ... and was paid once, on the first arrival
    assert sum(rewards) == 5.0


def test_lone_agent_reward_terms():
    p = ArenaParams(n_agents=1)
    env = ArenaEnv(p, scenario=Scenario(starts=[[0.0, 0.0]], goals=[[3.0, 4.0]]))
    env.reset()
    u = np.array([[2.0, 1.0]])
    _, rew, *_ = env.step_accelerations(u)
    d1 = np.linalg.norm(env.p[0] - env.goals[0])
    assert rew[0] == pytest.approx((5.0 - d1) - 0.001 * 5.0)


def test_contact_and_wall_penalties():
    # two agents 4.01 apart (2 r0 = 4); agent 1 brakes, so they touch; it also crosses the wall
    p = ArenaParams(n_agents=2)
    sc = Scenario(
        starts=[[4.99, 0.0], [9.0, 0.0]],
        goals=[[4.99, 0.0], [9.0, 0.0]],
        velocities=[[2.0, 0.0], [2.0, 0.0]],
    )
    env = ArenaEnv(p, scenario=sc, reward_progress=0.0, max_accel=30.0)
    env.reset()
    assert env.h_min >= 0.0
    _, rew, *_ = env.step_accelerations(np.array([[0.0, 0.0], [-20.0, 0.0]]))
    assert env.h_agents[0] < 0 and env.collided.all()
    assert rew[0] == pytest.approx(-10.0)
    # agent 1: contact, outside |p| <= 9, effort
    assert rew[1] == pytest.approx(-10.0 - 1.0 - 0.001 * 400.0)


# ----- infos ----------------------------------------------------------------------------------
INFO_KEYS = set(ARENA_INFO_KEYS)  # docs/env.md, "Info keys"; the README lists them (tested)


def test_info_keys_and_values():
    env = ArenaEnv()
    _, infos = env.reset(seed=2)
    assert set(infos) == set(env.possible_agents)
    for info in infos.values():
        assert set(info) == INFO_KEYS
        assert info["accel_clipped"] == 0 and info["cost"] == 0.0
    h_track = []
    for _ in range(20):
        _, _, _, _, infos = env.step({a: np.array([3.0, -2.0]) for a in env.agents})
        assert set(infos["agent_0"]) == INFO_KEYS
        h_track.append(env.h_agents.copy())
    r0sq = (2 * env.params.agent_radius) ** 2
    for i, a in enumerate(env.possible_agents):
        d = min(np.linalg.norm(env.p[i] - env.p[j]) for j in range(5) if j != i)
        assert infos[a]["min_distance"] == pytest.approx(d)
        assert infos[a]["h"] == pytest.approx(d * d - r0sq)
    assert isinstance(infos["agent_0"]["collided"], bool)
    assert isinstance(infos["agent_0"]["converged"], bool)
    assert isinstance(infos["agent_0"]["accel_clipped"], int)


def test_h_min_tracks_minimum_over_time_including_initial_state():
    # head-on pair at constant velocity: they pass through each other (no physics)
    p = ArenaParams(n_agents=2)
    sc = Scenario(
        starts=[[-6.0, 0.5], [6.0, -0.5]],
        goals=[[-6.0, 0.5], [6.0, -0.5]],
        velocities=[[3.0, 0.0], [-3.0, 0.0]],
    )
    env = ArenaEnv(p, scenario=sc)
    env.reset()
    seen = [env.h_agents[0]]
    for _ in range(80):
        env.step_accelerations(np.zeros((2, 2)))
        seen.append(float(np.sum((env.p[0] - env.p[1]) ** 2) - 16.0))
    assert env.h_min == pytest.approx(min(seen))
    assert env.h_min == pytest.approx(1.0 - 16.0, abs=0.2)  # closest approach: |xi| = 1
    assert env.h_min_agents.tolist() == [env.h_min, env.h_min]
    assert env.collided.all()
    # moving away again: current h is large, h_min remains
    assert env.h_agents[0] > 0


def test_h_min_includes_the_initial_instant():
    sc = Scenario(
        starts=[[-2.25, 0.0], [2.25, 0.0]],
        goals=[[-2.25, 0.0], [2.25, 0.0]],
        velocities=[[-1.0, 0.0], [1.0, 0.0]],  # moving apart from 4.5 units
    )
    env = ArenaEnv(scenario=sc)
    _, infos = env.reset()
    assert infos["agent_0"]["h_min"] == pytest.approx(4.5**2 - 16.0)
    for _ in range(10):
        _, _, _, _, infos = env.step(zeros(env))
    assert env.h_min == pytest.approx(4.5**2 - 16.0)
    assert infos["agent_1"]["h_min"] == env.h_min < infos["agent_1"]["h"]
    assert not env.collided.any()


def test_lone_agent_h_is_inf():
    env = ArenaEnv(n_agents=1)
    obs, infos = env.reset(seed=0)
    assert obs["agent_0"].shape == (6,)
    assert infos["agent_0"]["h"] == np.inf and env.h_min == np.inf
    assert infos["agent_0"]["min_distance"] == np.inf


# ----- observation / state layout -------------------------------------------------------------
def test_observation_layout_matches_docstring():
    sc = Scenario(
        starts=[[-5.0, 1.0], [0.0, 0.0], [4.0, -3.0]],
        goals=[[1.0, 6.0], [-6.0, 0.0], [0.0, -7.0]],
        velocities=[[1.0, 0.0], [0.0, 2.0], [-1.0, -1.0]],
    )
    env = ArenaEnv(scenario=sc)
    assert env.possible_agents == ["agent_0", "agent_1", "agent_2"]
    obs, _ = env.reset()
    o = obs["agent_1"]
    assert o.dtype == np.float32 and o.shape == (6 + 6 * 2,)
    assert env.observation_space("agent_1").shape == o.shape
    np.testing.assert_allclose(o[0:2], [0.0, 0.0])  # p_1
    np.testing.assert_allclose(o[2:4], [0.0, 2.0])  # v_1
    np.testing.assert_allclose(o[4:6], [-6.0, 0.0])  # g_1
    np.testing.assert_allclose(o[6:10], [-5.0, 1.0, 4.0, -3.0])  # p_0 - p_1, p_2 - p_1
    np.testing.assert_allclose(o[10:14], [1.0, -2.0, -1.0, -3.0])  # v_0 - v_1, v_2 - v_1
    np.testing.assert_allclose(o[14:18], 0.0)  # a_0, a_2 at reset
    u = np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])
    obs, *_ = env.step(dict(zip(env.agents, u, strict=True)))
    o2, o0 = obs["agent_2"], obs["agent_0"]
    np.testing.assert_allclose(o2[14:18], [1.0, 2.0, 3.0, 4.0])  # a_0, a_1
    np.testing.assert_allclose(o0[14:18], [3.0, 4.0, 5.0, 6.0])  # a_1, a_2
    np.testing.assert_allclose(o0[6:8], env.p[1] - env.p[0], rtol=1e-6)
    np.testing.assert_allclose(o2[8:10], env.p[1] - env.p[2], rtol=1e-6)
    np.testing.assert_allclose(o2[12:14], env.v[1] - env.v[2], rtol=1e-6)
    for a in env.possible_agents:
        assert env.observation_space(a).contains(obs[a])


def test_observation_bounds_hold_for_goals_on_the_rim():
    R = ArenaParams().wall_radius
    sc = Scenario(starts=[[0.0, 0.0]], goals=[[R, 0.0]])
    env = ArenaEnv(scenario=sc)
    obs, _ = env.reset()
    space = env.observation_space("agent_0")
    assert space.contains(obs["agent_0"])
    assert space.high[4] == np.float32(R)
    assert space.high[0] == np.inf and space.low[2] == -np.inf


def test_state_layout():
    env = ArenaEnv(scenario=ONE_AWAY)
    env.reset()
    env.step_accelerations(np.ones((3, 2)))
    s = env.state()
    assert s.shape == (24,) and s.dtype == np.float32 and env.state_space.shape == (24,)
    np.testing.assert_allclose(s[8:10], env.p[1])
    np.testing.assert_allclose(s[10:12], env.v[1])
    np.testing.assert_allclose(s[12:14], env.goals[1])
    np.testing.assert_allclose(s[14:16], [1.0, 1.0])


def test_spaces_are_the_same_object():
    env = ArenaEnv()
    for a in env.possible_agents:
        assert env.action_space(a) is env.action_space(a)
        assert env.observation_space(a) is env.observation_space(a)
    sp = env.action_space("agent_0")
    assert sp.dtype == np.float32 and sp.shape == (2,)
    m = float(np.float32(DEFAULT_MAX_ACCEL))
    assert sp.high.tolist() == [m, m] and sp.low.tolist() == [-m, -m]


# ----- scenarios and construction -------------------------------------------------------------
def test_options_scenario_pins_the_trial():
    env = ArenaEnv(scenario=AT_GOAL)
    env.reset(seed=0, options={"scenario": ONE_AWAY})
    np.testing.assert_array_equal(env.goals, ONE_AWAY.goals)
    env.reset(seed=1)  # back to the constructor's fixed scenario
    np.testing.assert_array_equal(env.goals, AT_GOAL.goals)
    rnd = ArenaEnv(n_agents=3)
    rnd.reset(seed=0, options={"scenario": ONE_AWAY})
    np.testing.assert_array_equal(rnd.starts, ONE_AWAY.starts)
    np.testing.assert_array_equal(rnd.p, ONE_AWAY.starts)
    sc = Scenario(ONE_AWAY.starts, ONE_AWAY.goals, velocities=np.ones((3, 2)))
    rnd.reset(options={"scenario": sc})
    np.testing.assert_array_equal(rnd.v, np.ones((3, 2)))
    assert rnd.scenario is sc


def test_bad_scenarios_are_rejected():
    env = ArenaEnv(n_agents=3)
    overlap = Scenario(starts=[[0.0, 0.0], [1.0, 0.0], [6.0, 0.0]], goals=AT_GOAL.goals)
    with pytest.raises(ValueError, match=r"options\['scenario'\].*overlap"):
        env.reset(options={"scenario": overlap})
    with pytest.raises(ValueError, match="2 agents but the env has n_agents=3"):
        env.reset(options={"scenario": Scenario([[0.0, 0.0], [5.0, 0.0]], [[0, 0], [5, 0]])})
    with pytest.raises(ValueError, match="must be a Scenario"):
        env.reset(options={"scenario": AT_GOAL.starts})
    outside = Scenario(starts=[[0.0, 0.0]], goals=[[10.0, 0.0]])
    with pytest.raises(ValueError, match="scenario does not fit.*not fully inside"):
        ArenaEnv(scenario=outside)
    with pytest.raises(ValueError, match="scenario has 3 agents"):
        ArenaEnv(ArenaParams(n_agents=5), scenario=AT_GOAL)


def test_scenario_sets_n_agents_when_nothing_else_does():
    env = ArenaEnv(scenario=AT_GOAL)
    assert env.params.n_agents == 3 and len(env.possible_agents) == 3


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"render_mode": "ansi"}, "render_mode"),
        ({"max_cycles": 0}, "max_cycles"),
        ({"max_cycles": 2.5}, "max_cycles"),
        ({"n_agents": 0}, "n_agents"),
        ({"n_agents": 40, "arena_radius": 11.0}, "n_agents=40"),
        ({"n_agents": 15, "arena_radius": 11.0}, "arena_radius=11 is too small"),
        ({"arena_radius": 1.0}, "arena_radius"),
        ({"arena_radius": float("inf")}, "arena_radius"),
        ({"max_accel": 0.0}, "max_accel"),
        ({"max_accel": float("inf")}, "max_accel"),
        ({"n_agents": True}, "n_agents"),
        ({"reward_collision": float("nan")}, "reward_collision"),
        ({"reward_wall": "big"}, "reward_wall"),
        ({"params": {"n_agents": 5}}, "params"),
    ],
)
def test_constructor_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ArenaEnv(**kwargs)


def test_n_agents_override_and_defaults():
    env = ArenaEnv(ArenaParams(n_agents=5), n_agents=7)
    assert env.params.n_agents == 7 and env.possible_agents[-1] == "agent_6"
    assert env.observation_space("agent_0").shape == (6 + 6 * 6,)
    assert env.state_space.shape == (56,)
    assert ArenaEnv().max_cycles == 2000
    assert ArenaEnv(max_cycles=10).max_cycles == 10
    assert env.metadata["name"] == "arena_v0" and str(env) == "arena_v0"


def test_import_does_not_load_matplotlib():
    code = "import sys, cbf_marl.arena_v0; print('matplotlib' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
