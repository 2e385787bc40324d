"""The exact zero-order-hold double-integrator step (paper eq. agent_i)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from cbf_marl.dynamics import continuous_matrices, discrete_matrices, step


@pytest.mark.parametrize("dt", [0.05, 0.01, 0.3])
def test_constant_input_matches_analytic_solution(dt):
    rng = np.random.default_rng(0)
    p0 = rng.normal(size=(4, 2)) * 5
    v0 = rng.normal(size=(4, 2))
    u = rng.normal(size=(4, 2)) * 3
    p, v = p0, v0
    for k in range(1, 401):
        p, v = step(p, v, u, dt)
        if k % 50 == 0:
            t = k * dt
            np.testing.assert_allclose(p, p0 + v0 * t + 0.5 * u * t * t, rtol=1e-10, atol=1e-9)
            np.testing.assert_allclose(v, v0 + u * t, rtol=1e-10, atol=1e-10)


def test_piecewise_constant_input_is_exact():
    # the ZOH step is exact for inputs held over each sample, whatever they are
    dt = 0.05
    us = np.random.default_rng(1).normal(size=(30, 1, 2))
    p, v = np.zeros((1, 2)), np.zeros((1, 2))
    pe, ve = np.zeros(2), np.zeros(2)
    for u in us:
        p, v = step(p, v, u, dt)
        pe, ve = pe + ve * dt + 0.5 * u[0] * dt * dt, ve + u[0] * dt
    np.testing.assert_allclose(p[0], pe, atol=1e-12)
    np.testing.assert_allclose(v[0], ve, atol=1e-12)


@pytest.mark.parametrize("dt", [0.05, 0.5, 2.0])
def test_discrete_matrices_are_the_exact_discretisation(dt):
    A, B = continuous_matrices()
    # exp([[A, B], [0, 0]] dt) = [[Ad, Bd], [0, I]]
    M = np.zeros((6, 6))
    M[:4, :4], M[:4, 4:] = A, B
    E = scipy.linalg.expm(M * dt)
    Ad, Bd = discrete_matrices(dt)
    np.testing.assert_allclose(Ad, E[:4, :4], atol=1e-12)
    np.testing.assert_allclose(Bd, E[:4, 4:], atol=1e-12)


def test_step_agrees_with_discrete_matrices_and_does_not_mutate():
    dt = 0.05
    Ad, Bd = discrete_matrices(dt)
    rng = np.random.default_rng(2)
    p, v, u = rng.normal(size=(3, 5, 2))
    p_copy, v_copy = p.copy(), v.copy()
    p1, v1 = step(p, v, u, dt)
    for i in range(5):
        x = np.concatenate([p[i], v[i]])
        x1 = Ad @ x + Bd @ u[i]
        np.testing.assert_allclose(np.concatenate([p1[i], v1[i]]), x1, atol=1e-14)
    np.testing.assert_array_equal(p, p_copy)
    np.testing.assert_array_equal(v, v_copy)


def test_continuous_matrices_shape():
    A, B = continuous_matrices()
    assert A.shape == (4, 4) and B.shape == (4, 2)
    np.testing.assert_array_equal(A @ A, 0.0)  # nilpotent: a double integrator
