"""Paper-scale check of the recommended large-N configuration (``-m slow``): 1000 agents, PCCA,
sensing radius 10 m, the saturated LQR at 6 m/s (docs/scale.md, "1000 agents")."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from cbf_marl.montecarlo.trial import run_trial
from cbf_marl.neighbors import (
    RECOMMENDED_LQR_MAX_SPEED,
    RECOMMENDED_SENSING_RADIUS,
    radius_for_closing_speed,
)
from cbf_marl.params import ArenaParams, scaled_params
from cbf_marl.scenarios import sample_trials

#: docs/scale.md, "1000 agents": h_min over the first 100 steps (5 s) of this trial (seed 0):
#: centre distance 3.947 m against 2 r0 = 4 m (the plain LQR gave -15.994, a full overlap)
DOCUMENTED_H_MIN = -0.4248
STEPS = 100


def test_recommended_radius_covers_the_recommended_speed():
    # two agents closing head-on at the bound enter C* of Proposition 1 within the radius
    prm = ArenaParams()
    w = 2 * RECOMMENDED_LQR_MAX_SPEED
    assert radius_for_closing_speed(w, prm.r, prm.lambda1) <= RECOMMENDED_SENSING_RADIUS


@pytest.mark.slow
def test_pcca_1000_agents_with_the_recommended_configuration():
    base = replace(ArenaParams(), lqr_max_speed=RECOMMENDED_LQR_MAX_SPEED)
    params = scaled_params(1000, base)
    (sc,) = sample_trials(1, seed=0, params=params, n_agents=1000)
    r = run_trial("pcca", sc, params, max_steps=STEPS, sensing_radius=RECOMMENDED_SENSING_RADIUS)
    assert r.steps == STEPS
    assert np.all(np.isfinite(r.p)) and np.all(np.isfinite(r.u))
    assert not r.infeasible  # PCCA's QP is always feasible (Proposition 1)
    assert r.h_min == pytest.approx(DOCUMENTED_H_MIN, abs=1e-3)
