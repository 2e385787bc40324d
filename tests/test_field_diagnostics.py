"""scripts/field_feasibility.py (one-at-a-time orders) and scripts/hmin_diagnose.py (the pair of
the worst h_min) on hand-built cases."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))

from field_feasibility import count_orders  # noqa: E402
from hmin_diagnose import pair_minimum  # noqa: E402

from cbf_marl.params import ArenaParams  # noqa: E402

P = ArenaParams(n_agents=2)
R0, R_0 = P.arena_radius, P.agent_radius
RC = R0 - R_0 - 2.5  # the centre line of a one-lane ring around a central obstacle
# the ring, closed at 180 degrees by a second obstacle: a C-shaped corridor
C_CORRIDOR = np.array([[0.0, 0.0, RC - 2.5 - R_0], [-RC, 0.0, 1.0]])


def at(deg: float) -> np.ndarray:
    return RC * np.array([np.cos(np.radians(deg)), np.sin(np.radians(deg))])


def test_an_agent_parked_on_anothers_only_way_leaves_one_order_of_two():
    # agent 1 goes 90 -> -90 degrees through 0 (the only way); agent 0 parks at 0
    starts, goals = np.array([at(45), at(90)]), np.array([at(0), at(-90)])
    frac, first = count_orders(starts, goals, C_CORRIDOR, P, 0.1)
    assert frac == 0.5 and first == [0, 1]
    # agent 0 parks on the other arm, off agent 1's way: both orders work
    starts, goals = np.array([at(135), at(90)]), np.array([at(150), at(-90)])
    assert count_orders(starts, goals, C_CORRIDOR, P, 0.1)[0] == 1.0


def test_the_starts_block_only_when_asked():
    # agent 1 starts on agent 0's only way (at 0 degrees); agent 0 parks on agent 1's way
    starts, goals = np.array([at(45), at(0)]), np.array([at(-45), at(-120)])
    frac, first = count_orders(starts, goals, C_CORRIDOR, P, 0.1)
    assert first == [0, 1] and frac == 0.5  # 1 then 0 only: 0 parked at -45 closes 1's way
    frac, first = count_orders(starts, goals, C_CORRIDOR, P, 0.1, starts_block=True)
    assert first == [1] and frac == 0.5  # 0 cannot start: 1 stands on its way


def test_pair_minimum_finds_the_closest_pair_and_its_time():
    T, n = 5, 3
    p = np.zeros((T, n, 2))
    p[:, 0] = [0.0, 0.0]
    p[:, 1] = np.column_stack([10.0 - np.arange(T), np.zeros(T)])  # approaches, closest at t=4
    p[:, 2] = [0.0, 30.0]
    t, i, j, h = pair_minimum(p, 1.0)
    assert (t, i, j) == (4, 0, 1)
    assert h[4] == 6.0**2 - 4.0 and h[0] == 100.0 - 4.0


def test_a_start_on_the_wall_limit_is_joined_to_the_grid():
    # |p| = R0 - r0 exactly, at 1 degree: its nearest grid cell lies just outside the free disc
    rim = (R0 - R_0) * np.array([np.cos(np.radians(1.0)), np.sin(np.radians(1.0))])
    starts = np.array([rim, [-5.0, 0.0]])
    goals = np.array([[0.0, 5.0], [-5.0, -5.0]])
    frac, first = count_orders(starts, goals, np.zeros((0, 3)), P, 0.1)
    assert frac == 1.0 and first == [0, 1]
