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
