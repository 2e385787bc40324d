"""The learned nominal: features, the shared-policy env, the SB3 adapter, training, RLNominal."""

from __future__ import annotations

import json
import pickle

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
ss = pytest.importorskip("supersuit")

from cbf_marl.cli import main  # noqa: E402
from cbf_marl.montecarlo import run_trial  # noqa: E402
from cbf_marl.params import ArenaParams  # noqa: E402
from cbf_marl.policies.nominal import make_nominal  # noqa: E402
from cbf_marl.policies.rl import (  # noqa: E402
    RLNominal,
    load_policy,
    resolve_model_path,
    shipped_model_path,
)
from cbf_marl.rl.env import SharedPolicyEnv  # noqa: E402
from cbf_marl.rl.features import RLSpec, rl_features  # noqa: E402
from cbf_marl.rl.training import TrainConfig, make_vec_env  # noqa: E402
from cbf_marl.rl.vec_env import SuperSuitVecEnv  # noqa: E402
from cbf_marl.scenarios import Scenario, sample_trials  # noqa: E402


def _random_state(rng, n):
    p = rng.uniform(-8, 8, (n, 2))
    v = rng.normal(0, 2, (n, 2))
    g = rng.uniform(-8, 8, (n, 2))
    a = rng.normal(0, 3, (n, 2))
    return p, v, g, a


# ----- features --------------------------------------------------------------------------------
@pytest.mark.parametrize("n", [2, 5, 8])
def test_features_ignore_the_numbering_of_the_others(n):
    rng = np.random.default_rng(n)
    params = ArenaParams(n_agents=n)
    p, v, g, a = _random_state(rng, n)
    f = rl_features(p, v, g, a, params)
    for _ in range(5):
        perm = rng.permutation(n)
        fp = rl_features(p[perm], v[perm], g[perm], a[perm], params)
        # agent perm[k] is now row k: same features, whatever the others' order
        np.testing.assert_array_equal(fp, f[perm])
    # the others' goals are not observed
    g2 = g.copy()
    g2[1:] = rng.uniform(-8, 8, (n - 1, 2))
    np.testing.assert_array_equal(rl_features(p, v, g2, a, params)[0], f[0])


def test_features_pad_missing_neighbours_and_sort_by_distance():
    spec = RLSpec(k_neighbors=4)
    params = ArenaParams(n_agents=3)
    p = np.array([[0.0, 0.0], [6.0, 0.0], [0.0, 4.5]])
    f = rl_features(p, np.zeros((3, 2)), p, np.zeros((3, 2)), params, spec)
    assert f.shape == (3, spec.dim) and f.dtype == np.float32
    nb = f[0, 13:].reshape(4, 6)
    np.testing.assert_array_equal(nb[:, 0], [1, 1, 0, 0])  # two present, two padding
    np.testing.assert_allclose(nb[0, 1:3], [0.0, 0.45], rtol=1e-6)  # nearest first
    np.testing.assert_allclose(nb[1, 1:3], [0.6, 0.0], rtol=1e-6)
    np.testing.assert_allclose(nb[0, 5], (4.5 - 4.0) / 10, rtol=1e-5)  # gap to contact
    assert np.all(nb[2:, 1:5] == 0) and np.all(nb[2:, 5] > nb[1, 5])
    alone = rl_features(p[:1], np.zeros((1, 2)), p[:1], np.zeros((1, 2)), params, spec)
    assert alone.shape == (1, spec.dim) and np.all(alone[0, 13::6] == 0)


def test_features_are_bounded_for_wild_states():
    spec = RLSpec()
    p = np.array([[1e3, -1e3], [0.0, 0.0]])
    f = rl_features(p, p * 10, -p, p, ArenaParams(n_agents=2), spec)
    assert np.all(np.abs(f) <= spec.clip) and np.all(np.isfinite(f))


# ----- the env and the vector adapter ----------------------------------------------------------
def test_shared_policy_env_passes_pettingzoo_parallel_api_test():
    from pettingzoo.test import parallel_api_test

    parallel_api_test(SharedPolicyEnv(shield="pcca", n_agents=3, max_cycles=30), num_cycles=40)


class _OneAgent(gym.Env):
    """The shared-policy env with a single agent, as a gymnasium Env (for SB3's check_env)."""

    def __init__(self, shield):
        self.env = SharedPolicyEnv(shield=shield, n_agents=1, max_cycles=50)
        self.observation_space = self.env.observation_space("agent_0")
        self.action_space = self.env.action_space("agent_0")

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        obs, infos = self.env.reset(seed=seed, options=options)
        return obs["agent_0"], infos["agent_0"]

    def step(self, action):
        obs, rew, term, trunc, infos = self.env.step({"agent_0": action})
        return obs["agent_0"], rew["agent_0"], term["agent_0"], trunc["agent_0"], infos["agent_0"]


@pytest.mark.parametrize("shield", ["none", "centralized"])
def test_sb3_check_env_on_one_agent(shield):
    from stable_baselines3.common.env_checker import check_env

    check_env(_OneAgent(shield), warn=True)


def test_vec_env_matches_its_spaces_and_seeds():
    from stable_baselines3.common.vec_env import VecCheckNan

    cfg = TrainConfig(n_envs=2, n_agents=3, max_cycles=20)
    venv = VecCheckNan(make_vec_env(cfg), raise_exception=True)
    assert venv.num_envs == 6
    venv.seed(7)
    first = venv.reset()
    assert first.shape == (6, cfg.spec.dim) and first.dtype == np.float32
    rng = np.random.default_rng(0)
    for _ in range(25):
        obs, rew, dones, infos = venv.step(rng.uniform(-1, 1, (6, 2)).astype(np.float32))
        assert all(venv.observation_space.contains(o) for o in obs)
        assert rew.shape == (6,) and dones.shape == (6,) and len(infos) == 6
    # the two arenas differ (seeds 7 and 8); a fresh vec env seeded alike starts alike
    assert not np.array_equal(first[:3], first[3:])
    other = make_vec_env(cfg)
    other.seed(7)
    np.testing.assert_array_equal(other.reset(), first)


def test_time_limit_truncated_is_set_at_truncation_only():
    cfg = TrainConfig(n_envs=2, n_agents=2, max_cycles=5)
    venv = make_vec_env(cfg)
    venv.reset()
    zero = np.zeros((4, 2), np.float32)
    for k in range(5):
        obs, _, dones, infos = venv.step(zero)
        if k < 4:
            assert not dones.any()
            assert not any("TimeLimit.truncated" in i for i in infos)
    assert dones.all()
    for info in infos:
        assert info["TimeLimit.truncated"] is True
        assert info["terminal_observation"].shape == (cfg.spec.dim,)
        assert "episode" in info
    # the terminal observation is the last state's, obs already the next episode's
    assert not np.array_equal(infos[0]["terminal_observation"], obs[0])

    # all agents at their goals, at rest: terminated on the first step, not truncated
    at_goal = Scenario(starts=[[-5.0, 0.0], [5.0, 0.0]], goals=[[-5.0, 0.0], [5.0, 0.0]])
    env = SharedPolicyEnv(shield="centralized", n_agents=2, max_cycles=5, scenario=at_goal)
    vec = ss.concat_vec_envs_v1(ss.pettingzoo_env_to_vec_env_v1(env), 1, base_class="gymnasium")
    venv = SuperSuitVecEnv(vec, n_agents=2)
    venv.reset()
    _, _, dones, infos = venv.step(np.zeros((2, 2), np.float32))
    assert dones.all()
    assert [i["TimeLimit.truncated"] for i in infos] == [False, False]


def test_success_and_intervention_rewards():
    at_goal = Scenario(starts=[[-5.0, 0.0], [5.0, 0.0]], goals=[[-5.0, 0.0], [5.0, 0.0]])
    off = dict(reward_goal=0.0, reward_time=0.0, reward_distance=0.0)  # arena_rl_v0's terms
    kw = dict(n_agents=2, scenario=at_goal, reward_effort=0.0, **off)
    env = SharedPolicyEnv(shield="none", reward_success=3.0, **kw)
    env.reset(seed=0)
    _, rew, term, _, _ = env.step({a: np.zeros(2, np.float32) for a in env.agents})
    assert all(term.values()) and rew == {"agent_0": 3.0, "agent_1": 3.0}
    # two agents driven into each other: the shield brakes them, the nominal pays for it
    head_on = Scenario(
        starts=[[-2.2, 0.0], [2.2, 0.0]],
        goals=[[5.0, 0.0], [-5.0, 0.0]],
        velocities=[[3.0, 0.0], [-3.0, 0.0]],
    )
    kw = dict(
        n_agents=2,
        scenario=head_on,
        reward_progress=0.0,
        reward_effort=0.0,
        reward_collision=0.0,
        reward_intervention=-1.0,
        **off,
    )
    env = SharedPolicyEnv(shield="centralized", **kw)
    env.reset(seed=0)
    push = {"agent_0": np.array([1, 0], np.float32), "agent_1": np.array([-1, 0], np.float32)}
    _, rew, _, _, infos = env.step(push)
    du = (infos["agent_0"]["filter_u_safe"] - infos["agent_0"]["filter_u_nominal"]) / 5
    assert rew["agent_0"] < -0.1
    assert rew["agent_0"] == pytest.approx(-float(du @ du), rel=1e-6)


# ----- training and RLNominal ------------------------------------------------------------------
TINY = [
    "--timesteps",
    "1024",
    "--n-envs",
    "1",
    "--max-cycles",
    "40",
    "--eval-trials",
    "0",
    "--no-progress",
]


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    out = tmp_path_factory.mktemp("rl") / "run"
    rc = main(["train", "--shield", "centralized", "--seed", "3", "--out", str(out), *TINY])
    assert rc == 0
    return out


def test_train_writes_model_curve_and_config(tiny_model):
    out = tiny_model
    assert (out / "model.zip").stat().st_size > 1000
    assert (out / "training_curve.png").stat().st_size > 1000
    lines = (out / "training_curve.csv").read_text().splitlines()
    assert lines[0].startswith("timesteps,episodes,return_mean")
    assert len(lines) >= 2  # 40-step episodes end within every 640-step rollout
    cfg = json.loads((out / "train_config.json").read_text())
    assert cfg["shield"] == "centralized" and cfg["seed"] == 3 and cfg["algo"] == "ppo"
    assert cfg["timesteps_done"] >= 1024 and cfg["spec"]["accel_scale"] == 5.0
    assert cfg["command"].startswith("cbf-marl train --algo ppo --shield centralized")
    assert {"stable_baselines3", "torch", "supersuit"} <= set(cfg["versions"])
    assert set(cfg["rewards"]) >= {"reward_progress", "reward_collision", "reward_success"}


def test_training_is_reproducible(tiny_model, tmp_path):
    out = tmp_path / "again"
    assert main(["train", "--shield", "centralized", "--seed", "3", "--out", str(out), *TINY]) == 0
    a, _ = load_policy(tiny_model / "model.zip")
    b, _ = load_policy(out / "model.zip")
    for (ka, ta), (kb, tb) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert ka == kb
        assert np.array_equal(ta.numpy(), tb.numpy()), ka


def test_rl_nominal_is_the_deterministic_policy(tiny_model):
    params = ArenaParams()
    nom = make_nominal(f"rl:{tiny_model / 'model.zip'}", params)
    assert isinstance(nom, RLNominal)
    rng = np.random.default_rng(1)
    p, v, g, a = _random_state(rng, 5)
    nom.reset(g)
    u0 = nom(p, v, a)
    policy, spec = load_policy(tiny_model)
    act, _ = policy.predict(rl_features(p, v, g, a, params, spec), deterministic=True)
    np.testing.assert_allclose(u0, spec.accel_scale * act, rtol=1e-5, atol=1e-5)
    assert u0.shape == (5, 2) and np.all(np.abs(u0) <= spec.accel_scale)
    # pickles as its path (joblib workers reload it)
    clone = pickle.loads(pickle.dumps(nom))
    assert clone._policy is None
    clone.reset(g)
    np.testing.assert_array_equal(clone(p, v, a), u0)


def test_acceptance_run_trial_with_a_trained_directory(tiny_model):
    sc = sample_trials(1, seed=0)[0]
    for spec in (f"rl:{tiny_model / 'model.zip'}", f"rl:{tiny_model}"):
        res = run_trial("centralized", sc, nominal=spec, max_steps=60, record=False)
        assert res.steps == 60 and np.isfinite(res.h_min)


def test_shipped_model_loads_and_runs_a_trial():
    path = shipped_model_path()
    assert resolve_model_path("shipped") == path
    sc = sample_trials(1, seed=0)[0]
    res = run_trial("centralized", sc, nominal="rl:shipped", record=False)
    assert res.steps > 0 and res.h_min > -0.1
    res2 = run_trial("pcca", sc, nominal=f"rl:{path}", max_steps=100, record=False)
    assert res2.steps == 100


def test_missing_model_and_bad_arguments_are_clear_errors(tmp_path, capsys):
    with pytest.raises(FileNotFoundError, match="not found"):
        make_nominal(f"rl:{tmp_path / 'nope.zip'}")
    assert main(["train", "--timesteps", "0", "--out", str(tmp_path / "x")]) == 2
    assert "timesteps must be an integer >= 1" in capsys.readouterr().err
    assert main(["train", "--algo", "dqn", "--out", str(tmp_path / "x")]) == 2
    assert "unknown algo" in capsys.readouterr().err
