"""The vector envs (arena_v0.vector_env, arena_rl_v0.vector_env) against the single envs."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

from cbf_marl import arena_rl_v0, arena_v0
from cbf_marl.envs.infos import ARENA_INFO_KEYS, SHIELD_INFO_KEYS
from cbf_marl.policies import POLICIES
from cbf_marl.rl import features
from cbf_marl.rl.features import RLSpec
from cbf_marl.scenes import named_scenario
from cbf_marl.shield import shielded_env

B = 3


def _single(shield, **kw):  # noqa: ANN001, ANN202
    return arena_v0.parallel_env(**kw) if shield is None else shielded_env(shield, **kw)


def _same_as_single(ve, single, b, obs, rew, term, trunc, infos, res) -> None:  # noqa: ANN001
    """Sub-env b of the vector env's step equals the single env's step result ``res``."""
    names = single.possible_agents
    s_obs, s_rew, s_term, s_trunc, s_inf = res
    assert np.array_equal(np.stack([s_obs[a] for a in names]), obs[b])
    assert obs.dtype == np.float32
    assert np.array_equal(np.array([s_rew[a] for a in names]), rew[b])
    assert np.array_equal(np.array([s_term[a] for a in names]), term[b])
    assert np.array_equal(np.array([s_trunc[a] for a in names]), trunc[b])
    assert set(s_inf[names[0]]) == set(ve.info_keys)
    for k in ve.info_keys:
        ref = np.array([s_inf[a][k] for a in names])
        assert np.array_equal(ref, infos[k][b]), (b, k, ref, infos[k][b])


def _run_lockstep(shield, steps: int, high: float, **kw) -> None:  # noqa: ANN001
    ve = arena_v0.vector_env(B, shield=shield, **kw)
    singles = [_single(shield, **kw) for _ in range(B)]
    obs, infos = ve.reset(seed=7)
    for b, s in enumerate(singles):
        o, i = s.reset(seed=7 + b)
        names = s.possible_agents
        assert np.array_equal(np.stack([o[a] for a in names]), obs[b])
        for k in ve.info_keys:
            assert np.array_equal(np.array([i[a][k] for a in names]), infos[k][b]), k
    rng = np.random.default_rng(1)
    for _ in range(steps):
        act = rng.uniform(-high, high, (B, ve.n, 2)).astype(np.float32)
        out = ve.step(act)
        for b, s in enumerate(singles):
            res = s.step({a: act[b, j] for j, a in enumerate(s.possible_agents)})
            _same_as_single(ve, s, b, *out, res)


@pytest.mark.parametrize("shield", [None, *POLICIES])
def test_sub_env_b_is_parallel_env_seeded_s_plus_b_bit_for_bit(shield):
    ve = arena_v0.vector_env(B, shield=shield)
    assert ve.shield is None or ve.shield.batched  # the lock-step batched filter ran
    _run_lockstep(shield, 12, 10.0)


def test_out_of_box_actions_are_clipped_and_counted_as_in_parallel_env():
    _run_lockstep("pcca", 6, 14.0)
    ve = arena_v0.vector_env(2)
    ve.reset(seed=0)
    act = np.zeros((2, ve.n, 2))
    act[1, 3] = [30.0, -0.5]
    infos = ve.step(act)[-1]
    assert infos["accel_clipped"].tolist() == [[0] * 5, [0, 0, 0, 1, 0]]
    assert np.array_equal(ve.a_prev[1, 3], [10.0, -0.5])


def test_unbatched_filters_fall_back_to_per_sub_env_filters_exactly():
    # a finite sensing radius has no lock-step batched filter: B per-sub-env filters
    ve = arena_v0.vector_env(B, shield="pcca", sensing_radius=8.0)
    assert not ve.shield.batched
    _run_lockstep("pcca", 8, 10.0, sensing_radius=8.0)
    # static obstacles (a fixed scene): every sub-env the same scenario, the filter per sub-env
    sc = named_scenario("obstacles")
    _run_lockstep("centralized", 5, 10.0, scenario=sc)


@pytest.mark.parametrize("shield", [None, "pcca_lpf"])
def test_autoreset_same_step_final_obs_and_infos(shield):
    kw = {"max_cycles": 4}
    ve = arena_v0.vector_env(B, shield=shield, **kw)
    assert ve.metadata["autoreset_mode"] is AutoresetMode.SAME_STEP
    singles = [_single(shield, **kw) for _ in range(B)]
    ve.reset(seed=0)
    for b, s in enumerate(singles):
        s.reset(seed=b)
    rng = np.random.default_rng(2)
    for t in range(11):  # three autoresets of every sub-env (max_cycles 4)
        act = rng.uniform(-10, 10, (B, ve.n, 2))
        obs, rew, term, trunc, infos = ve.step(act)
        assert ("final_obs" in infos) == ((t + 1) % 4 == 0)
        for b, s in enumerate(singles):
            res = s.step({a: act[b, j] for j, a in enumerate(s.possible_agents)})
            if trunc[b].all():
                # the final step in final_obs / final_info; the next episode's reset in obs
                assert infos["_final_obs"][b] and infos["_final_info"][b]
                fin = infos["final_info"]
                _same_as_single(ve, s, b, infos["final_obs"], rew, term, trunc, fin, res)
                assert fin["episode_cost"][b].tolist() == [
                    res[-1][a]["episode_cost"] for a in s.possible_agents
                ]
                # the single env reset without a seed: its generator continues, as the sub-env's
                o, i = s.reset()
                names = s.possible_agents
                assert np.array_equal(np.stack([o[a] for a in names]), obs[b])
                for k in ve.info_keys:
                    assert np.array_equal(np.array([i[a][k] for a in names]), infos[k][b]), k
            else:
                _same_as_single(ve, s, b, obs, rew, term, trunc, infos, res)


def test_autoreset_of_one_sub_env_leaves_the_others_running():
    ve = arena_v0.vector_env(2, shield="pcca", max_cycles=50)
    single = shielded_env("pcca", max_cycles=50)
    ve.reset(seed=0)
    single.reset(seed=1)
    ve.num_steps[0] = 49  # sub-env 0 truncates at the next step, sub-env 1 goes on
    out = ve.step(np.zeros((2, 5, 2)))
    assert out[3][:, 0].tolist() == [True, False] and out[4]["_final_obs"].tolist() == [1, 0]
    assert ve.num_steps.tolist() == [0, 1]
    res = single.step({a: np.zeros(2) for a in single.possible_agents})
    _same_as_single(ve, single, 1, *out, res)
    for _ in range(3):  # PCCA's w_hat of sub-env 1 was kept, of sub-env 0 reset
        out = ve.step(np.ones((2, 5, 2)))
        res = single.step({a: np.ones(2) for a in single.possible_agents})
        _same_as_single(ve, single, 1, *out, res)


def test_spaces_dtypes_and_infos_are_plain_arrays():
    ve = arena_v0.vector_env(4, shield="centralized")
    obs, infos = ve.reset(seed=0)
    assert obs.shape == (4, 5, ve.obs_dim) == ve.observation_space.shape
    assert ve.action_space.shape == (4, 5, 2) and ve.action_space.dtype == np.float32
    assert ve.single_action_space.shape == (2,)
    assert ve.single_observation_space == arena_v0.parallel_env().observation_space("agent_0")
    assert tuple(infos) == ARENA_INFO_KEYS + SHIELD_INFO_KEYS
    obs, rew, term, trunc, infos = ve.step(ve.action_space.sample())
    assert rew.shape == term.shape == trunc.shape == (4, 5)
    assert rew.dtype == np.float64 and term.dtype == trunc.dtype == np.bool_
    for k, x in infos.items():
        assert isinstance(x, np.ndarray) and x.dtype.kind in "fib", k
        assert x.shape[:2] == (4, 5), k
    assert infos["filter_u_safe"].shape == (4, 5, 2)
    assert infos["cost"].dtype == np.float64 and infos["filter_status"].dtype == np.int64


def test_bad_input_names_the_parameter():
    ve = arena_v0.vector_env(2)
    with pytest.raises(RuntimeError, match="reset"):
        ve.step(np.zeros((2, 5, 2)))
    ve.reset(seed=0)
    with pytest.raises(ValueError, match=r"actions must have shape \(2, 5, 2\)"):
        ve.step(np.zeros((5, 2)))
    bad = np.zeros((2, 5, 2))
    bad[1, 2, 0] = np.nan
    with pytest.raises(ValueError, match=r"actions are not finite .*\[\[1, 2\]\]"):
        ve.step(bad)
    with pytest.raises(ValueError, match="actions must be a numeric"):
        ve.step("left")
    with pytest.raises(ValueError, match="num_envs"):
        arena_v0.vector_env(0)
    with pytest.raises(ValueError, match="unknown policy"):
        arena_v0.vector_env(2, shield="nope")
    with pytest.raises(ValueError, match="render_mode"):
        arena_v0.vector_env(2, render_mode="rgb_array")
    with pytest.raises(ValueError, match="seed"):
        ve.reset(seed=1.5)


def test_same_seed_same_numbers_other_seed_other_numbers():
    def run(seed: int) -> np.ndarray:
        ve = arena_v0.vector_env(3, shield="pcca", max_cycles=5)
        obs = [ve.reset(seed=seed)[0]]
        rng = np.random.default_rng(0)
        for _ in range(12):
            obs.append(ve.step(rng.uniform(-10, 10, (3, 5, 2)))[0])
        return np.stack(obs)

    a, b = run(3), run(3)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, run(4))


# ----- arena_rl_v0.vector_env -------------------------------------------------------------------
#: the shipped model's training interface, with a contact gate that fires often (h < 50 m^2)
RL_SPEC = RLSpec(
    residual_q=2.0,
    residual_gate=0.1,
    residual_contact=50.0,
    residual_contact_lqr=True,
    residual_park=1.0,
)
RL_REWARDS = {
    "reward_collision": -2.0,
    "reward_success": 10.0,
    "reward_intervention": -0.1,
    "reward_proximity": -0.1,
    "reward_overlap": -20.0,
    "reward_time": -0.05,
}


@pytest.mark.parametrize(
    "shield, kw",
    [
        ("none", {}),
        ("pcca", {"spec": RL_SPEC, "max_accel": 1e6, **RL_REWARDS}),
        ("centralized", {"spec": dataclasses.replace(RL_SPEC, residual_contact_off=True)}),
    ],
)
def test_rl_sub_env_b_is_arena_rl_parallel_env_bit_for_bit(shield, kw, monkeypatch):
    calls = []
    monkeypatch.setattr(features, "project_cone", lambda r, n: calls.append(1) or r * 0.5)
    ve = arena_rl_v0.vector_env(B, shield=shield, max_cycles=30, **kw)
    singles = [arena_rl_v0.parallel_env(shield=shield, max_cycles=30, **kw) for _ in range(B)]
    assert ve.single_observation_space == singles[0].observation_space("agent_0")
    assert ve.action_space.shape == (B, 5, 2) and ve.action_space.high.max() == 1.0
    obs, infos = ve.reset(seed=11)
    for b, s in enumerate(singles):
        o, _ = s.reset(seed=11 + b)
        assert np.array_equal(np.stack([o[a] for a in s.possible_agents]), obs[b])
    rng = np.random.default_rng(3)
    for _ in range(25):
        act = rng.uniform(-1.1, 1.1, (B, 5, 2)).astype(np.float32)
        out = ve.step(act)
        for b, s in enumerate(singles):
            res = s.step({a: act[b, j] for j, a in enumerate(s.possible_agents)})
            _same_as_single(ve, s, b, *out, res)
    assert (not kw) or calls  # the contact gate's projection ran (in both envs)


def test_rl_vector_env_autoresets_and_rejects_bad_input():
    ve = arena_rl_v0.vector_env(2, shield="pcca", max_cycles=3)
    obs, _ = ve.reset(seed=0)
    assert obs.dtype == np.float32 and obs.shape == (2, 5, ve.spec.dim)
    for _ in range(3):
        obs, rew, term, trunc, infos = ve.step(np.zeros((2, 5, 2)))
    assert trunc.all() and infos["_final_obs"].all() and ve.num_steps.tolist() == [0, 0]
    assert infos["final_obs"].shape == obs.shape and not np.array_equal(infos["final_obs"], obs)
    with pytest.raises(ValueError, match="actions"):
        ve.step(np.full((2, 5, 2), np.nan))
    with pytest.raises(ValueError, match="comma list"):
        arena_rl_v0.vector_env(2, shield="pcca,centralized")


# ----- the SB3 face -----------------------------------------------------------------------------
def test_sb3_vec_env_slots_final_infos_and_a_tiny_ppo_learn():
    sb3 = pytest.importorskip("stable_baselines3")
    from cbf_marl.rl.vec_env import ArenaVecEnv

    venv = ArenaVecEnv(arena_rl_v0.vector_env(2, shield="pcca", max_cycles=4))
    assert venv.num_envs == 10 and venv.observation_space.shape == (37,)
    venv.seed(5)
    obs = venv.reset()
    single = arena_rl_v0.parallel_env(shield="pcca", max_cycles=4)
    o, _ = single.reset(seed=6)  # arena 1 <- seed 5 + 1: slots 5..9
    assert np.array_equal(obs[5:], np.stack([o[a] for a in single.possible_agents]))
    for _ in range(4):
        obs, rew, dones, infos = venv.step(np.zeros((10, 2), np.float32))
        o, r, _, _, inf = single.step({a: np.zeros(2) for a in single.possible_agents})
        assert rew.dtype == np.float32 and dones.shape == (10,)
        assert np.allclose(rew[5:], [r[a] for a in single.possible_agents], rtol=1e-6)
    assert dones.all()
    # the final step's infos and observation survive (not the next episode's reset)
    assert infos[7]["episode_cost"] == inf["agent_2"]["episode_cost"]
    assert infos[7]["h_min"] == inf["agent_2"]["h_min"] and infos[7]["TimeLimit.truncated"]
    assert np.array_equal(infos[7]["terminal_observation"], o["agent_2"])
    assert not np.array_equal(obs[7], o["agent_2"])
    venv.set_attr("reward_cost", -0.5)
    assert venv.get_attr("reward_cost") == [-0.5] * 10
    model = sb3.PPO("MlpPolicy", venv, n_steps=8, batch_size=40, n_epochs=1, seed=0, device="cpu")
    model.learn(80)
    assert model.num_timesteps == 80


def test_train_config_vec_env_choice():
    pytest.importorskip("stable_baselines3")
    from cbf_marl.rl.training import TrainConfig, make_vec_env
    from cbf_marl.rl.vec_env import ArenaVecEnv, SuperSuitVecEnv

    assert TrainConfig(shield="pcca").vec_env_used == "arena"
    assert TrainConfig(shield="pcca,centralized").vec_env_used == "supersuit"
    with pytest.raises(ValueError, match="comma list"):
        TrainConfig(shield="pcca,centralized", vec_env="arena")
    with pytest.raises(ValueError, match="vec_env must be"):
        TrainConfig(vec_env="gym")
    cfg = TrainConfig(shield="pcca", n_envs=2, vec_env="supersuit")
    assert "--vec-env supersuit" in cfg.command("out")
    assert "--vec-env" not in TrainConfig(shield="pcca").command("out")
    assert isinstance(make_vec_env(cfg, monitor=False), SuperSuitVecEnv)
    arena = make_vec_env(TrainConfig(shield="pcca", n_envs=2), monitor=False)
    assert isinstance(arena, ArenaVecEnv) and arena.num_envs == 10


def test_training_through_the_vector_env_is_supersuits_training_bit_for_bit():
    sb3 = pytest.importorskip("stable_baselines3")
    from cbf_marl.rl.training import TrainConfig, make_vec_env

    params = {}
    for vec_env in ("arena", "supersuit"):
        cfg = TrainConfig(shield="pcca", n_envs=2, max_cycles=12, spec=RL_SPEC, vec_env=vec_env)
        venv = make_vec_env(cfg)
        model = sb3.PPO(
            "MlpPolicy", venv, n_steps=16, batch_size=80, n_epochs=2, seed=3, device="cpu"
        )
        model.learn(480)  # 3 rollouts, episodes ended by max_cycles (bootstrapped) in each
        params[vec_env] = [p.detach().numpy().copy() for p in model.policy.parameters()]
    assert all(np.array_equal(a, b) for a, b in zip(*params.values(), strict=True))
