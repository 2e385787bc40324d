"""The shipped learned nominal (``rl:shipped``) on fixed trials: success, speed, safety.

Paper-scale (full 100 s horizon, two filters, the model and three LQR gains):
``python -m pytest -m slow``. The shipped model is a residual PPO trained on LQR(q = 2) and
deployed on LQR(q = 7) with the contact and park gates (docs/rl.md, "The shipped model"); on
``sample_trials(10, seed=1)`` (not used in training, but seed 1 was evaluated while the
deployed interface was chosen, so it is not a clean seed; docs/rl.md, "Seeds") it measured
10/10 converged, 5.23 s / 5.25 s mean under Centralized / PCCA, h_min +0.062 / +0.002 and
episode cost 0; the
paper's LQR (q = 0.2) 11.51 s / 11.46 s, h_min -0.010 / +0.015; the front's fastest gain
LQR(q = 20) 6.84 s / 6.78 s, h_min -0.063 / -0.907.
"""

from __future__ import annotations

from dataclasses import replace

import pytest

pytest.importorskip("stable_baselines3")

from cbf_marl.params import ArenaParams  # noqa: E402
from cbf_marl.policies.rl import read_spec, shipped_model_path  # noqa: E402
from cbf_marl.rl.evaluation import evaluate_nominal  # noqa: E402
from cbf_marl.scenarios import sample_trials  # noqa: E402


def test_shipped_model_carries_its_deployed_interface():
    spec = read_spec(shipped_model_path())
    assert spec.residual_q == 7.0  # trained on q = 2, deployed on q = 7 (--deploy-spec)
    assert spec.residual_contact == 0.3 and spec.residual_contact_lqr
    assert spec.residual_contact_off
    assert (spec.residual_park, spec.residual_park_speed) == (2.0, 5.0)


@pytest.mark.slow
@pytest.mark.parametrize("shield", ["centralized", "pcca"])
def test_shipped_model_is_faster_than_every_gain_and_safer_than_the_fastest(shield):
    params = ArenaParams()
    trials = sample_trials(10, 1, params)
    rl = evaluate_nominal("rl:shipped", shield, trials, params)
    paper = evaluate_nominal("lqr", shield, trials, params)  # q = 0.2, the front's safest gain
    fastest = evaluate_nominal("lqr", shield, trials, replace(params, lqr_q=20.0))
    assert rl["success_rate"] == 1.0  # 100/100 on every evaluation seed of 100 trials
    assert rl["converge_time_mean"] < paper["converge_time_mean"] - 3.0
    assert rl["converge_time_mean"] < fastest["converge_time_mean"] - 1.0
    assert rl["h_min"] > fastest["h_min"]
    assert rl["h_min"] > -0.05  # no overlap deeper than a graze
    assert rl["episode_cost_mean"] <= paper["episode_cost_mean"]


#: trial 0 of ``scene_trials(scene, 2, 2030, n_agents=8)`` per scene (seed 2030: never used in
#: training or tuning). Measured (python: ``run_trial(policy, trial, nominal="rl:shipped")``):
#: crossing converges in 9.6 s / 9.2 s behind Centralized / PCCA; in the doorway the model, a
#: residual on the LQR that sees no map, gridlocks (5/8 and 0/8 agents home after 100 s) and
#: among obstacles 4/8 home behind Centralized, 8/8 behind PCCA (issue 22: not live there);
#: h_min -0.044 / -0.077 (doorway), h_obs_min >= -0.019 on both.
SCENE_TRIAL_SEED = 2030


@pytest.mark.slow
@pytest.mark.parametrize("shield", ["centralized", "pcca"])
@pytest.mark.parametrize("scene", ["doorway", "obstacles", "crossing"])
def test_shipped_model_on_scene_trials_is_kept_safe_by_the_filter(scene, shield):
    from cbf_marl.montecarlo import run_trial
    from cbf_marl.scenes import scene_trials

    trial = scene_trials(scene, 2, SCENE_TRIAL_SEED, n_agents=8)[0]
    r = run_trial(shield, trial, nominal="rl:shipped")
    assert r.h_min > -0.1  # a graze at most (PCCA's one-sample delay: about -0.08)
    assert r.h_obs_min > -0.05
    assert r.n_infeasible_steps == 0
    if scene == "crossing":  # free space: the learned nominal is live
        assert r.converge_time is not None and r.converge_time < 15.0
