"""The shipped learned nominal (``rl:shipped``) on fixed unseen trials: success, speed, safety.

Paper-scale (full 100 s horizon, two filters, the model and two LQR gains):
``python -m pytest -m slow``. The shipped model is the residual PPO on LQR(q = 2) deployed with
the whole-nominal contact gate (docs/rl.md, "The shipped model"); on ``sample_trials(10,
seed=1)`` (not used in training or tuning) it measured 10/10 converged, 6.35 s / 6.50 s mean
under Centralized / PCCA, h_min +0.050 / +0.189 and episode cost 0; the paper's LQR (q = 0.2)
11.51 s / 11.46 s, h_min -0.010 / +0.015; LQR(q = 2) 7.36 s / 7.62 s, h_min -0.019 / -0.183.
"""

from __future__ import annotations

from dataclasses import replace

import pytest

pytest.importorskip("stable_baselines3")

from cbf_marl.params import ArenaParams  # noqa: E402
from cbf_marl.policies.rl import read_spec, shipped_model_path  # noqa: E402
from cbf_marl.rl.evaluation import evaluate_nominal  # noqa: E402
from cbf_marl.scenarios import sample_trials  # noqa: E402


def test_shipped_model_carries_its_contact_gate():
    spec = read_spec(shipped_model_path())
    assert spec.residual_q == 2.0
    assert spec.residual_contact == 0.3 and spec.residual_contact_lqr


@pytest.mark.slow
@pytest.mark.parametrize("shield", ["centralized", "pcca"])
def test_shipped_model_is_faster_than_its_lqr_and_safer_than_the_papers(shield):
    params = ArenaParams()
    trials = sample_trials(10, 1, params)
    rl = evaluate_nominal("rl:shipped", shield, trials, params)
    paper = evaluate_nominal("lqr", shield, trials, params)  # q = 0.2, the front's safest gain
    base = evaluate_nominal("lqr", shield, trials, replace(params, lqr_q=2.0))  # its base LQR
    assert rl["success_rate"] == 1.0  # 100/100 on every unseen seed of 100 trials
    assert rl["converge_time_mean"] < paper["converge_time_mean"] - 3.0
    assert rl["converge_time_mean"] < base["converge_time_mean"] - 0.7
    assert rl["h_min"] >= paper["h_min"]  # safer than the slowest, safest gain
    assert rl["h_min"] > base["h_min"]
    assert rl["episode_cost_mean"] <= paper["episode_cost_mean"]
