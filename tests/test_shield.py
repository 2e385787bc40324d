"""The shield: filter diagnostics in infos, and the same trajectory as run_trial."""

from __future__ import annotations

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from cbf_marl.envs.infos import ARENA_INFO_KEYS, SHIELD_INFO_KEYS
from cbf_marl.montecarlo import run_trial
from cbf_marl.policies import POLICIES
from cbf_marl.policies.nominal import LQR
from cbf_marl.scenarios import sample_trials
from cbf_marl.scenes import named_scenario
from cbf_marl.shield import SafetyShield, shielded_env


def drive(env, scenario, steps):
    """Step a shielded env with LQR nominal actions; returns the positions visited."""
    obs, infos = env.reset(seed=0, options={"scenario": scenario})
    lqr = LQR(env.arena.params)
    lqr.reset(scenario.goals)
    ps = [env.arena.p.copy()]
    last_infos = infos
    for _ in range(steps):
        if not env.agents:
            break
        u0 = lqr(env.arena.p, env.arena.v, env.arena.a_prev)
        obs, rew, term, trunc, last_infos = env.step(
            dict(zip(env.possible_agents, u0, strict=True))
        )
        ps.append(env.arena.p.copy())
    return np.array(ps), last_infos


@pytest.mark.parametrize("policy", list(POLICIES))
def test_shield_matches_run_trial(policy):
    sc = sample_trials(1, seed=3)[0]
    env = shielded_env(policy, n_agents=sc.n_agents)
    ps, infos = drive(env, sc, 150)
    r = run_trial(policy, sc, max_steps=150)
    n = min(len(ps), len(r.p))
    np.testing.assert_allclose(ps[:n], r.p[:n], rtol=0, atol=1e-12)
    assert set(infos["agent_0"]) == set(ARENA_INFO_KEYS) | set(SHIELD_INFO_KEYS)


def test_shield_reports_infeasibility_fig5():
    sc = named_scenario("fig5")
    env = shielded_env("dr", n_agents=3)
    ps, infos = drive(env, sc, 200)
    assert infos["agent_0"]["filter_n_infeasible"] > 0
    assert infos["agent_1"]["filter_n_infeasible"] == 0


def test_random_nominal_under_centralized_shield_is_safe():
    """The shield works whatever the nominal: random accelerations, h stays >= -0.05."""
    env = shielded_env("centralized", n_agents=5)
    rng = np.random.default_rng(0)
    for seed in range(2):
        env.reset(seed=seed)
        for _ in range(300):
            acts = {a: rng.uniform(-10, 10, 2) for a in env.agents}
            env.step(acts)
        assert env.arena.h_min >= -0.05


def test_shield_rejects_bad_nominal():
    env = shielded_env("pcca", n_agents=2)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="not finite"):
        env.step({"agent_0": np.array([np.nan, 0.0]), "agent_1": np.zeros(2)})
    with pytest.raises(ValueError, match="unknown agents"):
        env.step({"agent_0": np.zeros(2), "agent_7": np.zeros(2)})
    with pytest.raises(ValueError, match="unknown policy"):
        shielded_env("nope")
    with pytest.raises(ValueError, match="arena env"):
        SafetyShield(object(), "df")  # type: ignore[arg-type]


def test_shielded_env_passes_parallel_api_test():
    parallel_api_test(shielded_env("pcca", n_agents=3, max_cycles=60), num_cycles=60)
