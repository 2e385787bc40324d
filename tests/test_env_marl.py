"""The arena as a MARL env: finite action box, flat numeric infos, the safety cost, scaling."""

from __future__ import annotations

import numpy as np
import pytest

from cbf_marl import arena_v0
from cbf_marl.envs.arena import DEFAULT_MAX_ACCEL, ArenaEnv
from cbf_marl.envs.infos import ARENA_INFO_KEYS, RL_INFO_KEYS, SHIELD_INFO_KEYS
from cbf_marl.metrics import safety_violations
from cbf_marl.montecarlo import run_trial
from cbf_marl.params import ArenaParams, scaled_arena_radius
from cbf_marl.scenarios import Scenario, sample_trials
from cbf_marl.shield import shielded_env

pytestmark = pytest.mark.filterwarnings("ignore:.*space value is -?infinity:UserWarning")

# agents 0 and 1 approach head-on (4.3 m apart, closing at 4 m/s: contact, |xi| < 2 r0 = 4, from
# the second step); agent 2 leaves the arena edge |p| <= R0 - r0 = 9 at 2 m/s on the first step
CONTACT = Scenario(
    starts=[[-2.15, 0.0], [2.15, 0.0], [0.0, 8.95]],
    goals=[[-6.0, 0.0], [6.0, 0.0], [0.0, 8.95]],
    velocities=[[2.0, 0.0], [-2.0, 0.0], [0.0, 2.0]],
)


def _numeric(value: object) -> bool:
    if isinstance(value, (bool, int, float)):
        return True
    return isinstance(value, np.ndarray) and value.dtype.kind in "biuf"


def _check_flat(infos: dict) -> None:
    for info in infos.values():
        for key, value in info.items():
            assert _numeric(value), f"{key}={value!r} is not a number or a numeric array"


# ----- the safety cost ------------------------------------------------------------------------
def test_cost_counts_contacts_and_leaving_the_arena():
    """Scripted contacts: cost 1 per violated constraint, depth in metres, episode sum."""
    env = ArenaEnv(scenario=CONTACT)
    _, infos = env.reset()
    names = env.possible_agents
    assert [infos[a]["cost"] for a in names] == [0.0, 0.0, 0.0]
    expected_cost = [[0.0, 0.0, 1.0], [1.0, 1.0, 1.0], [1.0, 1.0, 1.0]]
    expected_depth = [[0.0, 0.0, 0.05], [0.1, 0.1, 0.15], [0.3, 0.3, 0.25]]
    total = np.zeros(3)
    for cost, depth in zip(expected_cost, expected_depth, strict=True):
        _, _, _, _, infos = env.step({a: np.zeros(2) for a in env.agents})
        assert [infos[a]["cost"] for a in names] == cost
        assert [infos[a]["cost_depth"] for a in names] == pytest.approx(depth)
        total += cost
        assert [infos[a]["episode_cost"] for a in names] == total.tolist()
    assert [infos[a]["n_contacts"] for a in names] == [1, 1, 0]
    assert [infos[a]["outside"] for a in names] == [False, False, True]
    assert infos["agent_0"]["collided"] and infos["agent_0"]["h"] < 0


def test_cost_zero_without_contact_and_counts_every_neighbour():
    env = ArenaEnv(n_agents=3)
    _, infos = env.reset(seed=0)
    assert all(i["cost"] == 0.0 and i["cost_depth"] == 0.0 for i in infos.values())
    p = np.array([[0.0, 0.0], [3.0, 0.0], [-3.0, 0.0], [0.0, 10.0]])
    v = safety_violations(p, ArenaParams(n_agents=4))
    assert v.n_contacts.tolist() == [2, 1, 1, 0]
    assert v.cost.tolist() == [2.0, 1.0, 1.0, 1.0]
    assert v.depth.tolist() == pytest.approx([2.0, 1.0, 1.0, 1.0])


def test_cost_is_the_same_with_and_without_the_shield():
    """Replaying the shield's applied accelerations on the plain env gives the same costs."""
    sc = sample_trials(1, seed=4)[0]
    shielded = shielded_env("pcca", n_agents=5, scenario=sc)
    plain = ArenaEnv(n_agents=5, scenario=sc)
    _, i_s = shielded.reset()
    _, i_p = plain.reset()
    rng = np.random.default_rng(0)
    for _ in range(60):
        nominal = {a: rng.uniform(-10, 10, 2) for a in shielded.agents}
        _, _, _, _, i_s = shielded.step(nominal)
        applied = dict(zip(plain.possible_agents, shielded.arena.a_prev, strict=True))
        _, _, _, _, i_p = plain.step(applied)
        for a in plain.possible_agents:
            for key in ("cost", "cost_depth", "episode_cost", "n_contacts", "outside"):
                assert i_s[a][key] == i_p[a][key], key
    assert set(i_s["agent_0"]) - set(i_p["agent_0"]) == set(SHIELD_INFO_KEYS)


# ----- flat numeric infos on every env ----------------------------------------------------------
def test_infos_are_flat_and_numeric_everywhere():
    par = arena_v0.parallel_env(n_agents=3)
    _, infos = par.reset(seed=0)
    _check_flat(infos)
    _, _, _, _, infos = par.step({a: np.ones(2) for a in par.agents})
    _check_flat(infos)
    assert set(infos["agent_0"]) == set(ARENA_INFO_KEYS)

    aec = arena_v0.env(n_agents=3)
    aec.reset(seed=0)
    for agent in aec.agent_iter(max_iter=9):
        _check_flat({agent: aec.infos[agent]})
        aec.step(None if aec.terminations[agent] or aec.truncations[agent] else np.ones(2))

    sh = shielded_env("centralized", n_agents=3)
    _, infos = sh.reset(seed=0)
    _check_flat(infos)
    assert infos["agent_0"]["filter_status"] == -1
    assert set(infos["agent_0"]) == set(ARENA_INFO_KEYS) | set(SHIELD_INFO_KEYS)
    _, _, _, _, infos = sh.step({a: np.ones(2) for a in sh.agents})
    _check_flat(infos)
    assert infos["agent_0"]["filter_status"] in (0, 1, 2, 3)


# ----- the action box --------------------------------------------------------------------------
def test_action_box_is_finite_and_random_episodes_stay_bounded():
    env = arena_v0.parallel_env(n_agents=5, render_mode="rgb_array")
    box = env.action_space("agent_0")
    assert box.high.tolist() == [DEFAULT_MAX_ACCEL] * 2 and box.low.tolist() == [-10.0, -10.0]
    env.reset(seed=0)
    for a in env.possible_agents:
        env.action_space(a).seed(0)
    while env.agents:
        env.step({a: env.action_space(a).sample() for a in env.agents})
    # |p(T)| <= |p(0)| + a_max sqrt(2) T^2 / 2 with the box; the old 1e6 box gave ~1e8
    T = env.time
    assert np.linalg.norm(env.p, axis=1).max() <= 9.0 + DEFAULT_MAX_ACCEL * np.sqrt(2) * T * T / 2
    assert np.linalg.norm(env.p, axis=1).max() < 1e4
    frame = env.render()
    assert frame.shape[2] == 3 and frame.dtype == np.uint8


def test_render_survives_agents_flung_far_away():
    env = ArenaEnv(n_agents=2, render_mode="rgb_array", max_accel=1e6, max_cycles=2000)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    while env.agents:
        env.step_accelerations(rng.uniform(-1e6, 1e6, (2, 2)), observe=False)
    assert np.abs(env.p).max() > 1e7  # far enough to overflow the font rasterizer before
    assert env.render().shape[2] == 3


def test_monte_carlo_does_not_use_the_env_action_bound():
    """Tables I/II: run_trial clips at ArenaParams.max_accel (1e6), not at the env's box."""
    assert ArenaParams().max_accel == 1e6 > DEFAULT_MAX_ACCEL
    r = run_trial("df", sample_trials(48, seed=0)[47])  # DF asks for 19.4 here (trials.csv)
    assert r.max_accel_used > DEFAULT_MAX_ACCEL and r.n_clipped == 0


# ----- scaling -----------------------------------------------------------------------------------
@pytest.mark.parametrize("n", [1, 5, 15, 50])
def test_parallel_env_n_agents_scales_the_arena(n):
    env = arena_v0.parallel_env(n_agents=n)
    assert env.params.arena_radius == pytest.approx(scaled_arena_radius(n))
    obs, infos = env.reset(seed=0)
    assert len(obs) == n and len(infos) == n
    env.step({a: np.zeros(2) for a in env.agents})


def test_arena_radius_argument():
    env = arena_v0.parallel_env(n_agents=15, arena_radius=20.0)
    assert env.params.arena_radius == 20.0
    assert arena_v0.parallel_env(arena_radius=13.0).params.arena_radius == 13.0
    with pytest.raises(ValueError, match=r"^arena_radius=11 is too small .* >= 12\.25"):
        arena_v0.parallel_env(n_agents=15, arena_radius=11.0)


# ----- the RL-ready variant -----------------------------------------------------------------------
def test_arena_rl_v0_pettingzoo_api_and_bounded_spaces():
    from pettingzoo.test import parallel_api_test

    from cbf_marl import arena_rl_v0

    parallel_api_test(arena_rl_v0.parallel_env(shield="pcca", n_agents=3), num_cycles=50)
    small, big = arena_rl_v0.parallel_env(n_agents=5), arena_rl_v0.parallel_env(n_agents=30)
    assert small.observation_space("agent_0") == big.observation_space("agent_0")
    assert np.isfinite(big.observation_space("agent_0").high).all()
    assert big.action_space("agent_0").high.tolist() == [1.0, 1.0]


@pytest.mark.parametrize("shield", ["none", "pcca"])
def test_arena_rl_v0_reset_infos_match_step_infos(shield):
    from cbf_marl import arena_rl_v0

    env = arena_rl_v0.parallel_env(shield=shield, n_agents=4)
    _, reset_infos = env.reset(seed=0)
    _, _, _, _, infos = env.step({a: np.ones(2, np.float32) for a in env.agents})
    assert set(reset_infos) == set(env.possible_agents)
    assert set(reset_infos["agent_0"]) == set(infos["agent_0"])
    assert set(infos["agent_0"]) == set(ARENA_INFO_KEYS) | set(SHIELD_INFO_KEYS) | set(RL_INFO_KEYS)
    _check_flat(reset_infos)
    _check_flat(infos)
    aec = arena_rl_v0.env(shield=shield, n_agents=4)
    aec.reset(seed=0)
    assert set(aec.infos["agent_0"]) == set(infos["agent_0"])
