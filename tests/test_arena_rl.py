"""arena_rl_v0 as a MARL benchmark: batched obs/state/reward functions, the normalised state,
action clipping in infos, per-agent termination, one default shield, and SuperSuit's SB3 recipe
(seed, truncation, final infos) with the real SuperSuit and SB3."""

from __future__ import annotations

import inspect
import re
from pathlib import Path

import numpy as np
import pytest

from cbf_marl import arena_rl_v0
from cbf_marl.params import ArenaParams
from cbf_marl.rl.env import (
    DEFAULT_BARRIER_MARGIN,
    DEFAULT_SHIELD,
    TASK_REWARDS,
    SharedPolicyEnv,
    task_rewards,
)
from cbf_marl.rl.features import RLSpec, count_clipped, rl_features, rl_state
from cbf_marl.rl.rewards import ARENA_RL_REWARDS
from cbf_marl.scenarios import Scenario

ROOT = Path(__file__).resolve().parents[1]


# ----- array functions over a leading batch axis ----------------------------------------------
@pytest.mark.parametrize("n", [1, 2, 5])
def test_features_and_state_broadcast_over_batch_axes(n):
    rng = np.random.default_rng(n)
    params = ArenaParams(n_agents=n)
    shape = (2, 3, n, 2)
    p, v = rng.uniform(-12, 12, shape), rng.normal(0, 3, shape)
    g, a = rng.uniform(-8, 8, shape), rng.normal(0, 6, shape)
    p[0, 0] = 1.0  # ties between distances
    f = rl_features(p, v, g, a, params)
    s = rl_state(p, v, g, a)
    assert f.shape == (2, 3, n, RLSpec().dim) and s.shape == (2, 3, 8 * n)
    for i in range(2):
        for j in range(3):
            np.testing.assert_array_equal(
                f[i, j], rl_features(p[i, j], v[i, j], g[i, j], a[i, j], params)
            )
            np.testing.assert_array_equal(s[i, j], rl_state(p[i, j], v[i, j], g[i, j], a[i, j]))


def test_task_rewards_broadcast_over_batch_axes():
    rng = np.random.default_rng(0)
    w = SharedPolicyEnv(n_agents=3, **{k: float(rng.normal()) for k in TASK_REWARDS})
    B, n = 4, 3
    args = [
        rng.normal(size=(B, n, 2)),  # a_prev
        rng.normal(size=(B, n, 2)),  # u_nom
        rng.normal(size=(B, n)),  # h
        rng.uniform(3.5, 6, (B, n)),  # min_distance
        rng.integers(0, 2, (B, n)).astype(float),  # cost
        np.array([True, False, False, True]),  # terminated
        rng.uniform(0, 5, (B, n)),  # goal distance
        rng.random((B, n)) < 0.5,  # converged
    ]
    r = task_rewards(w, *args)
    assert r is not None and r.shape == (B, n)
    for b in range(B):
        np.testing.assert_array_equal(r[b], task_rewards(w, *(x[b] for x in args)))
    # the distance term: d (m) per step, the goal term: 1 per step converged
    w = SharedPolicyEnv(n_agents=2, **{**{k: 0.0 for k in TASK_REWARDS}, "reward_distance": -1.0})
    d = np.array([0.0, 0.1, 100.0])
    z = np.zeros((3, 2))
    got = task_rewards(w, z, z, z[:, 0], z[:, 0], z[:, 0], np.array(False), d, d < 0.05)
    np.testing.assert_allclose(got, [0.0, -0.1, -100.0])
    w.reward_goal = 2.0
    got = task_rewards(w, z, z, z[:, 0], z[:, 0], z[:, 0], np.array(False), d, d < 0.05)
    np.testing.assert_allclose(got, [2.0, -0.1, -100.0])
    with pytest.raises(ValueError, match="goal_distance"):
        task_rewards(w, z, z, z[:, 0], z[:, 0], z[:, 0], np.array(False))


# ----- state, action clipping, defaults ---------------------------------------------------------
def test_state_is_normalised_like_the_observations():
    env = arena_rl_v0.parallel_env(n_agents=4)
    env.reset(seed=3)
    env.step({a: np.array([0.5, -0.5], np.float32) for a in env.agents})
    s, a, spec = env.state(), env.arena, env.spec
    assert env.state_space.shape == (32,) and env.state_space.contains(s)
    per = s.reshape(4, 8)
    np.testing.assert_allclose(per[:, 0:2], a.p / spec.pos_scale, rtol=1e-6)
    np.testing.assert_allclose(per[:, 2:4], a.v / spec.vel_scale, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(per[:, 4:6], a.goals / spec.pos_scale, rtol=1e-6)
    np.testing.assert_allclose(per[:, 6:8], a.a_prev / spec.accel_scale, rtol=1e-6)
    assert np.abs(s).max() <= 1.0  # O(1), not metres


def test_out_of_box_actions_are_clipped_and_counted_in_infos():
    env = arena_rl_v0.parallel_env(n_agents=3)
    _, infos = env.reset(seed=0)
    assert all(i["action_clipped"] == 0 for i in infos.values())
    act = {
        "agent_0": np.array([2.0, 0.5]),
        "agent_1": np.array([-3.0, 1.5]),
        "agent_2": np.zeros(2),
    }
    _, _, _, _, infos = env.step(act)
    assert [infos[a]["action_clipped"] for a in env.possible_agents] == [1, 2, 0]
    np.testing.assert_allclose(infos["agent_0"]["filter_u_nominal"], [5.0, 2.5])  # clipped to 1
    _, _, _, _, infos = env.step(act)
    assert [infos[a]["action_clipped"] for a in env.possible_agents] == [2, 4, 0]  # cumulative
    assert isinstance(infos["agent_1"]["action_clipped"], int)
    np.testing.assert_array_equal(count_clipped(np.array([[[1.0, -1.0]], [[1.01, 0]]])), [[0], [1]])
    _, infos = env.reset(seed=1)
    assert infos["agent_1"]["action_clipped"] == 0


def test_one_default_shield_and_the_documented_default_rewards():
    assert DEFAULT_SHIELD == "none"
    assert inspect.signature(SharedPolicyEnv).parameters["shield"].default == DEFAULT_SHIELD
    fns = (arena_rl_v0.parallel_env, arena_rl_v0.env, arena_rl_v0.raw_env, arena_rl_v0.vector_env)
    for fn in fns:
        assert inspect.signature(fn).parameters["shield"].default == DEFAULT_SHIELD
    assert arena_rl_v0.parallel_env().shield_name == SharedPolicyEnv().shield_name == "none"
    assert arena_rl_v0.parallel_env().reward_weights == ARENA_RL_REWARDS
    doc = (ROOT / "docs" / "env.md").read_text()
    for key, w in ARENA_RL_REWARDS.items():  # every default weight is in the docs' table
        assert re.search(rf"`{key}`\s*\|\s*`?{w:g}`?\s*\|", doc), key


def test_the_shields_barrier_margin_default_and_overrides():
    m = DEFAULT_BARRIER_MARGIN
    assert m > 0
    env = arena_rl_v0.parallel_env(shield="pcca")
    assert env.params.barrier_margin == m
    assert env.shield.filter.params.r_sq == pytest.approx(16.0 + m)  # r^2 = (2 r0)^2 + m
    assert arena_rl_v0.vector_env(2, shield="pcca").params.barrier_margin == m
    assert arena_rl_v0.parallel_env(n_agents=8).params.barrier_margin == m  # scaled arena too
    assert arena_rl_v0.parallel_env(barrier_margin=0.0).params.barrier_margin == 0.0
    given = ArenaParams(barrier_margin=0.5)
    assert arena_rl_v0.parallel_env(params=given).params.barrier_margin == 0.5  # params' own
    assert arena_rl_v0.parallel_env(params=given, barrier_margin=0.1).params.barrier_margin == 0.1
    sc = Scenario(np.array([[-5.0, 0.0], [5.0, 0.0], [0.0, 6.0]]),
                  np.array([[5.0, 0.0], [-5.0, 0.0], [0.0, -6.0]]), np.zeros((3, 2)))
    assert arena_rl_v0.parallel_env(scenario=sc).params.n_agents == 3  # the scenario's N
    for bad in (-0.1, "0.2", True, float("nan")):
        with pytest.raises(ValueError, match="barrier_margin"):
            arena_rl_v0.parallel_env(barrier_margin=bad)


def test_the_margin_changes_nothing_unshielded():
    """m only enters the shield's barrier: the unshielded env (SB3's training env) steps bit for
    bit the same with and without it (observations, rewards, costs, h_min)."""
    runs = []
    for m in (0.0, 1.0):
        env = arena_rl_v0.parallel_env(barrier_margin=m, max_cycles=40)
        obs, _ = env.reset(seed=3)
        rng = np.random.default_rng(0)
        trace = [np.stack([obs[a] for a in env.possible_agents])]
        while env.agents:
            act = {a: rng.uniform(-1, 1, 2).astype(np.float32) for a in env.agents}
            obs, rew, _, _, infos = env.step(act)
            trace.append(np.stack([obs[a] for a in env.possible_agents]))
            trace.append(np.array([[rew[a], infos[a]["cost"], infos[a]["h_min"]]
                                   for a in env.possible_agents]))
        runs.append(trace)
    assert len(runs[0]) == len(runs[1])
    for x, y in zip(*runs, strict=True):
        np.testing.assert_array_equal(x, y)


def test_the_margin_keeps_a_head_on_push_off_contact_and_h_is_the_true_radius():
    """Two agents pushing at each other with saturated nominals behind PCCA: the margin keeps
    the true h_min (against 2 r0, not the inflated r) higher than without it."""
    sc = Scenario(np.array([[-3.0, 0.0], [3.0, 0.0]]), np.array([[6.0, 0.0], [-6.0, 0.0]]),
                  np.zeros((2, 2)))
    h = {}
    for m in (0.0, DEFAULT_BARRIER_MARGIN):
        env = arena_rl_v0.parallel_env(shield="pcca", scenario=sc, barrier_margin=m,
                                       max_cycles=80)
        env.reset(seed=0)
        push = {"agent_0": np.array([1.0, 0.0]), "agent_1": np.array([-1.0, 0.0])}
        while env.agents:
            _, _, _, _, infos = env.step(push)
        h[m] = min(infos[a]["h_min"] for a in env.possible_agents)
        d = np.linalg.norm(env.arena.p[0] - env.arena.p[1])
        assert env.arena.h_min <= d**2 - 16.0 + 1e-9  # measured against (2 r0)^2
    assert h[DEFAULT_BARRIER_MARGIN] > h[0.0] + 0.5 * DEFAULT_BARRIER_MARGIN
    assert h[DEFAULT_BARRIER_MARGIN] > 0.0


def test_training_keeps_its_own_reward_weights():
    pytest.importorskip("stable_baselines3")
    from cbf_marl.rl.training import DEFAULT_REWARDS, TrainConfig, make_env

    # every weight explicit in training (the cost weight is -cost_penalty)
    assert set(DEFAULT_REWARDS) | {"reward_cost"} == set(ARENA_RL_REWARDS)
    got = make_env(TrainConfig(n_agents=2)).reward_weights
    assert got == {**DEFAULT_REWARDS, "reward_cost": 0.0}
    assert make_env(TrainConfig(n_agents=2)).params.barrier_margin == 0.0  # the paper's barrier


def test_the_action_box_is_plus_minus_10_everywhere_in_the_docs():
    from cbf_marl.envs.setup import DEFAULT_MAX_ACCEL

    assert DEFAULT_MAX_ACCEL == 10.0
    for page in sorted((ROOT / "docs").glob("*.md")) + [ROOT / "README.md"]:
        text = page.read_text()
        assert not re.search(r"(±|\+-|\\pm ?)30\b", text), page.name


# ----- per-agent termination --------------------------------------------------------------------
def _pd(env, names):
    """Normalized PD actions towards each goal (the arena's LQR gains are too slow here)."""
    a = env.arena
    u = 2.0 * (a.goals - a.p) - 3.0 * a.v
    return {
        n: np.clip(u[env.possible_agents.index(n)] / env.spec.accel_scale, -1, 1) for n in names
    }


def test_terminate_on_arrival_removes_an_agent_that_is_home():
    sc = Scenario(starts=[[-5.0, 0.0], [5.0, 0.0]], goals=[[-5.0, 0.0], [5.0, 1.0]])
    env = arena_rl_v0.parallel_env(n_agents=2, scenario=sc, terminate_on_arrival=True)
    env.reset(seed=0)
    obs, rew, term, trunc, infos = env.step(_pd(env, env.agents))
    assert term == {"agent_0": True, "agent_1": False} and not any(trunc.values())
    assert set(obs) == set(rew) == set(infos) == {"agent_0", "agent_1"}  # its last ones
    assert infos["agent_0"]["converged"] and env.agents == ["agent_1"]
    with pytest.raises(ValueError, match="agent_0.*terminated"):
        env.step({"agent_0": np.zeros(2), "agent_1": np.zeros(2)})
    steps = 1
    while env.agents:
        obs, rew, term, trunc, infos = env.step(_pd(env, env.agents))
        assert set(obs) == {"agent_1"}  # the terminated agent is absent from every dict
        steps += 1
        assert steps < 400
    assert term == {"agent_1": True} and not trunc["agent_1"]
    # the terminated agent stayed in the arena, at its goal
    assert np.linalg.norm(env.arena.p[0] - sc.goals[0]) < 0.1
    # without the option the agent at home stays and the episode ends together
    env = arena_rl_v0.parallel_env(n_agents=2, scenario=sc)
    env.reset(seed=0)
    _, _, term, _, _ = env.step(_pd(env, env.agents))
    assert term == {"agent_0": False, "agent_1": False} and len(env.agents) == 2


def test_terminate_on_arrival_passes_the_parallel_api_test():
    from pettingzoo.test import parallel_api_test

    parallel_api_test(
        arena_rl_v0.parallel_env(n_agents=3, terminate_on_arrival=True), num_cycles=60
    )
    with pytest.raises(ValueError, match="terminate_on_arrival"):
        arena_rl_v0.parallel_env(terminate_on_arrival="yes")


# ----- PettingZoo's SB3 recipe with the real SuperSuit and SB3 ----------------------------------
def _recipe(env, k=1, base_class="stable_baselines3"):
    ss = pytest.importorskip("supersuit")
    vec = ss.pettingzoo_env_to_vec_env_v1(env)
    return ss.concat_vec_envs_v1(vec, k, base_class=base_class)


def test_sb3_recipe_with_seed_works_through_our_wrapper_and_is_reproducible():
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import PPO

    from cbf_marl.rl.vec_env import SuperSuitVecEnv

    raw = _recipe(arena_rl_v0.parallel_env(n_agents=2, max_cycles=20), k=2)
    with pytest.raises(AttributeError, match="seed"):  # SuperSuit's bug, documented
        PPO("MlpPolicy", raw, seed=0, n_steps=16, batch_size=32)
    params = []
    for _ in range(2):
        venv = SuperSuitVecEnv(_recipe(arena_rl_v0.parallel_env(n_agents=2, max_cycles=20), k=2))
        assert venv.num_envs == 4 and venv.n_agents == 2
        model = PPO("MlpPolicy", venv, seed=0, n_steps=16, batch_size=32, n_epochs=1)
        model.learn(64)
        params.append(
            np.concatenate([p.detach().numpy().ravel() for p in model.policy.parameters()])
        )
    np.testing.assert_array_equal(params[0], params[1])


#: two agents driving into each other: in contact from the first step on (cost 1 per agent-step)
_HEAD_ON = Scenario(
    starts=[[-2.1, 0.0], [2.1, 0.0]],
    goals=[[6.0, 0.0], [-6.0, 0.0]],
    velocities=[[3.0, 0.0], [-3.0, 0.0]],
)


@pytest.mark.parametrize("base_class", ["stable_baselines3", "gymnasium"])
def test_final_step_infos_survive_and_truncation_is_reported(base_class):
    pytest.importorskip("stable_baselines3")
    from cbf_marl.rl.vec_env import SuperSuitVecEnv

    def make():
        return arena_rl_v0.parallel_env(n_agents=2, scenario=_HEAD_ON, max_cycles=3)

    zero = np.zeros((2, 2), np.float32)
    # SuperSuit alone: the final step's infos are the next episode's reset infos
    raw = _recipe(make(), base_class="gymnasium")
    raw.reset(seed=0)
    for _ in range(3):
        _, _, _, truncs, infos = raw.step(zero)
    assert truncs.all() and infos[0]["episode_cost"] == 0.0  # reset's, not the episode's 3
    # ours: the final step's, with TimeLimit.truncated, the reset infos in reset_infos
    venv = SuperSuitVecEnv(_recipe(make(), base_class=base_class))
    venv.seed(0)
    venv.reset()
    assert venv.reset_infos[0]["episode_cost"] == 0.0 and "h_min" in venv.reset_infos[0]
    for k in range(3):
        _, _, dones, infos = venv.step(zero)
        assert dones.all() == (k == 2)
    assert [i["episode_cost"] for i in infos] == [3.0, 3.0]
    assert [i["TimeLimit.truncated"] for i in infos] == [True, True]
    assert all(i["collided"] for i in infos)
    assert [i["episode_cost"] for i in venv.reset_infos] == [0.0, 0.0]  # the new episode's
    assert venv.get_attr("shield_name") == ["none", "none"]


def test_sb3_example_reports_how_episodes_ended():
    text = (ROOT / "examples" / "sb3_supersuit_ppo.py").read_text()
    assert "SuperSuitVecEnv(" in text and "TimeLimit.truncated" in text


def test_the_documented_sb3_recipe_runs_as_written():
    pytest.importorskip("stable_baselines3")
    from test_quickstarts import python_blocks

    (code,) = python_blocks("docs/env.md", "## SB3 and SuperSuit")
    assert 'PPO("MlpPolicy", SuperSuitVecEnv(venv), seed=0)' in code
    learn = "model.learn(1_000_000)"
    assert learn in code
    scope: dict = {}
    exec(code.replace(learn, "obs = model.env.reset()"), scope)  # all but the 1M steps
    assert scope["obs"].shape == (40, 37) and scope["model"].seed == 0


def test_vector_env_counts_clipped_actions_like_the_single_env():
    venv = arena_rl_v0.vector_env(num_envs=2, n_agents=3)
    _, infos = venv.reset(seed=5)
    assert infos["action_clipped"].tolist() == [[0, 0, 0], [0, 0, 0]]
    rng = np.random.default_rng(0)
    single = [arena_rl_v0.parallel_env(n_agents=3) for _ in range(2)]
    for b, env in enumerate(single):
        env.reset(seed=5 + b)
    for _ in range(3):
        act = rng.uniform(-2, 2, (2, 3, 2)).astype(np.float32)
        _, rew, _, _, infos = venv.step(act)
        for b, env in enumerate(single):
            _, r, _, _, inf = env.step(dict(zip(env.possible_agents, act[b], strict=True)))
            got = [inf[a]["action_clipped"] for a in env.possible_agents]
            assert infos["action_clipped"][b].tolist() == got
            assert rew[b].tolist() == [r[a] for a in env.possible_agents]  # the same rewards
    assert infos["action_clipped"].sum() > 0
    with pytest.raises(ValueError, match="terminate_on_arrival"):
        arena_rl_v0.vector_env(num_envs=2, terminate_on_arrival=True)
