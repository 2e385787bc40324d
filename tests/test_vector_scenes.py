"""Per-sub-env maps in the vector envs: ``arena_v0.vector_env(scenarios=...)`` and
``arena_rl_v0.vector_env(scenes=...)`` against their single envs, bit for bit, autoresets
included."""

from __future__ import annotations

import numpy as np
import pytest

from cbf_marl import arena_rl_v0, arena_v0
from cbf_marl.rl.features import RLSpec
from cbf_marl.scenes import named_scenario
from cbf_marl.shield import shielded_env

B = 3


def _stack(d: dict, names: list[str]) -> np.ndarray:
    return np.stack([np.asarray(d[a]) for a in names])


def _check_step(ve, s, b, out, res) -> None:  # noqa: ANN001
    """Sub-env b's step of the vector env (SAME_STEP autoreset) equals the single env's
    ``res``; when it finished, also the single env's next reset (no seed)."""
    obs, rew, term, trunc, infos = out
    names = s.possible_agents
    s_obs, s_rew, s_term, s_trunc, s_inf = res
    done = bool(term[b].any() or trunc[b].any())
    assert np.array_equal(_stack(s_rew, names), rew[b])
    assert np.array_equal(_stack(s_term, names), term[b])
    assert np.array_equal(_stack(s_trunc, names), trunc[b])
    step_infos = infos["final_info"] if done else infos
    for k in ve.info_keys:
        ref = np.array([s_inf[a][k] for a in names])
        assert np.array_equal(ref, step_infos[k][b]), (b, k)
    if done:
        assert infos["_final_obs"][b]
        assert np.array_equal(_stack(s_obs, names), infos["final_obs"][b])
        o, _ = s.reset()
        assert np.array_equal(_stack(o, names), obs[b])
    else:
        assert np.array_equal(_stack(s_obs, names), obs[b])


def _lockstep(ve, singles, seed: int, steps: int, high: float) -> int:  # noqa: ANN001
    obs, _ = ve.reset(seed=seed)
    for b, s in enumerate(singles):
        o, _ = s.reset(seed=seed + b)
        assert np.array_equal(_stack(o, s.possible_agents), obs[b])
    rng = np.random.default_rng(5)
    resets = 0
    for _ in range(steps):
        act = rng.uniform(-high, high, (B, ve.n, 2)).astype(np.float32)
        out = ve.step(act)
        for b, s in enumerate(singles):
            res = s.step({a: act[b, j] for j, a in enumerate(s.possible_agents)})
            _check_step(ve, s, b, out, res)
        resets += int(out[3][:, 0].sum() + out[2][:, 0].sum())
    return resets


def _maps(n: int = 8) -> list:
    return [
        named_scenario("obstacles", n, seed=1),
        named_scenario("doorway", n, seed=2),
        named_scenario("crossing", n, seed=3),
    ]


@pytest.mark.parametrize("shield", [None, "pcca", "centralized"])
def test_arena_sub_env_b_is_parallel_env_with_its_map_bit_for_bit(shield):
    maps = _maps()
    kw = {"max_cycles": 12, "observed_obstacles": 4}
    ve = arena_v0.vector_env(B, shield=shield, scenarios=maps, **kw)
    assert ve.obstacles.shape == (B, max(sc.n_obstacles for sc in maps), 3)
    assert ve.n_obstacles.tolist() == [sc.n_obstacles for sc in maps]
    for b, sc in enumerate(maps):  # the padded map: the scenario's rows, then zeros
        assert np.array_equal(ve.obstacles[b, : sc.n_obstacles], sc.obstacles)
        assert not ve.obstacles[b, sc.n_obstacles :].any()

    def single(sc):  # noqa: ANN001, ANN202
        if shield is None:
            return arena_v0.parallel_env(scenario=sc, **kw)
        return shielded_env(shield, scenario=sc, **kw)

    singles = [single(sc) for sc in maps]
    assert _lockstep(ve, singles, 3, 30, 10.0) >= B  # every sub-env autoreset at least once


def test_a_pinned_scenario_with_obstacles_is_measured_with_its_map():
    sc = named_scenario("obstacles", 8, seed=4)
    ve = arena_v0.vector_env(2, n_agents=8, observed_obstacles=2)
    ve.reset(seed=0, options={"scenario": sc})
    assert ve.n_obstacles.tolist() == [sc.n_obstacles] * 2
    s = arena_v0.parallel_env(n_agents=8, observed_obstacles=2)
    o, _ = s.reset(seed=0, options={"scenario": sc})
    out = ve.step(np.zeros((2, 8, 2)))
    res = s.step({a: np.zeros(2) for a in s.possible_agents})
    assert np.array_equal(_stack(res[0], s.possible_agents), out[0][0])
    assert np.array_equal(
        np.array([res[4][a]["cost"] for a in s.possible_agents]), out[4]["cost"][0]
    )


@pytest.mark.parametrize("shield", ["none", "pcca"])
def test_rl_scenes_sub_env_b_is_shared_policy_env_seeded_s_plus_b(shield):
    kw = {
        "n_agents": 8,
        "max_cycles": 10,
        "scenes": "doorway,obstacles,crossing",
        "spec": RLSpec(k_obstacles=4),
        "reward_cost": -2.0,
    }
    ve = arena_rl_v0.vector_env(B, shield=shield, **kw)
    singles = [arena_rl_v0.parallel_env(shield=shield, **kw) for _ in range(B)]
    assert ve.single_observation_space == singles[0].observation_space("agent_0")
    assert _lockstep(ve, singles, 4, 35, 1.2) >= 3 * B  # three episodes per sub-env
    # the sub-envs hold different maps, each from its own scene generator
    assert len(set(ve.n_obstacles.tolist())) > 1 or not ve._shared_map


def test_bad_per_env_maps_are_rejected():
    maps = _maps()
    with pytest.raises(ValueError, match="scenarios must be"):
        arena_v0.vector_env(2, scenarios=maps)
    with pytest.raises(ValueError, match="exclude"):
        arena_v0.vector_env(B, scenarios=maps, scenario=maps[0])
    with pytest.raises(ValueError, match="residual_base"):
        arena_rl_v0.vector_env(
            2, shield="pcca", spec=RLSpec(residual_q=0.2, residual_base="path")
        )
    with pytest.raises(ValueError, match="unknown scene"):
        arena_rl_v0.vector_env(2, shield="pcca", scenes="cave")


def test_training_on_scenes_through_the_vector_env_is_supersuits_bit_for_bit():
    sb3 = pytest.importorskip("stable_baselines3")
    from cbf_marl.rl.training import TrainConfig, make_vec_env

    params = {}
    for vec_env in ("arena", "supersuit"):
        cfg = TrainConfig(
            shield="pcca", n_envs=2, n_agents=8, max_cycles=10, vec_env=vec_env,
            scenes=("obstacles", "doorway", "crossing"), spec=RLSpec(k_obstacles=2),
        )
        venv = make_vec_env(cfg)
        model = sb3.PPO(
            "MlpPolicy", venv, n_steps=8, batch_size=64, n_epochs=1, seed=3, device="cpu"
        )
        model.learn(384)  # 3 rollouts, 2 episodes per arena: new maps at the autoresets
        params[vec_env] = [p.detach().numpy().copy() for p in model.policy.parameters()]
    assert all(np.array_equal(a, b) for a, b in zip(*params.values(), strict=True))
