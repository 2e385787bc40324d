"""The barrier margin m (``ArenaParams.barrier_margin``, r^2 = (2 r0)^2 + m) is applied by the
filters: on a fixed 2-agent head-on trial a larger m keeps the agents further apart, by about
m in h (h_min is measured against 2 r0), also with the scenes' recommended stack (the path
nominal and turn taking); and scripts/margin_sweep.py's choice of the smallest margin."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
from margin_sweep import meets, parse_margins, smallest_margin  # noqa: E402

from cbf_marl.montecarlo.trial import run_trial  # noqa: E402
from cbf_marl.params import ArenaParams  # noqa: E402
from cbf_marl.scenarios import Scenario  # noqa: E402

#: two agents head-on along x, 0.05 off the axis each way so that they pass (no exact deadlock)
HEAD_ON = Scenario(starts=[[-4.0, 0.05], [4.0, -0.05]], goals=[[4.0, 0.05], [-4.0, -0.05]])
MARGINS = (0.0, 0.1, 0.3)


@pytest.mark.parametrize("policy", ["centralized", "pcca"])
@pytest.mark.parametrize("nominal, options", [("lqr", {}), ("path", {"deadlock_resolution": True})])
def test_larger_margin_keeps_the_agents_further_apart(policy, nominal, options):
    d_min, h_min = [], []
    for m in MARGINS:
        prm = replace(ArenaParams(), n_agents=2, barrier_margin=m)
        res = run_trial(policy, HEAD_ON, prm, nominal=nominal, **options)
        assert res.converged, (policy, nominal, m)
        d_min.append(float(np.linalg.norm(res.p[:, 0] - res.p[:, 1], axis=1).min()))
        h_min.append(res.h_min)
        # the margin is honoured, not merely "more distance": h_min (against 2 r0) >= m - tol
        assert res.h_min >= m - 0.02, (policy, nominal, m, res.h_min)
        assert d_min[-1] >= prm.r - 0.01, (policy, nominal, m, d_min[-1], prm.r)
    assert d_min[0] < d_min[1] < d_min[2], d_min
    assert h_min[2] - h_min[0] > 0.25, h_min  # about m: 0.3 - 0


def test_margin_sweep_picks_the_smallest_margin_meeting_the_target():
    def cell(h, h_obs=None, converged=10):
        return ({"h_min": h, "h_obs_min": h_obs}, {"n_converged": converged})

    cells = {
        0.0: {("a", "p"): cell(-0.09, 0.0), ("b", "p"): cell(-0.04, 0.0)},
        0.05: {("a", "p"): cell(-0.04, -0.06), ("b", "p"): cell(0.0, 0.0)},  # h_obs misses
        0.1: {("a", "p"): cell(-0.01, -0.01), ("b", "p"): cell(0.02, converged=9)},  # loses one
        0.2: {("a", "p"): cell(0.05, 0.0), ("b", "p"): cell(0.1)},
    }
    assert smallest_margin(cells, sorted(cells), ["a", "b"], "p") == 0.2
    assert smallest_margin(cells, sorted(cells), ["a"], "p") == 0.1
    assert smallest_margin(cells, sorted(cells), ["b"], "p") == 0.0
    assert smallest_margin(cells, [0.0], ["a"], "p") is None
    assert meets({"h_min": -0.05, "h_obs_min": None}) and not meets({"h_min": -0.051})
    assert parse_margins("0.1,0,0.05") == [0.0, 0.05, 0.1]
    for bad in ("0,-1", "0,0", "x", "nan"):
        with pytest.raises(SystemExit):
            parse_margins(bad)
