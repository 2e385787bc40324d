"""Giving way anywhere: the crowd-gridlock rule of ``deadlock_resolution=True`` (issue 21)."""

from __future__ import annotations

import numpy as np
import pytest

from cbf_marl.montecarlo import run_trial
from cbf_marl.params import scaled_params
from cbf_marl.policies import make_policy
from cbf_marl.policies.bottleneck import BottleneckProtocol
from cbf_marl.policies.giveway import GiveWay
from cbf_marl.scenarios import Scenario
from cbf_marl.scenes import named_scenario

NO_OBSTACLES = np.zeros((0, 3))
#: the protocol with the rule (opt-in)
GIVE_WAY = {"rule": "turns", "give_way": True}


def _run(gw: GiveWay, p, v, u, steps, obstacles=NO_OBSTACLES):
    out = u
    for _ in range(steps):
        out, giving = gw(p, v, u, obstacles)
    return out, giving


def _head_on(params):
    """Two agents touching head-on at rest, each nominal pushing into the other."""
    r0 = params.agent_radius
    p = np.array([[-r0, 0.0], [r0, 0.0]])
    v = np.zeros((2, 2))
    u = np.array([[1.5, 0.0], [-1.5, 0.0]])
    return p, v, u


def test_nothing_blocked_is_a_no_op():
    params = scaled_params(8)
    gw = GiveWay(params)
    gw.reset(3)
    gw.set_goals(np.array([[10.0, 0.0], [10.0, 5.0], [-10.0, 0.0]]))
    # moving agents, and a stalled agent with nobody ahead of it: nothing is blocked
    p = np.array([[0.0, 0.0], [0.0, 5.0], [-3.0, -6.0]])
    v = np.array([[1.0, 0.0], [1.0, 0.0], [0.0, 0.0]])
    u = np.array([[1.0, 0.0], [1.0, 0.0], [-1.0, 0.0]])
    for k in range(200):
        q = p.copy()
        q[:2] += k * params.dt * v[:2]
        out, giving = gw(q, v, u, NO_OBSTACLES)
        assert out is u and not giving.any()
    assert gw.n_active == 0 and gw.n_events == 0
    # through the protocol: opt-in ({"give_way": True}); deadlock_resolution=True has none
    proto = make_policy("pcca", params, deadlock_resolution=GIVE_WAY).deadlock
    assert isinstance(proto, BottleneckProtocol) and isinstance(proto.give_way, GiveWay)
    proto = make_policy("pcca", params, deadlock_resolution=True).deadlock
    assert isinstance(proto, BottleneckProtocol) and proto.give_way is None
    proto = make_policy("pcca", params, deadlock_resolution={"rule": "turns"}).deadlock
    assert isinstance(proto, BottleneckProtocol) and proto.give_way is None


def test_a_stuck_head_on_pair_the_higher_index_gives_way():
    params = scaled_params(8)
    r0 = params.agent_radius
    gw = GiveWay(params)
    gw.reset(2)
    p, v, u = _head_on(params)
    n_window = round(gw.window / params.dt)
    out, giving = _run(gw, p, v, u, n_window)  # not stuck yet: the window is not full
    assert out is u and not giving.any()
    out, giving = _run(gw, p, v, u, 2)
    assert giving.tolist() == [False, True]
    np.testing.assert_array_equal(out[0], u[0])  # agent 0 has the right of way
    w = gw.wait_point[1]
    assert abs(w[1]) >= 2.0 * r0  # out of agent 0's lane (the x axis)
    assert np.linalg.norm(w - p[1]) <= 8.0 * r0 + 1e-9
    # the public priority is the index, not the place: swap the agents, agent 1 still yields
    gw2 = GiveWay(params)
    gw2.reset(2)
    _, giving2 = _run(gw2, p[::-1].copy(), v, u[::-1].copy(), n_window + 2)
    assert giving2.tolist() == [False, True]
    assert abs(gw2.wait_point[1, 1]) >= 2.0 * r0
    assert np.linalg.norm(gw2.wait_point[1] - p[0]) <= 8.0 * r0 + 1e-9


def test_the_rule_reads_no_other_agents_nominal():
    """Row i of the output is a function of agent i's own nominal and of public data only."""
    params = scaled_params(8)
    p, v, u = _head_on(params)
    n_steps = round(3.0 / params.dt) + 5
    outs = []
    for u_other in (u[0], np.array([-3.0, 2.0])):  # agent 0's nominal changes
        gw = GiveWay(params)
        gw.reset(2)
        uu = u.copy()
        uu[0] = u_other
        rows = []
        for _ in range(n_steps):
            out, _ = gw(p, v, uu, NO_OBSTACLES)
            rows.append(out[1].copy())
        outs.append(np.array(rows))
    np.testing.assert_array_equal(outs[0], outs[1])


def test_a_waiting_point_closes_no_passage():
    params = scaled_params(8)
    r0 = params.agent_radius
    gw = GiveWay(params)
    # one obstacle; a point between it and the wall would close the passage there
    R0 = params.arena_radius
    obst = np.array([[R0 - 3.0 * r0 - 1.0, 0.0, 1.0]])  # gap to the wall: 2 r0 ... one agent
    q = np.array(
        [
            [R0 - r0 - 0.1, 0.0],  # against the wall, 1 r0 from the obstacle: closes
            [0.0, 0.0],
        ]
    )  # in the open: closes nothing
    ok = gw._opens(q, obst, np.zeros((0, 2)))
    assert ok.tolist() == [False, True]


def test_options_and_errors():
    pol = make_policy("pcca", deadlock_resolution={"rule": "turns", "give_way": {"window": 2.0}})
    assert pol.deadlock.give_way.window == 2.0
    assert (
        make_policy(
            "pcca", deadlock_resolution={"rule": "turns", "give_way": False}
        ).deadlock.give_way
        is None
    )
    assert make_policy("pcca", deadlock_resolution=GIVE_WAY).deadlock.right_hand is not None
    assert (
        make_policy(
            "pcca", deadlock_resolution={"rule": "turns", "right_hand": False}
        ).deadlock.right_hand
        is None
    )
    with pytest.raises(ValueError, match="give_way window must be a number > 0"):
        make_policy("pcca", deadlock_resolution={"rule": "turns", "give_way": {"window": 0}})
    with pytest.raises(ValueError, match="give_way must be True, False or a dict"):
        make_policy("pcca", deadlock_resolution={"rule": "turns", "give_way": 3})


def test_a_head_on_pair_in_a_one_lane_passage_gets_through():
    """Two agents swap through the passage between a free-standing obstacle and the wall (no
    cut: the bottleneck rule does not act); without giving way they stand there."""
    params = scaled_params(8)
    R0, r0 = params.arena_radius, params.agent_radius
    rho = 2.0
    # the passage between the obstacle and the wall: free width 1.5 agent diameters at y = 0
    obst = np.array([[R0 - 3.0 * r0 - rho, 0.0, rho]])
    x = R0 - 3.5
    sc = Scenario(
        np.array([[x, -5.0], [x, 5.0]]),
        np.array([[x, 5.0], [x, -5.0]]),
        obstacles=obst,
        arena_radius=R0,
    )
    kw = dict(nominal="path", record=False, max_steps=1200)
    off = run_trial(
        "pcca", sc, params, deadlock_resolution={"rule": "turns", "give_way": False}, **kw
    )
    on = run_trial("pcca", sc, params, deadlock_resolution=GIVE_WAY, **kw)
    default = run_trial("pcca", sc, params, deadlock_resolution=True, **kw)
    assert default.time_to_goal == off.time_to_goal  # opt-in: True is without the rule
    assert not off.converged
    assert on.converged, on.time_to_goal
    assert on.h_obs_min >= -0.05


def test_a_parked_agent_makes_room_for_one_that_stopped_against_it():
    """Agent 0 parked at its own goal; agent 1 comes and stands against it: agent 0 stands
    aside out of agent 1's lane (observed positions and velocities only). The other way round
    (agent 1 was there first) agent 0 does not move: it arrived last."""
    params = scaled_params(8)
    r0 = params.agent_radius
    p = np.array([[0.0, 0.0], [-2.2 * r0, 0.0]])
    v = np.zeros((2, 2))
    u = np.array([[0.0, 0.0], [1.5, 0.0]])  # 0 at its goal, 1's nominal pushes into it
    n_window = round(3.0 / params.dt)
    for first, expect in ((True, [True, False]), (False, [False, False])):
        gw = GiveWay(params)
        gw.reset(2)
        gw.set_goals(np.array([[0.0, 0.0], [10.0, 0.0]]))
        q = p.copy()
        if first:  # agent 0 parked long before agent 1 got there
            q[1] = [-8.0 * r0, 0.0]
            vm = np.array([[0.0, 0.0], [1.0, 0.0]])  # agent 1 on its way
            for _ in range(2 * n_window):
                gw(q, vm, u, NO_OBSTACLES)
            q[1] = p[1]
        else:  # both still from the start: 1 is not newer than 0
            pass
        giving = np.zeros(2, bool)
        for _ in range(n_window + 2):
            _, giving = gw(q, v, u, NO_OBSTACLES)
            if giving.any():
                break
        if first:
            assert giving.tolist() == expect
            w = gw.wait_point[0]
            assert abs(w[1]) >= 2.0 * r0  # out of agent 1's lane (the x axis)
        else:
            assert not giving[0]
    # the option turns it off
    gw = GiveWay(params, make_room=False)
    assert not gw.make_room


def test_unblocked_scene_with_obstacles_is_bit_for_bit_without_the_rule():
    """Two agents that pass an obstacle without meeting: the trial with the rule is the trial
    without it, sample for sample (the rule is a no-op when nothing is blocked)."""
    params = scaled_params(8)
    obst = np.array([[0.0, 0.0, 1.5]])
    sc = Scenario(
        np.array([[-8.0, -5.0], [-8.0, 5.0]]),
        np.array([[8.0, -5.0], [8.0, 5.0]]),
        obstacles=obst,
        arena_radius=params.arena_radius,
    )
    kw = dict(nominal="path", max_steps=400)
    a = run_trial("pcca", sc, params, deadlock_resolution=GIVE_WAY, **kw)
    b = run_trial(
        "pcca", sc, params, deadlock_resolution={"rule": "turns", "give_way": False}, **kw
    )
    np.testing.assert_array_equal(a.p, b.p)
    np.testing.assert_array_equal(a.u, b.u)
    assert a.converged


def test_without_obstacles_the_rule_leaves_the_right_hand_rule_bit_for_bit():
    """On the open map (the swap, where the right-hand rule acts) the protocol with the rule is
    the right-hand rule alone, sample for sample."""
    params = scaled_params(4)
    swap = named_scenario("swap", 4, jitter=0.0)
    sc = Scenario(swap.starts, swap.goals)
    a = run_trial("pcca", sc, params, max_steps=600, deadlock_resolution=GIVE_WAY)
    b = run_trial("pcca", sc, params, max_steps=600, deadlock_resolution="right_hand")
    np.testing.assert_array_equal(a.p, b.p)
    assert a.n_deadlock_active == b.n_deadlock_active > 0
