"""Barrier terms against finite differences of h along the double-integrator flow."""

from __future__ import annotations

import numpy as np
import pytest

from cbf_marl.barriers import (
    h_min_per_agent,
    pair_constraint_values,
    pair_h,
    pair_terms,
    wall_terms,
)
from cbf_marl.dynamics import step


def _h_pairs(p, r_sq):
    return pair_h(p, r_sq)


@pytest.mark.parametrize("seed", range(5))
def test_a_b_match_finite_differences(seed):
    """F = h'' + l1 h' + l0 h = a + b (u_i - u_j) (eq. h_constr), checked by differencing h."""
    rng = np.random.default_rng(seed)
    n, r_sq, l0, l1 = 4, 16.0, 6.0, 5.0
    p, v, u = rng.normal(0, 5, (n, 2)), rng.normal(0, 2, (n, 2)), rng.normal(0, 3, (n, 2))
    dt = 1e-4

    def h_at(t):
        pt, _ = step(p, v, u, t)  # exact motion under constant u
        return _h_pairs(pt, r_sq)

    h0, hp, hm = h_at(0.0), h_at(dt), h_at(-dt)
    hdot = (hp - hm) / (2 * dt)
    hddot = (hp - 2 * h0 + hm) / dt**2
    F_fd = hddot + l1 * hdot + l0 * h0
    terms = pair_terms(p, v, r_sq, l0, l1)
    F = pair_constraint_values(terms, u)
    np.testing.assert_allclose(F, F_fd, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(terms.h, h0)


def test_wall_terms_match_finite_differences():
    rng = np.random.default_rng(7)
    p, v, u = rng.normal(0, 4, (3, 2)), rng.normal(0, 2, (3, 2)), rng.normal(0, 3, (3, 2))
    Rw, l0, l1, dt = 9.0, 6.0, 5.0, 1e-4

    def hw(t):
        pt, _ = step(p, v, u, t)
        return Rw**2 - (pt * pt).sum(1)

    h0, hp, hm = hw(0.0), hw(dt), hw(-dt)
    F_fd = (hp - 2 * h0 + hm) / dt**2 + l1 * (hp - hm) / (2 * dt) + l0 * h0
    w = wall_terms(p, v, Rw, l0, l1)
    np.testing.assert_allclose(w.a + (w.b * u).sum(1), F_fd, rtol=1e-5, atol=1e-4)


def test_pair_order_and_h_min_per_agent():
    p = np.array([[0.0, 0.0], [5.0, 0.0], [0.0, 4.5]])
    h = pair_h(p, 16.0)  # pairs (0,1), (0,2), (1,2)
    np.testing.assert_allclose(h, [25 - 16, 20.25 - 16, 25 + 20.25 - 16])
    np.testing.assert_allclose(h_min_per_agent(p, 16.0), [4.25, 9.0, 4.25])
    assert np.isinf(h_min_per_agent(p[:1], 16.0)).all()
