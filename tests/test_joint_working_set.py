"""Joint QPs above ``JointQP.WORKING_SET_MIN_ROWS``: the exact constraint-generation path
(``policies/rows.py``) gives the full dense QP's answer, on random states with N >= 12."""

from __future__ import annotations

import numpy as np
import pytest

from cbf_marl.barriers import pair_terms, wall_terms
from cbf_marl.params import scaled_params
from cbf_marl.policies.base import LEAST_INFEASIBLE, NOMINAL, QP
from cbf_marl.policies.joint import JointLayout, JointQP


def _random_state(rng: np.random.Generator, n: int):
    prm = scaled_params(n)
    R = prm.wall_radius
    rad = R * np.sqrt(rng.random(n))
    th = 2 * np.pi * rng.random(n)
    p = np.stack([rad * np.cos(th), rad * np.sin(th)], 1)
    v = rng.normal(0, 3.0, (n, 2))
    return prm, p, v


@pytest.mark.parametrize("n", [12, 16, 24])
@pytest.mark.parametrize("seed", range(6))
def test_constraint_generation_matches_the_full_qp(n, seed):
    rng = np.random.default_rng(1000 * n + seed)
    prm, p, v = _random_state(rng, n)
    pairs = pair_terms(p, v, prm.r_sq, prm.l0, prm.l1)
    wall = wall_terms(p, v, prm.wall_radius, prm.l0, prm.l1)
    zref = rng.normal(0, 6, (n, 2))
    c = rng.normal(0, 1, (n, 2))
    cw = rng.normal(0, 1, (n, 2))
    wa = np.arange(n)
    sparse = JointLayout(n, wa, prm.wall_weight)
    dense = JointLayout(n, wa, prm.wall_weight, dense=True)
    assert not sparse.dense and sparse.P + sparse.W > JointQP.WORKING_SET_MIN_ROWS  # > 64 rows
    z_s, s_s, st_s, inf_s, _ = JointQP(sparse, "daqp").solve(pairs, wall, zref, c, cw)
    z_d, s_d, st_d, inf_d, _ = JointQP(dense, "daqp").solve(pairs, wall, zref, c, cw)
    assert st_s == st_d and inf_s == inf_d
    if st_d in (NOMINAL, QP):  # a unique optimum: both paths must find it
        np.testing.assert_allclose(z_s, z_d, atol=1e-6)
        np.testing.assert_allclose(s_s, s_d, atol=1e-6)
    else:
        assert st_d == LEAST_INFEASIBLE
