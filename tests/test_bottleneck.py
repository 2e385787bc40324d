"""Turn taking at bottlenecks: ``deadlock_resolution=True`` (issue 21)."""

from __future__ import annotations

import numpy as np
import pytest

from cbf_marl.montecarlo import run_trial
from cbf_marl.params import scaled_params
from cbf_marl.policies import make_policy
from cbf_marl.policies.bottleneck import BottleneckProtocol, bottlenecks
from cbf_marl.policies.deadlock import DeadlockResolution
from cbf_marl.scenarios import Scenario
from cbf_marl.scenes import door_obstacles, named_scenario


def test_the_doorway_has_one_bottleneck_at_its_door():
    params = scaled_params(8)
    g = bottlenecks(door_obstacles(params), params)
    assert len(g) == 1
    np.testing.assert_allclose(g.m[0], [0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(np.abs(g.n[0]), [1.0, 0.0], atol=1e-12)  # through the wall
    assert g.w[0] == pytest.approx(3.0)  # free width 6 = 1.5 diameters
    wide = np.array([[-4.5, 0.0, 0.5], [4.5, 0.0, 0.5]])  # gaps of 8 and more: two fit
    assert len(bottlenecks(wide, params)) == 0
    free = np.array([[-3.5, 0.0, 1.0], [3.5, 0.0, 1.0]])  # a gap of 5 between free obstacles
    assert len(bottlenecks(free, params)) == 0  # one can go around: no cut
    # the same gap in a wall of touching obstacles from the arena's edge is one
    chain = [[x, 0.0, 1.0] for x in (-12.5, -10.5, -8.5, -6.5, -4.5, 4.5, 6.5, 8.5, 10.5, 12.5)]
    g = bottlenecks(np.array(chain), params)
    assert len(g) == 1 and g.w[0] == pytest.approx(3.5)


def _protocol(n, params):
    proto = BottleneckProtocol(params, right_hand=DeadlockResolution(params.dt))
    proto.reset(n)
    return proto


def test_nothing_blocked_is_a_no_op():
    params = scaled_params(8)
    obst = door_obstacles(params)
    proto = _protocol(2, params)
    # two agents on the same side both heading for the door, one behind the other
    p = np.array([[-3.0, 0.2], [-8.0, -0.3]])
    v = np.array([[1.0, 0.0], [1.0, 0.0]])
    u = np.array([[2.0, 0.0], [2.0, 0.1]])
    for _ in range(50):
        assert proto.resolve(p, v, u, obst) is u
    assert proto.n_active == 0


def test_head_on_at_the_door_the_nearer_agent_goes_first():
    params = scaled_params(8)
    obst = door_obstacles(params)
    proto = _protocol(2, params)
    p = np.array([[-3.0, 0.1], [5.0, -0.1]])  # agent 0 is nearer the door
    v = np.array([[1.0, 0.0], [-1.0, 0.0]])
    u = np.array([[2.0, 0.0], [-2.0, 0.0]])
    out = proto.resolve(p, v, u, obst)
    np.testing.assert_array_equal(out[0], u[0])  # it keeps its nominal
    assert out[1, 0] > u[1, 0]  # agent 1 starts backing off (blended in over ramp_time)
    assert proto.yield_for[1] > 0 and proto.yield_for[0] == 0
    assert proto.wait_point[1, 0] >= 2 * params.agent_radius  # on its own side, off the door
    # swap the indices: the same geometry, the same decision (the rule is public)
    proto2 = _protocol(2, params)
    out2 = proto2.resolve(p[::-1].copy(), v[::-1].copy(), u[::-1].copy(), obst)
    np.testing.assert_array_equal(out2[1], u[0])
    assert proto2.yield_for[0] > 0


def test_doorway_converges_with_turn_taking_only():
    sc = named_scenario("doorway", 4, seed=7)
    kw = dict(nominal="path", record=False)
    stuck = run_trial("pcca", sc, max_steps=1200, **kw)
    turns = run_trial("pcca", sc, deadlock_resolution=True, **kw)
    assert not stuck.converged
    assert turns.converged, turns.time_to_goal
    assert turns.h_obs_min >= -0.05 and turns.h_min >= -0.1


def test_deadlock_resolution_options():
    assert isinstance(make_policy("pcca", deadlock_resolution=True).deadlock, BottleneckProtocol)
    assert isinstance(make_policy("pcca", deadlock_resolution="right_hand").deadlock,
                      DeadlockResolution)
    rule = {"rule": "turns", "approach": 8.0}
    assert make_policy("pcca", deadlock_resolution=rule).deadlock.approach == 8.0
    with pytest.raises(ValueError, match="rule must be 'turns' or 'right_hand'"):
        make_policy("pcca", deadlock_resolution={"rule": "left"})
    with pytest.raises(ValueError, match="approach must be a number > 0"):
        make_policy("pcca", deadlock_resolution={"rule": "turns", "approach": -1})


def test_without_obstacles_true_is_the_right_hand_rule():
    params = scaled_params(4)
    sc = Scenario(named_scenario("swap", 4, jitter=0.0).starts,
                  named_scenario("swap", 4, jitter=0.0).goals)
    a = run_trial("pcca", sc, params, max_steps=600, deadlock_resolution=True)
    b = run_trial("pcca", sc, params, max_steps=600, deadlock_resolution="right_hand")
    np.testing.assert_array_equal(a.p, b.p)
    assert a.n_deadlock_active == b.n_deadlock_active > 0
