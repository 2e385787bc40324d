"""Training on the benchmark scenes (issue 22 item 2): the map in the observation
(``RLSpec.k_obstacles``), a residual on the path nominal (``RLSpec.residual_base="path"``),
scenes drawn per episode (``SharedPolicyEnv(scenes=...)``, ``cbf-marl train --scene``)."""

from __future__ import annotations

import numpy as np
import pytest

from cbf_marl.params import scaled_params
from cbf_marl.policies.nominal import PathNominal, reset_nominal
from cbf_marl.rl.env import SharedPolicyEnv, parse_scenes
from cbf_marl.rl.features import RLSpec, nominal_accel, obstacle_features, rl_features
from cbf_marl.scenes import named_scenario

PATH_SPEC = RLSpec(residual_q=5.0, residual_base="path", k_obstacles=2)


def test_without_k_obstacles_the_features_ignore_the_map():
    rng = np.random.default_rng(3)
    p, v, g, a = (rng.normal(size=(5, 2)) for _ in range(4))
    prm = scaled_params(5)
    obst = np.array([[0.5, 0.5, 0.4]])
    plain = rl_features(p, v, g, a, prm)
    assert np.array_equal(plain, rl_features(p, v, g, a, prm, RLSpec(), obst))
    assert plain.shape == (5, RLSpec().dim) and RLSpec().dim == 13 + 6 * 4


def test_obstacle_features_offset_gap_and_padding():
    prm = scaled_params(2)
    spec = RLSpec(k_obstacles=2)
    p = np.array([[0.0, 0.0], [3.0, 0.0]])
    obst = np.array([[1.0, 0.0, 0.25]])
    f = obstacle_features(p, obst, prm, spec)
    assert f.shape == (2, 6)
    r0 = prm.agent_radius
    np.testing.assert_allclose(f[0, :3], np.array([1.0, 0.0, 1.0 - 0.25 - r0]) / 10.0)
    np.testing.assert_allclose(f[1, :3], np.array([-2.0, 0.0, 2.0 - 0.25 - r0]) / 10.0)
    np.testing.assert_allclose(f[:, 3:], [[0.0, 0.0, 2 * prm.arena_radius / 10.0]] * 2)
    full = rl_features(p, np.zeros((2, 2)), p, np.zeros((2, 2)), prm, spec, obst)
    assert full.shape == (2, spec.dim) and spec.dim == 13 + 24 + 6
    np.testing.assert_allclose(full[:, -6:], f.astype(np.float32))


def test_residual_on_a_given_base():
    rng = np.random.default_rng(0)
    p, v, g = (rng.normal(size=(4, 2)) * 3 for _ in range(3))
    act = rng.uniform(-1, 1, size=(4, 2))
    u_base = rng.normal(size=(4, 2))
    e2 = np.sum((g - p) ** 2, axis=1, keepdims=True)
    gate = np.minimum(e2 / PATH_SPEC.residual_gate**2, 1.0)
    out = nominal_accel(act, p, v, g, PATH_SPEC, None, u_base)
    np.testing.assert_allclose(out, u_base + gate * PATH_SPEC.accel_scale * act)
    with pytest.raises(ValueError, match="u_base"):
        nominal_accel(act, p, v, g, PATH_SPEC)


def test_spec_checks_the_new_fields():
    with pytest.raises(ValueError, match="residual_base must be one of lqr, path"):
        RLSpec(residual_q=1.0, residual_base="orca")
    with pytest.raises(ValueError, match="residual_base needs a residual"):
        RLSpec(residual_base="path")
    with pytest.raises(ValueError, match="k_obstacles must be an integer >= 0"):
        RLSpec(k_obstacles=-1)
    assert RLSpec.from_dict(PATH_SPEC.to_dict()) == PATH_SPEC


def test_scenes_are_drawn_in_turn_and_seeded():
    assert parse_scenes("doorway, crossing") == ("doorway", "crossing")
    with pytest.raises(ValueError, match="unknown scene 'door'"):
        parse_scenes("door")
    env = SharedPolicyEnv(shield="none", n_agents=8, scenes="doorway,obstacles,crossing")
    names, starts = [], []
    for k in range(3):
        env.reset(seed=3 if k == 0 else None)  # k = seed: scene 3 % 3 first
        names.append(env.arena.scenario.name)
        starts.append(env.arena.starts.copy())
    assert names == ["doorway", "obstacles", "crossing"]
    assert env.arena.scenario.n_obstacles == 0 and starts[0].shape == (8, 2)
    env.reset(seed=3)
    assert np.array_equal(env.arena.starts, starts[0])  # same seed, same layout
    with pytest.raises(ValueError, match="scenes and scenario exclude"):
        SharedPolicyEnv(n_agents=8, scenes="doorway", scenario=named_scenario("doorway"))


def test_zero_residual_is_the_path_nominal():
    env = SharedPolicyEnv(shield="none", n_agents=8, spec=PATH_SPEC, scenes="doorway")
    obs, _ = env.reset(seed=1)
    assert obs["agent_0"].shape == (PATH_SPEC.dim,)
    a = env.arena
    ref = PathNominal(a.params)
    reset_nominal(ref, a.goals, a.scenario.obstacles)
    assert a.scenario.n_obstacles > 0
    for _ in range(30):
        u = ref(a.p, a.v, a.a_prev)
        env.step({name: np.zeros(2, np.float32) for name in env.agents})
        np.testing.assert_allclose(a.a_prev, np.clip(u, -a.max_accel, a.max_accel))


def test_train_config_the_path_base_needs_the_supersuit_path():
    pytest.importorskip("stable_baselines3")
    from cbf_marl.rl.training import TrainConfig

    cfg = TrainConfig(n_agents=8, spec=PATH_SPEC, scenes=("doorway", "crossing"))
    assert cfg.vec_env_used == "supersuit"
    cmd = cfg.command("out")
    assert "--scene doorway,crossing" in cmd and "--base-nominal path" in cmd
    assert "--k-obstacles 2" in cmd
    with pytest.raises(ValueError, match="vec_env 'arena' has no path base"):
        TrainConfig(n_agents=8, spec=PATH_SPEC, scenes=("doorway",), vec_env="arena")
    # plain policies on scenes run on the array vector env (one map per arena)
    assert TrainConfig(n_agents=8, scenes=("doorway",)).vec_env_used == "arena"
    with pytest.raises(ValueError, match="unknown scene"):
        TrainConfig(n_agents=8, scenes=("nowhere",))


def test_train_on_scenes_with_the_path_base_and_deploy_it(tmp_path):
    """``cbf-marl train --scene ... --base-nominal path --k-obstacles K`` end to end: the model
    carries the interface, and as ``rl:`` nominal it observes the trial's map and adds its
    residual to the path nominal (handed the obstacles by ``reset_nominal``)."""
    pytest.importorskip("stable_baselines3")
    from cbf_marl.cli import main
    from cbf_marl.montecarlo import run_trial
    from cbf_marl.policies.nominal import make_nominal
    from cbf_marl.policies.rl import load_policy, predict_deterministic, read_spec

    out = tmp_path / "run"
    rc = main([
        "train", "--shield", "pcca", "--n-agents", "8", "--timesteps", "512", "--n-envs", "1",
        "--max-cycles", "20", "--eval-trials", "0", "--no-progress", "--residual",
        "--base-nominal", "path", "--scene", "doorway,crossing", "--k-obstacles", "2",
        "--out", str(out),
    ])
    assert rc == 0
    spec = read_spec(out / "model.zip")
    assert (spec.residual_base, spec.k_obstacles) == ("path", 2)
    sc = named_scenario("doorway", 8, seed=4)
    prm = scaled_params(8)
    nom = make_nominal(f"rl:{out}", prm)
    ref = PathNominal(prm)
    reset_nominal(nom, sc.goals, sc.obstacles)
    reset_nominal(ref, sc.goals, sc.obstacles)
    p, v, a = sc.starts, np.zeros((8, 2)), np.zeros((8, 2))
    policy, _ = load_policy(out)
    act = predict_deterministic(policy, rl_features(p, v, sc.goals, a, prm, spec, sc.obstacles))
    expect = nominal_accel(act, p, v, sc.goals, spec, prm, ref(p, v, a))
    np.testing.assert_allclose(nom(p, v, a), expect)
    res = run_trial("pcca", sc, nominal=f"rl:{out}", max_steps=40, record=False)
    assert res.steps == 40 and np.isfinite(res.h_min)
