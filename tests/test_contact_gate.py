"""The residual's contact gate (RLSpec.residual_contact, cbf-marl train --residual-contact):
pure numpy, no rl extra needed."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cbf_marl.params import ArenaParams
from cbf_marl.rl.features import (
    RLSpec,
    contact_gate,
    nominal_accel,
    project_cone,
)

P = ArenaParams()  # r0 = 2: contact at |p_j - p_i| = 4, h = |p_j - p_i|^2 - 16
SPEC = RLSpec(accel_scale=5.0, residual_q=2.0, residual_gate=0.3, residual_contact=0.3)


def _pair_in_contact(d: float = 3.995) -> np.ndarray:
    """Agents 0 and 1 at distance d on the x axis (h = d^2 - 16), the others far away."""
    return np.array([[0.0, 0.0], [d, 0.0], [-6.0, 6.0], [-6.0, -6.0], [6.0, -7.0]])


def test_one_contact_removes_exactly_the_inward_component_and_keeps_the_rest():
    p = _pair_in_contact()
    r = np.array([[3.0, 2.0], [1.5, -1.0], [2.0, 2.0], [-1.0, 3.0], [4.0, 4.0]])
    out = contact_gate(r, p, SPEC, P)
    # agent 0 pushes +x into agent 1: the +x part goes, the tangential part stays
    np.testing.assert_allclose(out[0], [0.0, 2.0])
    # agent 1's +x residual points away from agent 0: untouched
    np.testing.assert_allclose(out[1], [1.5, -1.0])
    np.testing.assert_allclose(out[2:], r[2:])  # nobody else is in contact
    r[1] = [-2.5, 0.7]  # now agent 1 pushes into agent 0
    np.testing.assert_allclose(contact_gate(r, p, SPEC, P)[1], [0.0, 0.7])


def test_an_oblique_contact_removes_the_component_along_the_pair():
    n = np.array([3.0, 4.0]) / 5.0
    p = _pair_in_contact()
    p[1] = 3.99 * n
    r = np.zeros((5, 2))
    r[0] = [2.0, 1.0]
    expected = r[0] - (n @ r[0]) * n
    out = contact_gate(r, p, SPEC, P)
    np.testing.assert_allclose(out[0], expected, atol=1e-12)
    assert abs(out[0] @ n) < 1e-12


def test_the_gate_acts_only_below_the_threshold():
    r = np.zeros((5, 2))
    r[0] = [3.0, 1.0]
    eps = SPEC.residual_contact
    d_out, d_in = np.sqrt(16.0 + eps + 1e-6), np.sqrt(16.0 + eps - 1e-6)
    np.testing.assert_allclose(contact_gate(r, _pair_in_contact(d_out), SPEC, P), r)
    np.testing.assert_allclose(contact_gate(r, _pair_in_contact(d_in), SPEC, P)[0], [0.0, 1.0])
    off = RLSpec(accel_scale=5.0, residual_q=2.0)  # no gate
    np.testing.assert_allclose(contact_gate(r, _pair_in_contact(3.9), off, P), r)


def test_two_contacts_gate_against_both_and_only_observed_neighbours_count():
    p = np.array([[0.0, 0.0], [3.99, 0.0], [0.0, 3.98], [-7.0, -7.0], [7.0, -7.0]])
    r = np.zeros((5, 2))
    r[0] = [2.0, 3.0]  # into both: nothing is left
    np.testing.assert_allclose(contact_gate(r, p, SPEC, P)[0], [0.0, 0.0])
    r[0] = [2.0, -3.0]  # into agent 1 only: its component goes
    np.testing.assert_allclose(contact_gate(r, p, SPEC, P)[0], [0.0, -3.0])
    # K = 1: agent 0 observes only its nearest other (agent 2, at 3.98), so only that contact
    k1 = RLSpec(k_neighbors=1, residual_q=2.0, residual_contact=0.3)
    r[0] = [2.0, 3.0]
    np.testing.assert_allclose(contact_gate(r, p, k1, P)[0], [2.0, 0.0])


def test_nominal_accel_gates_the_residual_only_never_the_lqr_part():
    p = _pair_in_contact()
    rng = np.random.default_rng(3)
    v, g = rng.normal(0, 1, (5, 2)), rng.uniform(-8, 8, (5, 2))
    a = rng.uniform(-1, 1, (5, 2))
    a[0] = [0.8, 0.4]
    plain = RLSpec(accel_scale=5.0, residual_q=2.0, residual_gate=0.3)
    u_lqr = nominal_accel(np.zeros((5, 2)), p, v, g, SPEC, P)
    np.testing.assert_allclose(u_lqr, nominal_accel(np.zeros((5, 2)), p, v, g, plain, P))
    u = nominal_accel(a, p, v, g, SPEC, P)
    u_plain = nominal_accel(a, p, v, g, plain, P)
    gate0 = min(1.0, float((g[0] - p[0]) @ (g[0] - p[0])) / 0.3**2)
    np.testing.assert_allclose(u[0], u_lqr[0] + gate0 * 5.0 * np.array([0.0, 0.4]))
    np.testing.assert_allclose(u[2:], u_plain[2:])  # the others are not in contact


unit = st.floats(-np.pi, np.pi)


@settings(max_examples=200, deadline=None)
@given(
    st.lists(unit, min_size=1, max_size=4),
    st.floats(-10, 10),
    st.floats(-10, 10),
    st.integers(0, 2**31 - 1),
)
def test_project_cone_is_the_euclidean_projection(angles, rx, ry, seed):
    normals = np.array([[np.cos(t), np.sin(t)] for t in angles])
    r = np.array([rx, ry])
    x = project_cone(r, normals)
    assert np.all(normals @ x <= 1e-9)  # in the cone
    # the variational inequality of a projection onto a convex set: (r - x) . (y - x) <= 0
    # for every y in the cone (samples, and the cone's extreme rays)
    rng = np.random.default_rng(seed)
    ys = rng.normal(0, 10, (400, 2))
    ys = ys[np.all(ys @ normals.T <= 0, axis=1)]
    rays = np.stack([normals[:, 1], -normals[:, 0]], axis=1)
    rays = np.concatenate([rays, -rays]) * 10
    ys = np.concatenate([ys, rays[np.all(rays @ normals.T <= 1e-9, axis=1)], [np.zeros(2)]])
    assert np.all((ys - x) @ (r - x) <= 1e-7 * (1 + np.abs(r).sum()))


def test_residual_contact_is_validated_and_round_trips():
    assert RLSpec.from_dict(SPEC.to_dict()) == SPEC
    assert RLSpec.from_dict({"residual_q": 2.0}).residual_contact is None  # older models
    assert RLSpec(residual_q=2.0, residual_contact=0.0).residual_contact == 0.0
    for bad in (-0.1, float("nan"), float("inf"), True):
        with pytest.raises(ValueError, match="residual_contact"):
            RLSpec(residual_q=2.0, residual_contact=bad)
    with pytest.raises(ValueError, match="residual_contact needs a residual"):
        RLSpec(residual_contact=0.3)


def test_residual_contact_lqr_gates_the_whole_nominal():
    p = _pair_in_contact()
    v = np.zeros((5, 2))
    g = p.copy()
    g[0] = [9.0, 1.0]  # agent 0's goal is behind agent 1: its LQR pushes into it
    a = np.zeros((5, 2))
    a[0] = [0.2, -0.6]
    whole = RLSpec(accel_scale=5.0, residual_q=2.0, residual_contact=0.3, residual_contact_lqr=True)
    u_plain = nominal_accel(a, p, v, g, RLSpec(accel_scale=5.0, residual_q=2.0), P)
    u = nominal_accel(a, p, v, g, whole, P)
    assert u_plain[0, 0] > 0  # the ungated nominal pushes into agent 1 ...
    np.testing.assert_allclose(u[0], [0.0, u_plain[0, 1]])  # ... the gated one only slides
    np.testing.assert_allclose(u[1:], u_plain[1:])
    # the residual-only gate leaves the LQR's push
    u_res = nominal_accel(a, p, v, g, SPEC, P)
    assert u_res[0, 0] == pytest.approx(np.sqrt(2.0) * 9.0)
    with pytest.raises(ValueError, match="residual_contact_lqr needs"):
        RLSpec(residual_q=2.0, residual_contact_lqr=True)
    with pytest.raises(ValueError, match="residual_contact_lqr must be"):
        RLSpec(residual_q=2.0, residual_contact=0.3, residual_contact_lqr=1.0)  # type: ignore[arg-type]


def test_residual_contact_off_zeroes_the_residual_of_agents_in_contact_only():
    p = _pair_in_contact()
    v = np.zeros((5, 2))
    g = p + np.array([[-3.0, 5.0], [4.0, 2.0], [1.0, 1.0], [2.0, -1.0], [-1.0, 3.0]])
    a = np.array([[0.2, -0.6], [-0.5, 0.3], [0.4, 0.4], [-0.2, 0.9], [0.7, -0.1]])
    off = RLSpec(accel_scale=5.0, residual_q=2.0, residual_contact=0.3, residual_contact_off=True)
    plain = RLSpec(accel_scale=5.0, residual_q=2.0)
    u = nominal_accel(a, p, v, g, off, P)
    np.testing.assert_allclose(u[:2], np.sqrt(2.0) * (g - p)[:2])  # agents 0, 1: the LQR alone
    np.testing.assert_allclose(u[2:], nominal_accel(a, p, v, g, plain, P)[2:])  # + residual
    with pytest.raises(ValueError, match="residual_contact_off needs"):
        RLSpec(residual_q=2.0, residual_contact_off=True)
    with pytest.raises(ValueError, match="residual_contact_off must be"):
        RLSpec(residual_q=2.0, residual_contact=0.3, residual_contact_off=1)  # type: ignore[arg-type]
