"""The residual's park gate (RLSpec.residual_park, cbf-marl train --residual-park): a slow agent
near its goal is never held off it by its own residual. Pure numpy, no rl extra needed."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cbf_marl.rl.features import RLSpec, lqr_axis_gains, nominal_accel, park_gate

PARK = RLSpec(accel_scale=5.0, residual_q=2.0, residual_gate=0.1, residual_park=1.0)
PLAIN = RLSpec(accel_scale=5.0, residual_q=2.0, residual_gate=0.1)


def test_at_rest_the_push_away_from_the_goal_is_removed_and_the_sideways_part_kept():
    g = np.zeros((1, 2))
    p = np.array([[-0.124, 0.0]])  # goal 0.124 m ahead along +x
    a = np.array([[-0.035, 0.3]])  # the residual of a model parked at 0.124: it holds it off
    u_plain = nominal_accel(a, p, np.zeros((1, 2)), g, PLAIN)
    u = nominal_accel(a, p, np.zeros((1, 2)), g, PARK)
    kp, _ = lqr_axis_gains(2.0)
    assert abs(u_plain[0, 0]) < 1e-3  # without the gate: (almost) a rest point off the goal
    assert u[0, 0] == pytest.approx(kp * 0.124)  # with it: only the LQR's pull remains
    assert u[0, 1] == pytest.approx(u_plain[0, 1])


def test_the_gate_leaves_pushes_toward_the_goal_fast_agents_and_far_agents_alone():
    g = np.zeros((3, 2))
    p = np.array([[-0.5, 0.0], [-0.5, 0.0], [-3.0, 0.0]])
    v = np.array([[0.0, 0.0], [0.8, 0.0], [0.0, 0.0]])  # agent 1 is fast (braking allowed)
    a = np.array([[0.4, 0.1], [-0.9, 0.0], [-0.9, 0.0]])  # agent 0 pushes toward the goal
    np.testing.assert_array_equal(
        nominal_accel(a, p, v, g, PARK), nominal_accel(a, p, v, g, PLAIN)
    )


def test_half_the_speed_scale_cuts_half_the_away_component():
    e = np.array([[0.5, 0.0]])
    r = np.array([[-2.0, 1.0]])
    out = park_gate(r, e, np.array([[0.0, 0.25]]), PARK)  # |v| = 0.25 = half of 0.5
    np.testing.assert_allclose(out, [[-1.0, 1.0]])


@settings(max_examples=200, deadline=None)
@given(
    st.floats(0.01, 0.99), st.floats(0.0, 2 * np.pi), st.floats(-1, 1), st.floats(-1, 1)
)
def test_no_rest_point_but_the_goal_within_the_radius(dist, angle, ax, ay):
    """At v = 0 every action leaves u_0 . e_i >= k_p |e_i|^2 > 0: u_0 != 0, not a rest point."""
    e = dist * np.array([[np.cos(angle), np.sin(angle)]])
    u = nominal_accel(np.array([[ax, ay]]), -e, np.zeros((1, 2)), np.zeros((1, 2)), PARK)
    kp, _ = lqr_axis_gains(2.0)
    assert float(u[0] @ e[0]) >= kp * dist**2 * (1 - 1e-12)


def test_residual_park_is_validated_and_round_trips():
    assert RLSpec.from_dict(PARK.to_dict()) == PARK
    assert RLSpec.from_dict({"residual_q": 2.0}).residual_park is None  # older models
    for bad in (-0.1, 0.0, float("nan"), float("inf"), True):
        with pytest.raises(ValueError, match="residual_park"):
            RLSpec(residual_q=2.0, residual_park=bad)
    with pytest.raises(ValueError, match="residual_park_speed"):
        RLSpec(residual_q=2.0, residual_park=1.0, residual_park_speed=0.0)
    with pytest.raises(ValueError, match="residual_park needs a residual"):
        RLSpec(residual_park=1.0)
