"""Residual policies, the cost penalty and PPO-Lagrangian (cbf-marl train --residual,
--cost-penalty, --lagrangian), the training cost in the curve, evaluation with any filter."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from cbf_marl.params import ArenaParams
from cbf_marl.policies.nominal import LQR, lqr_gain
from cbf_marl.rl.features import RLSpec, contact_gate, lqr_axis_gains, nominal_accel
from cbf_marl.rl.safe import LagrangeMultiplier


# ----- the multiplier (pure numpy) -------------------------------------------------------------
def test_multiplier_rises_above_the_limit_and_falls_below_it_projected_at_zero():
    m = LagrangeMultiplier(cost_limit=10.0, lr=0.1)
    assert m.update([30.0, 10.0]) == pytest.approx(1.0)  # mean 20: +0.1 * 10
    assert m.update([20.0]) == pytest.approx(2.0)
    assert m.update([5.0]) == pytest.approx(1.5)  # below the budget: falls
    assert m.update([]) == pytest.approx(1.5)  # no finished episode: unchanged
    assert m.update([0.0, 0.0]) == pytest.approx(0.5)
    assert m.update([0.0]) == 0.0  # projected onto lambda >= 0, never negative
    assert m.update([0.0]) == 0.0


@pytest.mark.parametrize(
    "kwargs, needle",
    [
        ({"cost_limit": -1.0}, "cost_limit"),
        ({"cost_limit": 1.0, "lr": 0.0}, "lr"),
        ({"cost_limit": float("nan")}, "cost_limit"),
    ],
)
def test_multiplier_rejects_bad_settings(kwargs, needle):
    with pytest.raises(ValueError, match=needle):
        LagrangeMultiplier(**kwargs)


# ----- the residual ----------------------------------------------------------------------------
def test_lqr_axis_gains_are_the_care_solution():
    for q in (0.2, 1.0, 5.0, 20.0):
        kp, kv = lqr_axis_gains(q)
        K = lqr_gain(q, 1.0)
        np.testing.assert_allclose(K, [[kp, 0, kv, 0], [0, kp, 0, kv]], atol=1e-9)


def test_residual_adds_to_the_lqr():
    rng = np.random.default_rng(0)
    p, v, g = rng.uniform(-8, 8, (5, 2)), rng.normal(0, 2, (5, 2)), rng.uniform(-8, 8, (5, 2))
    g[0] = p[0] + [0.1, 0.0]  # agent 0 inside the gate (0.3 m): residual scaled by 1/9
    a = rng.uniform(-1, 1, (5, 2))
    spec = RLSpec(accel_scale=3.0, residual_q=5.0, residual_gate=0.3)
    lqr = LQR(ArenaParams(lqr_q=5.0))
    lqr.reset(g)
    u_lqr = lqr(p, v)
    np.testing.assert_allclose(nominal_accel(np.zeros((5, 2)), p, v, g, spec), u_lqr)
    gate = np.ones((5, 1))
    gate[0] = (0.1 / 0.3) ** 2
    np.testing.assert_allclose(nominal_accel(a, p, v, g, spec), u_lqr + gate * 3.0 * a)
    # at the goal at rest the residual vanishes: the goal stays the LQR's resting point
    np.testing.assert_allclose(nominal_accel(a, g, 0 * v, g, spec), 0.0, atol=1e-12)
    # a plain policy is just the scaled action
    np.testing.assert_allclose(nominal_accel(2 * a, p, v, g, RLSpec()), 5.0 * np.clip(2 * a, -1, 1))


def test_residual_spec_round_trips_and_validates():
    spec = RLSpec(residual_q=2.0, residual_gate=0.5)
    assert RLSpec.from_dict(spec.to_dict()) == spec
    assert RLSpec.from_dict({"accel_scale": 5.0}).residual_q is None  # models without it
    with pytest.raises(ValueError, match="residual_q"):
        RLSpec(residual_q=-1.0)
    with pytest.raises(ValueError, match="residual_gate"):
        RLSpec(residual_q=1.0, residual_gate=0.0)


# ----- the env and training (need the rl extra) ------------------------------------------------
pytest.importorskip("stable_baselines3")
pytest.importorskip("supersuit")

from cbf_marl.cli import main  # noqa: E402
from cbf_marl.policies.rl import RLNominal, load_policy  # noqa: E402
from cbf_marl.rl.env import SharedPolicyEnv  # noqa: E402
from cbf_marl.rl.features import rl_features  # noqa: E402
from cbf_marl.rl.training import TrainConfig, make_env  # noqa: E402
from cbf_marl.scenarios import Scenario  # noqa: E402

#: two agents 0.2 m from contact closing at 6 m/s: unshielded, they overlap after one step
_OVERLAP = Scenario(
    starts=np.array([[-2.1, 0.0], [2.1, 0.0]]),
    goals=np.array([[6.0, 0.0], [-6.0, 0.0]]),
    velocities=np.array([[3.0, 0.0], [-3.0, 0.0]]),
)


def test_cost_penalty_subtracts_w_times_the_cost():
    acts = {"agent_0": np.zeros(2, np.float32), "agent_1": np.zeros(2, np.float32)}
    rewards = {}
    for w in (0.0, 3.0):
        env = SharedPolicyEnv(shield="none", n_agents=2, scenario=_OVERLAP, reward_cost=-w)
        env.reset(seed=0)
        _, rew, _, _, infos = env.step(acts)
        rewards[w] = rew
    for name in acts:
        assert infos[name]["cost"] >= 1.0  # in contact
        assert rewards[3.0][name] == pytest.approx(rewards[0.0][name] - 3.0 * infos[name]["cost"])


def test_intervention_penalty_is_normalised_by_a_fixed_scale_not_the_residual_scale():
    # the head-on pair: the shield brakes the nominal; the penalty is |du|^2 / 5^2 whatever the
    # residual's action scale (3 here), so the LQR part's clipping is not amplified by 25/9
    kw = dict(n_agents=2, scenario=_OVERLAP, reward_progress=0.0, reward_effort=0.0)
    kw.update(reward_collision=0.0, reward_intervention=-1.0)
    kw.update(reward_goal=0.0, reward_time=0.0, reward_distance=0.0)  # arena_rl_v0's terms
    acts = {"agent_0": np.array([1, 0], np.float32), "agent_1": np.array([-1, 0], np.float32)}
    spec = RLSpec(accel_scale=3.0, residual_q=5.0, residual_gate=0.3)
    env = SharedPolicyEnv(shield="centralized", spec=spec, **kw)
    env.reset(seed=0)
    _, rew, _, _, infos = env.step(acts)
    du = env.arena.a_prev[0] - infos["agent_0"]["filter_u_nominal"]  # shield and the env's clip
    assert float(du @ du) > 1.0  # they did act
    assert rew["agent_0"] == pytest.approx(-float(du @ du) / 25.0, rel=1e-6)


def test_a_shield_list_cycles_the_filters_over_episodes():
    env = SharedPolicyEnv(shield="pcca,centralized", n_agents=2, max_cycles=3)
    seen = []
    for seed in (0, None, None, 1, None):
        env.reset(seed=seed)
        seen.append(env.shield.filter.name)
        acts = {a: np.zeros(2, np.float32) for a in env.agents}
        _, _, _, _, infos = env.step(acts)
        assert env.arena.a_prev.shape == (2, 2)
    # seed 0 starts at the first, then alternates; seed 1 starts at the second
    assert seen == ["pcca", "centralized", "pcca", "centralized", "pcca"]
    assert TrainConfig(shield="pcca,centralized").shields_evaluated == ("pcca", "centralized")
    with pytest.raises(ValueError, match="unknown shield"):
        TrainConfig(shield="pcca,warp")


def test_train_config_rejects_inconsistent_safe_rl_settings():
    with pytest.raises(ValueError, match="cost_limit"):
        TrainConfig(lagrangian=True)
    with pytest.raises(ValueError, match="exclude"):
        TrainConfig(lagrangian=True, cost_limit=1.0, cost_penalty=1.0)
    with pytest.raises(ValueError, match="cost_penalty"):
        TrainConfig(cost_penalty=-1.0)
    with pytest.raises(ValueError, match="only used with lagrangian"):
        TrainConfig(cost_limit=1.0)
    with pytest.raises(ValueError, match="eval shield"):
        TrainConfig(eval_shields=("warp",))


def test_a_test_only_contact_gate_trains_without_it_and_ships_with_it():
    gated = RLSpec(residual_q=2.0, residual_contact=0.3, residual_contact_lqr=True)
    both = TrainConfig(spec=gated, shield="pcca")
    test_only = TrainConfig(spec=gated, shield="pcca", contact_gate_in_training=False)
    assert make_env(both).spec == gated
    assert make_env(test_only).spec == RLSpec(residual_q=2.0)  # the training env: no gate
    assert test_only.spec == gated  # what model.zip stores
    assert "--residual-contact 0.3 --residual-contact-lqr --residual-contact-test-only" in (
        test_only.command("runs/x")
    )
    assert "--residual-contact-test-only" not in both.command("runs/x")
    with pytest.raises(ValueError, match="needs a contact gate"):
        TrainConfig(spec=RLSpec(residual_q=2.0), contact_gate_in_training=False)
    assert main(["train", "--residual-contact-test-only", "--out", "runs/never"]) == 2


TINY = [
    "--timesteps",
    "2560",
    "--n-envs",
    "2",
    "--max-cycles",
    "40",
    "--no-progress",
    "--seed",
    "1",
]


def _curve(out):
    with (out / "training_curve.csv").open() as fh:
        return list(csv.DictReader(fh))


@pytest.mark.parametrize(
    "method",
    [
        ["--shield", "pcca,centralized", "--residual", "--residual-q", "5",
         "--residual-contact", "0.3", "--checkpoint-every", "1280"],
        ["--shield", "none", "--cost-penalty", "2"],
        ["--shield", "none", "--lagrangian", "--cost-limit", "0", "--lagrange-lr", "0.5"],
    ],
    ids=["residual", "cost_penalty", "lagrangian"],
)
def test_each_method_trains_end_to_end(method, tmp_path):
    out = tmp_path / "run"
    argv = ["train", *method, *TINY, "--eval-trials", "1", "--eval-shield", "none,centralized"]
    assert main([*argv, "--out", str(out)]) == 0
    cfg = json.loads((out / "train_config.json").read_text())
    rows = _curve(out)
    assert rows and {"cost_mean", "training_cost", "cost_weight"} <= set(rows[0])
    total = [float(r["training_cost"]) for r in rows]
    assert total == sorted(total) and cfg["training_cost"] >= total[-1]
    assert set(cfg["eval"]) == {"none", "centralized"}
    assert set(cfg["eval"]["none"]) == {"rl", "lqr"}
    assert "episode_cost_mean" in cfg["eval"]["none"]["rl"]
    for flag in method[2:]:
        if flag.startswith("--"):
            assert flag in cfg["command"]
    if "--lagrangian" in method:
        # cost limit 0: every costly rollout raises lambda, so the weight only decreases
        weights = [float(r["cost_weight"]) for r in rows]
        assert weights[0] <= 0.0 and weights == sorted(weights, reverse=True)
        assert cfg["lagrange_multiplier"] == pytest.approx(-weights[-1], abs=1.0) or (
            cfg["lagrange_multiplier"] >= -weights[-1]
        )
        if cfg["training_cost"] > 0:
            assert cfg["lagrange_multiplier"] > 0
    if "--cost-penalty" in method:
        assert all(float(r["cost_weight"]) == -2.0 for r in rows)
    if "--residual" in method:
        assert cfg["spec"]["residual_q"] == 5.0
        assert cfg["shield"] == "pcca,centralized"
        assert set(cfg["eval"]) == {"none", "centralized"}
        ckpts = sorted((out / "checkpoints").glob("model_*_steps.zip"))
        assert [c.name for c in ckpts] == ["model_1280_steps.zip", "model_2560_steps.zip"]
        u = RLNominal(ckpts[0], ArenaParams())
        u.reset(np.zeros((5, 2)))
        assert np.isfinite(u(np.ones((5, 2)), np.zeros((5, 2)))).all()
        nom = RLNominal(out / "model.zip", ArenaParams())
        rng = np.random.default_rng(2)
        p, v, g = rng.uniform(-8, 8, (5, 2)), rng.normal(0, 1, (5, 2)), rng.uniform(-8, 8, (5, 2))
        nom.reset(g)
        policy, spec = load_policy(out / "model.zip")
        act, _ = policy.predict(
            rl_features(p, v, g, np.zeros((5, 2)), ArenaParams(), spec), deterministic=True
        )
        lqr = LQR(ArenaParams(lqr_q=5.0))
        lqr.reset(g)
        assert spec.residual_contact == 0.3 and cfg["spec"]["residual_contact"] == 0.3
        p[1] = p[0] + [3.99, 0.0]  # agents 0 and 1 in contact (h = -0.08 < 0.3): gated
        act, _ = policy.predict(
            rl_features(p, v, g, np.zeros((5, 2)), ArenaParams(), spec), deterministic=True
        )
        residual = contact_gate(3.0 * np.clip(act, -1, 1), p, spec, ArenaParams())
        np.testing.assert_allclose(nom(p, v), lqr(p, v) + residual, rtol=1e-5, atol=1e-5)


def test_deploy_spec_trains_with_the_flags_and_ships_the_deployed_interface(tmp_path):
    base = RLSpec(residual_q=2.0, residual_gate=0.1, residual_park=1.0)
    cfg = TrainConfig(spec=base, shield="pcca", deploy={"residual_q": 7.0, "residual_park": 2.0})
    assert make_env(cfg).spec == base  # the training env: the flags' interface
    assert cfg.deployed_spec == RLSpec(residual_q=7.0, residual_gate=0.1, residual_park=2.0)
    assert "--deploy-spec residual_park=2 --deploy-spec residual_q=7" in cfg.command("runs/x")
    for bad, match in (
        ({"k_neighbors": 3}, "k_neighbors"),
        ({"residual_q": None}, "plain policy"),
        ({"warp": 1.0}, "unknown RLSpec fields"),
        ({"residual_park": -1.0}, "residual_park"),
    ):
        with pytest.raises(ValueError, match=match):
            TrainConfig(spec=RLSpec(residual_q=2.0), deploy=bad)
    out = tmp_path / "run"
    argv = ["train", "--shield", "pcca", "--residual", "--residual-q", "2", "--residual-gate",
            "0.1", "--residual-park", "1", "--deploy-spec", "residual_q=7",
            "--deploy-spec", "residual_park_speed=5", *TINY, "--eval-trials", "0",
            "--checkpoint-every", "1280", "--out", str(out)]
    assert main(argv) == 0
    rec = json.loads((out / "train_config.json").read_text())
    assert rec["spec"]["residual_q"] == 2.0 and rec["deploy"] == {
        "residual_q": 7.0, "residual_park_speed": 5.0
    }
    assert "--deploy-spec residual_park_speed=5 --deploy-spec residual_q=7" in rec["command"]
    for zip_path in (out / "model.zip", out / "checkpoints" / "model_1280_steps.zip"):
        _, spec = load_policy(zip_path)
        assert (spec.residual_q, spec.residual_park, spec.residual_park_speed) == (7.0, 1.0, 5.0)
    assert main([*argv[:-2], "--deploy-spec", "residual_q", "--out", str(out)]) == 2


def test_normalize_reward_scales_what_ppo_learns_from_and_logs_the_raw_returns(tmp_path):
    """--normalize-reward: the same first rollout (the curve logs raw returns) but a different
    update (PPO learns from rewards scaled by the running return std); recorded in the
    command, omitted from the config when off (older runs' configs stay resumable)."""
    runs = {}
    for flag in ([], ["--normalize-reward"]):
        out = tmp_path / ("norm" if flag else "raw")
        argv = ["train", "--shield", "none", "--cost-penalty", "5", *TINY, "--eval-trials", "0"]
        assert main([*argv, *flag, "--out", str(out)]) == 0
        runs[bool(flag)] = (json.loads((out / "train_config.json").read_text()), _curve(out),
                            load_policy(out / "model.zip")[0])
    (cfg0, rows0, pol0), (cfg1, rows1, pol1) = runs[False], runs[True]
    assert "--normalize-reward" in cfg1["command"] and cfg1["normalize_reward"] is True
    assert "--normalize-reward" not in cfg0["command"] and "normalize_reward" not in cfg0
    assert rows0[0]["return_mean"] == rows1[0]["return_mean"]  # raw, same first rollout
    w0 = np.concatenate([p.detach().numpy().ravel() for p in pol0.parameters()])
    w1 = np.concatenate([p.detach().numpy().ravel() for p in pol1.parameters()])
    assert not np.allclose(w0, w1)
    assert TrainConfig(normalize_reward=True).command("X").endswith("--normalize-reward --out X")
