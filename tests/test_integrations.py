"""The real MARL clients on the plain and the shielded arena (the ``integrations`` extra).

Each library's tests skip when it is not installed (``pip install -e ".[rl,integrations]"``).
Small on purpose: 3 agents, short episodes, one tiny training iteration.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from pettingzoo.utils.conversions import parallel_to_aec

from cbf_marl import arena_rl_v0, arena_v0
from cbf_marl.shield import shielded_env

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning", "ignore::UserWarning")

N, STEPS = 3, 50
# the largest |return| of one agent over an episode: per step at most collision 10 + wall 1 +
# effort 0.001 |u|^2 <= 0.2 with the 10 m/s^2 box, plus progress <= the distance travelled
# (< 200 m in 2.5 s); the former 1e6 box gave returns of order 1e11
SANE_RETURN = STEPS * 11.2 + 200.0


def plain() -> object:
    return arena_v0.parallel_env(n_agents=N, max_cycles=STEPS)


def shielded() -> object:
    return shielded_env("pcca", n_agents=N, max_cycles=STEPS)


def rl_ready() -> object:
    return arena_rl_v0.parallel_env(shield="pcca", n_agents=N, max_cycles=STEPS)


MAKERS = {"plain": plain, "shielded": shielded, "rl": rl_ready}


# ----- TorchRL -----------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["plain", "aec", "shielded", "rl"])
def test_torchrl_wrapper_specs_and_rollout(kind):
    pytest.importorskip("torchrl")
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper
    from torchrl.envs.utils import check_env_specs

    base = arena_v0.env(n_agents=N, max_cycles=STEPS) if kind == "aec" else MAKERS[kind]()
    env = PettingZooWrapper(env=base, return_state=True, use_mask=kind == "aec")
    check_env_specs(env, seed=0)
    td = env.rollout(STEPS + 5, break_when_any_done=False)
    groups = list(env.group_map)
    for group in groups:
        info = td["next", group, "info"]
        assert {"cost", "episode_cost", "h_min"} <= set(info.keys())
        if kind in ("shielded", "rl"):
            assert {"filter_status", "filter_u_safe"} <= set(info.keys())
            assert info["filter_u_safe"].shape[-1] == 2
        assert info["cost"].min() >= 0 and bool(info["cost"].isfinite().all())
        reward = td["next", group, "reward"]
        assert bool(reward.isfinite().all()) and float(reward.abs().max()) < 100.0


# ----- RLlib --------------------------------------------------------------------------------------
def test_rllib_ppo_one_iteration_default_settings():
    """One PPO iteration (new API stack, default action normalization) per env: sane returns."""
    pytest.importorskip("ray.rllib")
    import ray
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.callbacks.callbacks import RLlibCallback
    from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv
    from ray.tune.registry import register_env

    class EpisodeCost(RLlibCallback):
        def on_episode_end(self, *, episode, metrics_logger, **kwargs):
            infos = episode.get_infos(-1)
            metrics_logger.log_value("episode_cost", sum(i["episode_cost"] for i in infos.values()))

    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False, ignore_reinit_error=True)
    try:
        for kind in ("plain", "shielded"):
            make = MAKERS[kind]
            register_env(f"arena_{kind}", lambda cfg, make=make: ParallelPettingZooEnv(make()))
            config = (
                PPOConfig()
                .environment(f"arena_{kind}")
                .env_runners(num_env_runners=0)
                .multi_agent(policies={"shared"}, policy_mapping_fn=lambda aid, *a, **k: "shared")
                .training(
                    train_batch_size_per_learner=2 * STEPS, minibatch_size=STEPS, num_epochs=1
                )
                .callbacks(EpisodeCost)
            )
            algo = config.build_algo()
            result = algo.train()["env_runners"]
            algo.stop()
            ret = float(result["episode_return_mean"])
            assert math.isfinite(ret) and abs(ret) < N * SANE_RETURN  # summed over agents
            assert result["num_episodes"] >= 1
            assert math.isfinite(float(result["episode_cost"])) and result["episode_cost"] >= 0
    finally:
        ray.shutdown()


# ----- Tianshou -----------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["plain", "shielded", "rl"])
def test_tianshou_pettingzoo_env_episodes(kind):
    pytest.importorskip("tianshou")
    from tianshou.algorithm.algorithm_base import RandomActionPolicy
    from tianshou.algorithm.multiagent.marl import MultiAgentPolicy
    from tianshou.data import Collector, VectorReplayBuffer
    from tianshou.env import DummyVectorEnv, PettingZooEnv

    def make() -> PettingZooEnv:
        return PettingZooEnv(parallel_to_aec(MAKERS[kind]()))

    env = make()
    policy = MultiAgentPolicy({a: RandomActionPolicy(env.action_space) for a in env.agents})
    buffer = VectorReplayBuffer(N * STEPS * 4, 1)
    collector = Collector(policy, DummyVectorEnv([make]), buffer)
    collector.reset()
    stats = collector.collect(n_episode=2)
    assert stats.n_collected_episodes == 2
    assert np.isfinite(stats.returns).all() and np.abs(stats.returns).max() < SANE_RETURN
    batch, _ = buffer.sample(0)
    assert batch.info["cost"].shape == (len(batch),) and (batch.info["cost"] >= 0).all()
    if kind != "plain":
        assert set(np.unique(batch.info["filter_status"])) <= {-1, 0, 1, 2, 3}


# ----- SB3 + SuperSuit -------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["plain", "shielded", "rl"])
def test_sb3_supersuit_ppo(kind):
    pytest.importorskip("stable_baselines3")
    ss = pytest.importorskip("supersuit")
    from stable_baselines3 import PPO

    vec = ss.pettingzoo_env_to_vec_env_v1(MAKERS[kind]())
    vec = ss.concat_vec_envs_v1(vec, 1, num_cpus=0, base_class="stable_baselines3")
    model = PPO("MlpPolicy", vec, n_steps=STEPS, batch_size=STEPS, n_epochs=1)
    model.learn(total_timesteps=N * STEPS)
    obs = vec.reset()
    actions, _ = model.predict(obs, deterministic=True)
    _, rewards, _, infos = vec.step(actions)
    assert np.isfinite(rewards).all() and all("cost" in i for i in infos)
    vec.close()
