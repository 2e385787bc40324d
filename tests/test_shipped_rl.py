"""The shipped learned nominal (``rl:shipped``) on fixed unseen trials: success, speed, safety.

Paper-scale (full 100 s horizon, two filters, RL and LQR): ``python -m pytest -m slow``.
On ``sample_trials(10, seed=1)`` (not used in training) the shipped model measured 10/10
converged, 9.07 s / 9.15 s mean under Centralized / PCCA against the paper's LQR's
11.51 s / 11.46 s, h_min -0.049 / -0.055 (grazes, not overlaps).
"""

from __future__ import annotations

import pytest

pytest.importorskip("stable_baselines3")

from cbf_marl.params import ArenaParams  # noqa: E402
from cbf_marl.rl.evaluation import evaluate_nominal  # noqa: E402
from cbf_marl.scenarios import sample_trials  # noqa: E402


@pytest.mark.slow
@pytest.mark.parametrize("shield", ["centralized", "pcca"])
def test_shipped_model_converges_faster_than_the_lqr_and_only_grazes(shield):
    params = ArenaParams()
    trials = sample_trials(10, 1, params)
    rl = evaluate_nominal("rl:shipped", shield, trials, params)
    lqr = evaluate_nominal("lqr", shield, trials, params)
    assert rl["success_rate"] >= 0.9  # the 100-trial rate is 0.88-0.92 (docs/rl.md)
    assert rl["converge_time_mean"] < lqr["converge_time_mean"] - 1.0
    assert rl["h_min"] > -0.2  # shielded: a few hundredths below contact at worst
    assert rl["episode_cost_mean"] < 50  # agent-steps in contact, per trial
