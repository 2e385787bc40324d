"""Start/goal sampling and Scenario validation (paper Sec. V)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cbf_marl.params import ArenaParams, scaled_arena_radius
from cbf_marl.scenarios import Scenario, check_fits, sample_scenario, sample_trials

PARAMS = ArenaParams()


def assert_feasible(sc: Scenario, params: ArenaParams) -> None:
    R, d = params.wall_radius, 2 * params.agent_radius
    for pts in (sc.starts, sc.goals):
        assert np.all(np.linalg.norm(pts, axis=1) <= R + 1e-12)
        n = len(pts)
        for i in range(n):
            for j in range(i + 1, n):
                assert np.linalg.norm(pts[i] - pts[j]) >= d
    np.testing.assert_array_equal(sc.velocities, 0.0)


def test_sampler_never_overlaps_and_stays_inside():
    for seed in range(300):
        sc = sample_scenario(seed, PARAMS)
        assert sc.starts.shape == (5, 2)
        assert_feasible(sc, PARAMS)
        sc.validate(PARAMS)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(1, 6),
    method=st.sampled_from(["joint", "sequential"]),
)
def test_sampler_feasible_property(seed, n, method):
    params = ArenaParams(n_agents=n)
    sc = sample_scenario(np.random.default_rng(seed), params, method=method)
    assert sc.n_agents == n
    assert_feasible(sc, params)


def test_crowded_arena_sequential():
    R0 = scaled_arena_radius(12)
    params = ArenaParams(n_agents=12, arena_radius=R0)
    for seed in range(5):
        assert_feasible(sample_scenario(seed, params), params)


def test_same_seed_same_scenario():
    a, b = sample_scenario(11, PARAMS), sample_scenario(11, PARAMS)
    np.testing.assert_array_equal(a.starts, b.starts)
    np.testing.assert_array_equal(a.goals, b.goals)
    c = sample_scenario(12, PARAMS)
    assert not np.array_equal(a.starts, c.starts)
    g1, g2 = np.random.default_rng(5), np.random.default_rng(5)
    np.testing.assert_array_equal(sample_scenario(g1).goals, sample_scenario(g2).goals)


def test_sample_trials_prefix_stable():
    long = sample_trials(8, seed=3)
    short = sample_trials(3, seed=3)
    assert len(long) == 8 and len(short) == 3
    for a, b in zip(short, long[:3], strict=True):
        np.testing.assert_array_equal(a.starts, b.starts)
        np.testing.assert_array_equal(a.goals, b.goals)
    other = sample_trials(3, seed=4)
    assert not np.array_equal(other[0].starts, short[0].starts)
    # trials differ from each other
    assert not np.array_equal(long[0].starts, long[1].starts)
    assert sample_trials(0) == []
    with pytest.raises(ValueError, match="n_trials"):
        sample_trials(-1)


def test_too_many_agents_raise_naming_n_agents():
    with pytest.raises(ValueError, match="n_agents=40"):
        sample_scenario(0, ArenaParams(n_agents=40))
    with pytest.raises(ValueError, match="n_agents"):
        check_fits(40, PARAMS)
    check_fits(5, PARAMS)
    with pytest.raises(ValueError, match="n_agents"):
        check_fits(0, PARAMS)


def test_bad_method_and_attempts():
    with pytest.raises(ValueError, match="method"):
        sample_scenario(0, PARAMS, method="grid")
    with pytest.raises(ValueError, match="max_attempts"):
        sample_scenario(0, PARAMS, max_attempts=0)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"starts": np.zeros((5, 3)), "goals": np.zeros((5, 3))}, "starts must have shape"),
        ({"starts": np.zeros(10), "goals": np.zeros(10)}, "starts must have shape"),
        ({"starts": np.zeros((0, 2)), "goals": np.zeros((0, 2))}, "starts must have shape"),
        ({"starts": np.zeros((5, 2)), "goals": np.zeros((4, 2))}, "goals must have the same"),
        (
            {"starts": np.zeros((2, 2)), "goals": np.zeros((2, 2)), "velocities": np.zeros(2)},
            "velocities must have shape",
        ),
        ({"starts": [[np.nan, 0.0]], "goals": [[0.0, 0.0]]}, "starts must be finite"),
        ({"starts": [[0.0, 0.0]], "goals": [[np.inf, 0.0]]}, "goals must be finite"),
        (
            {"starts": [[0.0, 0.0]], "goals": [[0.0, 0.0]], "velocities": [[np.nan, 0]]},
            "velocities must be finite",
        ),
    ],
)
def test_bad_scenarios_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Scenario(**kwargs)


def test_scenario_arrays_are_read_only_copies():
    starts = np.array([[0.0, 0.0], [5.0, 0.0]])
    sc = Scenario(starts, starts)
    starts[0, 0] = 1.0
    assert sc.starts[0, 0] == 0.0
    with pytest.raises(ValueError):
        sc.starts[0, 0] = 2.0


def test_validate_catches_overlap_and_outside():
    ok = Scenario([[0.0, 0.0], [4.0, 0.0]], [[-9.0, 0.0], [0.0, 9.0]])
    assert ok.validate(PARAMS) is ok  # touching (distance 2 r0) and on the rim are allowed
    with pytest.raises(ValueError, match="starts: agents 0 and 1 overlap"):
        Scenario([[0.0, 0.0], [3.9, 0.0]], [[-5.0, 0.0], [5.0, 0.0]]).validate(PARAMS)
    with pytest.raises(ValueError, match="goals: agents 0 and 1 overlap"):
        Scenario([[-5.0, 0.0], [5.0, 0.0]], [[0.0, 0.0], [0.0, 1.0]]).validate(PARAMS)
    with pytest.raises(ValueError, match=r"goals: agents \[1\] are not fully inside"):
        Scenario([[-5.0, 0.0], [5.0, 0.0]], [[0.0, 0.0], [9.01, 0.0]]).validate(PARAMS)
    with pytest.raises(ValueError, match="starts.*not fully inside"):
        Scenario([[6.5, 6.5]], [[0.0, 0.0]]).validate(PARAMS)
