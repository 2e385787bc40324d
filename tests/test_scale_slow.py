"""Paper-scale check of the sensing radius (``-m slow``): 1000 agents, PCCA, the radius 10 m."""

from __future__ import annotations

import numpy as np
import pytest

from cbf_marl.montecarlo.trial import run_trial
from cbf_marl.neighbors import RECOMMENDED_SENSING_RADIUS
from cbf_marl.params import scaled_params
from cbf_marl.scenarios import sample_trials

#: docs/scale.md, "1000 agents": h_min over the first 30 steps of this trial (seed 0); -16 is
#: a full overlap (h = d^2 - (2 r0)^2): at this scale the LQR's speeds outrun a 10 m radius
DOCUMENTED_H_MIN = -15.994
STEPS = 30


@pytest.mark.slow
def test_pcca_1000_agents_with_the_recommended_radius():
    params = scaled_params(1000)
    (sc,) = sample_trials(1, seed=0, params=params, n_agents=1000)
    r = run_trial("pcca", sc, params, max_steps=STEPS, sensing_radius=RECOMMENDED_SENSING_RADIUS)
    assert r.steps == STEPS
    assert np.all(np.isfinite(r.p)) and np.all(np.isfinite(r.u))
    assert not r.infeasible  # PCCA's QP is always feasible (Proposition 1)
    assert r.h_min == pytest.approx(DOCUMENTED_H_MIN, abs=1e-3)
