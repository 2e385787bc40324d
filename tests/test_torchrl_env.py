"""The native batched TorchRL env and the BenchMARL task (the ``integrations`` extra).

Skipped when TorchRL (or BenchMARL) is not installed; CI installs both. Small on purpose:
3 arenas of 3 agents, short episodes, a BenchMARL experiment of two tiny batches.
"""

from __future__ import annotations

import numpy as np
import pytest

from cbf_marl import arena_rl_v0

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning", "ignore::UserWarning")
torch = pytest.importorskip("torch")
pytest.importorskip("torchrl")

from cbf_marl.integrations.torchrl_env import (  # noqa: E402
    GROUP,
    ArenaTorchRLEnv,
    Curve,
    Evaluation,
    episode_metrics,
    first_episode_metrics,
)

B, N, T = 3, 3, 12


def make(shield: str | None = None, **kw) -> ArenaTorchRLEnv:
    return ArenaTorchRLEnv(num_envs=B, shield=shield, n_agents=N, max_cycles=T, **kw)


@pytest.mark.parametrize("shield", [None, "pcca"])
def test_check_env_specs_and_layout(shield):
    from torchrl.envs.utils import check_env_specs

    env = make(shield)
    check_env_specs(env, seed=0)
    assert env.batch_size == torch.Size([B]) and env.group_map == {
        GROUP: [f"agent_{i}" for i in range(N)]
    }
    assert env.full_action_spec[GROUP, "action"].shape == (B, N, 2)
    assert env.full_reward_spec[GROUP, "reward"].shape == (B, N, 1)
    assert env.full_done_spec["done"].shape == (B, 1)
    info = env.full_observation_spec[GROUP, "info"]
    assert {"cost", "episode_cost", "converged", "h_min"} <= set(info.keys())


@pytest.mark.parametrize("shield", [None, "pcca"])
def test_rollout_matches_the_parallel_env_per_arena(shield):
    """Arena b after set_seed(s) is parallel_env reset with seed s + b, step for step, the
    episode's last step included (its observation and infos, not the next episode's)."""
    env = make(shield)
    env.set_seed(7)
    td = env.reset()
    actions = torch.rand(T, B, N, 2) * 2 - 1
    obs, out = [td[GROUP, "observation"].clone()], []
    for a in actions:
        td[GROUP, "action"] = a
        td = env.step(td)
        out.append(td["next"].clone())
        td = td["next"]
        obs.append(td[GROUP, "observation"].clone())
        if td["done"].any():
            break
    assert len(out) == T and bool(out[-1]["truncated"].all()) and not out[-2]["done"].any()
    for b in range(B):
        ref = arena_rl_v0.parallel_env(shield=shield or "none", n_agents=N, max_cycles=T)
        o, _ = ref.reset(seed=7 + b)
        names = ref.possible_agents
        np.testing.assert_array_equal(np.stack([o[n] for n in names]), obs[0][b].numpy())
        for k, a in enumerate(actions):
            o, r, _, tr, i = ref.step({n: a[b, j].numpy() for j, n in enumerate(names)})
            np.testing.assert_allclose(np.stack([o[n] for n in names]), obs[k + 1][b].numpy())
            got = out[k][b]
            np.testing.assert_allclose([r[n] for n in names], got[GROUP, "reward"][:, 0], 1e-6)
            for key in ("cost", "episode_cost", "h_min", "converged", "min_distance"):
                want = np.array([i[n][key] for n in names], dtype=np.float64)
                np.testing.assert_allclose(want, got[GROUP, "info", key].double(), 1e-6, 1e-6)
            assert bool(got["truncated"]) == all(tr.values())


def test_episodes_end_reset_and_report_their_metrics():
    """Truncation at max_cycles ends every arena; TorchRL resets them; metrics see the ends."""
    from torchrl.envs import RewardSum, TransformedEnv

    env = TransformedEnv(make("pcca"), RewardSum(reset_keys=["_reset"]))
    td = env.rollout(2 * T + 3, break_when_any_done=False)
    done = td["next", "done"].squeeze(-1)
    assert done.shape == (B, 2 * T + 3)
    assert done[:, T - 1].all() and done[:, 2 * T - 1].all() and int(done.sum()) == 2 * B
    assert not td["next", "terminated"].any()  # the horizon truncates, nobody is home in 12 steps
    # the step after an end starts a fresh episode: the episode cost restarts from zero
    restart = td["next", GROUP, "info", "episode_cost"][:, T]
    assert bool((restart <= td["next", GROUP, "info", "cost"][:, T] + 1e-9).all())
    m = episode_metrics(td)
    assert m["episodes"] == 2 * B and 0.0 <= m["success"] <= 1.0 and m["cost"] >= 0.0
    ret = td["next", GROUP, "episode_reward"][:, T - 1]
    expected = td["next", GROUP, "reward"][:, :T].sum(1)
    torch.testing.assert_close(ret, expected)
    assert np.isfinite(m["return"])


def test_first_episode_metrics_count_each_arenas_first_episode_once():
    """Over a rollout of two episodes and a bit, the first episode's numbers only: the same as
    episode_metrics of the first T steps, the return summed up to each arena's first end."""
    from torchrl.envs import RewardSum, TransformedEnv

    env = TransformedEnv(make("pcca", seed=3), RewardSum(reset_keys=["_reset"]))
    td = env.rollout(2 * T + 3, break_when_any_done=False)
    m, ref = first_episode_metrics(td), episode_metrics(td[:, :T])
    assert m["episodes"] == ref["episodes"] == B
    for key in ("success", "cost", "h_min", "return"):
        assert m[key] == pytest.approx(ref[key], rel=1e-6, abs=1e-6), key
    # an arena whose first episode has not ended yet is left out; none ended: NaN
    short = first_episode_metrics(td[:, : T - 1])
    assert short["episodes"] == 0 and np.isnan(short["success"]) and np.isnan(short["return"])
    with pytest.raises(ValueError, match="batch dims"):
        first_episode_metrics(td[:, 0])


def _zero_policy(td):
    td[GROUP, "action"] = torch.zeros(*td.batch_size, N, 2)
    return td


def _push_policy(td):  # full throttle to the upper right: walls and contacts, a nonzero cost
    td[GROUP, "action"] = torch.ones(*td.batch_size, N, 2)
    return td


def test_evaluation_replays_the_same_arenas_deterministically():
    """Evaluation runs the parallel_env arenas of seeds seed, ..., seed + B - 1 (the same
    success, cost, h_min and return as parallel_env), the same numbers on every call, and a
    stochastic actor plays its mode (two calls agree; sampled actions would not)."""
    from tensordict.nn import NormalParamExtractor, TensorDictModule
    from torchrl.modules import ProbabilisticActor, TanhNormal

    ev = Evaluation(B, None, seed=5, max_cycles=T, n_agents=N)
    m = ev(_push_policy)
    assert m["episodes"] == B and m == ev(_push_policy) and m["cost"] > 0
    want: dict[str, list[float]] = {"success": [], "cost": [], "h_min": [], "return": []}
    for b in range(B):
        ref = arena_rl_v0.parallel_env(n_agents=N, max_cycles=T)
        ref.reset(seed=5 + b)
        names, ret = ref.possible_agents, 0.0
        for _ in range(T):
            _, r, _, _, infos = ref.step({a: np.ones(2, np.float32) for a in names})
            ret += float(np.mean([r[a] for a in names]))
        want["success"].append(float(np.mean([infos[a]["converged"] for a in names])))
        want["cost"].append(sum(infos[a]["episode_cost"] for a in names))
        want["h_min"].append(min(infos[a]["h_min"] for a in names))
        want["return"].append(ret)
    for key, vals in want.items():
        assert m[key] == pytest.approx(float(np.mean(vals)), rel=1e-5, abs=1e-5), key
    assert Evaluation(B, None, seed=6, max_cycles=T, n_agents=N)(_push_policy) != m

    torch.manual_seed(0)
    obs_dim = ev.env.full_observation_spec[GROUP, "observation"].shape[-1]
    mlp = torch.nn.Sequential(torch.nn.Linear(obs_dim, 4), NormalParamExtractor())
    net = TensorDictModule(mlp, [(GROUP, "observation")], [(GROUP, "loc"), (GROUP, "scale")])
    actor = ProbabilisticActor(net, [(GROUP, "loc"), (GROUP, "scale")], [(GROUP, "action")],
                               distribution_class=TanhNormal)  # fmt: skip
    assert ev(actor) == ev(actor)
    with pytest.raises(ValueError, match="seed"):
        Evaluation(B, seed=-1)


def test_curve_logs_one_point_per_batch_with_evaluations_every_k(tmp_path, capsys):
    import json

    from torchrl.envs import RewardSum, TransformedEnv

    env = TransformedEnv(make(seed=1), RewardSum(reset_keys=["_reset"]))
    log = tmp_path / "curve.jsonl"
    ev = Evaluation(2, seed=9, max_cycles=T, n_agents=N)
    curve = Curve(ev, str(log), eval_every=2, algorithm="x")
    for _ in range(3):
        curve.collected(env.rollout(T, _zero_policy, break_when_any_done=False))
        curve.trained(_zero_policy)
    rows = [json.loads(line) for line in log.read_text().splitlines()]
    assert [r["frames"] for r in rows] == [B * T, 2 * B * T, 3 * B * T]
    assert ["eval_success" in r for r in rows] == [False, True, False]
    assert all(r["algorithm"] == "x" and r["episodes"] == B for r in rows)
    assert rows[1]["eval_episodes"] == 2 and "deterministic" in capsys.readouterr().out
    with pytest.raises(ValueError, match="eval_every"):
        Curve(eval_every=0)


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="num_envs"):
        ArenaTorchRLEnv(num_envs=0)
    with pytest.raises(ValueError, match="env="):
        ArenaTorchRLEnv(env=object(), shield="pcca")


def test_benchmarl_mappo_tiny_experiment_runs_to_completion(tmp_path):
    pytest.importorskip("benchmarl")
    from benchmarl.algorithms import MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models.mlp import MlpConfig

    from cbf_marl.integrations.benchmarl_task import ArenaTask

    task = ArenaTask.ARENA_RL_PCCA.get_task()
    assert task.config["shield"] == "pcca"
    assert ArenaTask.ARENA_RL.get_task().config["shield"] is None
    task.config.update(max_steps=T, n_agents=N)
    cfg = ExperimentConfig.get_from_yaml()
    cfg.max_n_frames, cfg.on_policy_collected_frames_per_batch = 4 * B * T, 2 * B * T
    cfg.on_policy_n_envs_per_worker, cfg.on_policy_minibatch_size = B, B * T
    cfg.on_policy_n_minibatch_iters = 2
    cfg.evaluation, cfg.evaluation_episodes, cfg.evaluation_interval = True, 2, 2 * B * T
    cfg.loggers, cfg.create_json, cfg.checkpoint_at_end = [], True, False
    cfg.save_folder = str(tmp_path)
    cfg.sampling_device = cfg.train_device = "cpu"
    exp = Experiment(task, MappoConfig.get_from_yaml(), MlpConfig.get_from_yaml(), seed=0,
                     config=cfg, critic_model_config=MlpConfig.get_from_yaml())  # fmt: skip
    exp.run()
    assert exp.total_frames == 4 * B * T and exp.n_iters_performed == 2
    assert np.isfinite(exp.mean_return)
    with pytest.raises(ValueError, match="unknown arena task config"):
        ArenaTask.ARENA_RL.get_task({"max_step": 5}).get_env_fun(B, True, 0, "cpu")
