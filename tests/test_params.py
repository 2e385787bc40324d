"""ArenaParams: validation names the field; derived values follow the fields."""

from __future__ import annotations

import dataclasses
import math

import pytest

from cbf_marl.params import ArenaParams, scaled_arena_radius

FIELDS = [f.name for f in dataclasses.fields(ArenaParams)]
POSITIVE = [
    "agent_radius",
    "arena_radius",
    "dt",
    "horizon",
    "l0",
    "l1",
    "lqr_q",
    "lqr_r",
    "goal_pos_tol",
    "goal_vel_tol",
    "wall_weight",
    "max_accel",
    "lqr_max_speed",
    "lqr_qv",
]
#: fields whose default is inf ("no bound"): +inf is valid there
MAY_BE_INF = ["lqr_max_speed"]
#: fields whose default is None ("the same as another field"): None is valid there
MAY_BE_NONE = ["lqr_qv"]


@pytest.mark.parametrize("name", FIELDS)
@pytest.mark.parametrize("bad", ["3", None, True, float("nan"), float("inf"), [1.0]])
def test_non_numbers_raise_naming_the_field(name, bad):
    if name in MAY_BE_INF and bad == float("inf"):
        assert getattr(ArenaParams(**{name: bad}), name) == math.inf
        bad = -math.inf
    if name in MAY_BE_NONE and bad is None:
        assert getattr(ArenaParams(**{name: bad}), name) is None
        return
    with pytest.raises(ValueError, match=name):
        ArenaParams(**{name: bad})


@pytest.mark.parametrize("name", POSITIVE)
@pytest.mark.parametrize("bad", [0.0, -1.0])
def test_non_positive_raise_naming_the_field(name, bad):
    with pytest.raises(ValueError, match=name):
        ArenaParams(**{name: bad})


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"n_agents": 0}, "n_agents"),
        ({"n_agents": -3}, "n_agents"),
        ({"n_agents": 2.0}, "n_agents"),
        ({"barrier_margin": -0.1}, "barrier_margin"),
        ({"arena_radius": 2.0}, "arena_radius"),
        ({"agent_radius": 12.0}, "arena_radius"),
        ({"l0": 7.0}, "l1"),
        ({"l1": 4.0}, "l1"),
        ({"dt": 200.0}, "dt"),
    ],
)
def test_inconsistent_values_raise_naming_the_field(kwargs, name):
    with pytest.raises(ValueError, match=name):
        ArenaParams(**kwargs)


def test_every_field_has_a_failing_check():
    # each field appears in at least one of the parametrizations above
    checked = set(POSITIVE) | {"n_agents", "barrier_margin"}
    assert checked == set(FIELDS)


def test_paper_defaults_and_derived_values():
    p = ArenaParams()
    assert (p.n_agents, p.agent_radius, p.arena_radius, p.dt) == (5, 2.0, 11.0, 0.05)
    assert (p.l0, p.l1, p.lqr_q, p.lqr_r) == (6.0, 5.0, 0.2, 1.0)
    assert p.lambda1 == pytest.approx(3.0) and p.lambda2 == pytest.approx(2.0)
    assert p.lambda1 + p.lambda2 == pytest.approx(p.l1)
    assert p.lambda1 * p.lambda2 == pytest.approx(p.l0)
    assert p.max_cycles == 2000
    assert p.r_sq == 16.0 and p.r == 4.0 and p.true_r_sq == 16.0
    assert p.wall_radius == 9.0


def test_derived_values_follow_overrides():
    p = dataclasses.replace(ArenaParams(), barrier_margin=0.5, dt=0.01, agent_radius=1.0)
    assert p.r_sq == pytest.approx(4.0 + 0.5)
    assert p.r == pytest.approx(math.sqrt(4.5))
    assert p.true_r_sq == 4.0  # h_min is reported against the true size
    assert p.max_cycles == 10_000
    assert p.wall_radius == 10.0
    q = ArenaParams(l0=4.0, l1=4.0)  # double root
    assert q.lambda1 == q.lambda2 == pytest.approx(2.0)


def test_params_are_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        ArenaParams().dt = 0.1  # type: ignore[misc]


def test_scaled_arena_radius():
    assert scaled_arena_radius(5) == 11.0
    assert scaled_arena_radius(3) == 11.0
    R20 = scaled_arena_radius(20)
    assert (R20 - 2.0) ** 2 / 20 == pytest.approx(9.0**2 / 5)
    with pytest.raises(ValueError, match="n_agents"):
        scaled_arena_radius(0)
