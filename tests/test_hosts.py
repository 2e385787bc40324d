"""Every CCS2/PCCA host solved together (policies/hosts.py) = the per-host loop, exactly."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cbf_marl.barriers import ObstacleTerms, WallTerms, obstacle_terms, pair_terms, wall_terms
from cbf_marl.dynamics import step as zoh_step
from cbf_marl.neighbors import neighbour_lists
from cbf_marl.params import ArenaParams
from cbf_marl.params import scaled_arena_radius as _scaled
from cbf_marl.policies import PublicState, make_policy
from cbf_marl.policies import hosts as hosts_mod
from cbf_marl.policies.base import NOMINAL, QP
from cbf_marl.policies.hostrows import host_layout, host_values
from cbf_marl.policies.hosts import HostWarm, solve_hosts
from cbf_marl.policies.joint import joint_rows
from cbf_marl.policies.nominal import LQR
from cbf_marl.policies.rows import solve_rows
from cbf_marl.qp import get_backend
from cbf_marl.scenarios import sample_trials

DAQP = get_backend("daqp")
OBSTACLES = np.array([[0.0, 0.0, 1.5], [5.0, -3.0, 1.0]])


def crowd(seed: int, n: int):
    """n agents at the paper's density, random velocities (overlaps allowed)."""
    rng = np.random.default_rng(seed)
    prm = ArenaParams(n_agents=n, arena_radius=_scaled(n))
    rad = prm.wall_radius * np.sqrt(rng.random(n))
    th = 2 * np.pi * rng.random(n)
    p = np.stack([rad * np.cos(th), rad * np.sin(th)], 1)
    return prm, p, rng.normal(0, 3.0, (n, 2)), rng


def rows_of_every_host(prm, p, v, radius, others_wall, obstacles):
    wall = wall_terms(p, v, prm.wall_radius, prm.l0, prm.l1)
    ob = None
    if obstacles:
        ob = obstacle_terms(p, v, OBSTACLES, prm.agent_radius, prm.l0, prm.l1)
    nbl = None if math.isinf(radius) else neighbour_lists(p, radius)
    M = 0 if ob is None else ob.a.shape[1]
    L = host_layout(p.shape[0], nbl, others_wall, M, prm.wall_weight)
    return host_values(L, p, v, wall, ob, prm.r_sq, prm.l0, prm.l1, nbl is None), wall, ob, nbl


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 10**6),
    n=st.integers(2, 24),
    radius=st.sampled_from([6.0, 12.0, math.inf]),
    others_wall=st.booleans(),
    obstacles=st.booleans(),
)
def test_every_host_solved_together_is_each_host_alone(seed, n, radius, others_wall, obstacles):
    """Host h's slice of HostRows is, bit for bit, the JointRows its per-host loop builds
    (joint_rows over its neighbours), and solve_hosts gives each host solve_rows' answer:
    the same status, z and slack to the solver's tolerance."""
    prm, p, v, rng = crowd(seed, n)
    R, wall, ob, nbl = rows_of_every_host(prm, p, v, radius, others_wall, obstacles)
    E = R.ent_agent.size
    zref, c = rng.normal(0, 3, (E, 2)), rng.normal(0, 1, (E, 2))
    cw = c if seed % 2 else rng.normal(0, 1, (E, 2))
    out = solve_hosts(R, zref, c, cw, "daqp", HostWarm())
    for h in range(n):
        nb = np.arange(n) if nbl is None else nbl[h]
        s = slice(R.ent_start[h], R.ent_start[h + 1])
        np.testing.assert_array_equal(R.ent_agent[s], nb)
        walls = np.arange(nb.size) if others_wall else np.array([np.searchsorted(nb, h)])
        o = None if ob is None else ObstacleTerms(ob.h[nb], ob.a[nb], ob.b[nb])
        want = joint_rows(
            pair_terms(p[nb], v[nb], prm.r_sq, prm.l0, prm.l1),
            WallTerms(wall.h[nb], wall.a[nb], wall.b[nb]),
            walls,
            prm.wall_weight,
            nb.size,
            o,
        )
        got = R.host_rows(h)
        for field in want._fields:
            np.testing.assert_array_equal(getattr(got, field), getattr(want, field))
        z, slack, status, _, _ = solve_rows(want, zref[s], c[s], cw[s], DAQP, "daqp")
        assert out.status[h] == status
        if status in (NOMINAL, QP):
            np.testing.assert_allclose(out.z[s], z, atol=1e-7)
            np.testing.assert_allclose(out.slack[s], slack, atol=1e-7)


def closed_loop(policy, n, radius, steps, joint=True, seed=4, monkeypatch=None):
    """Controls (and a few PCCA predictions) along one closed-loop LQR trial."""
    prm = ArenaParams(n_agents=n, arena_radius=_scaled(n))
    (sc,) = sample_trials(1, seed=seed, params=prm, n_agents=n)
    opts = {} if math.isinf(radius) else {"sensing_radius": radius}
    f = make_policy(policy, prm, **opts)
    if not joint:
        f.joint_ok = lambda: False  # the per-host loop (LocalObservation, solve_rows)
    f.reset(n)
    nom = LQR(prm)
    nom.reset(sc.goals)
    p, v, a = sc.starts.copy(), np.zeros((n, 2)), np.zeros((n, 2))
    us, statuses, preds = [], [], []
    for k in range(steps):
        res = f(PublicState(p, v, a, k), nom(p, v, a))
        us.append(res.u.copy())
        statuses.append(res.status.copy())
        if hasattr(f.agents[0], "prediction"):
            preds.append(np.array([f.agents[i].prediction(j) for i, j in ((0, 1), (3, n - 1))]))
        p, v = zoh_step(p, v, res.u, prm.dt)
        a = res.u
    return np.array(us), np.array(statuses), np.array(preds), f


@pytest.mark.parametrize(
    "policy, radius",
    [("pcca", math.inf), ("pcca_lpf", math.inf), ("ccs2", math.inf), ("pcca", 8.0), ("ccs2", 8.0)],
)
def test_joint_path_matches_the_per_host_loop_along_a_trial(policy, radius, monkeypatch):
    """The filter solving every host together applies the per-host loop's controls (and PCCA
    hosts hold the same predictions) along a closed-loop trial at N = 16 (the row path)."""
    calls = []
    real = hosts_mod.solve_hosts
    monkeypatch.setattr(
        "cbf_marl.policies.joint.solve_hosts", lambda *a: calls.append(1) or real(*a)
    )
    u, status, pred, f = closed_loop(policy, 16, radius, 50)
    assert len(calls) == 50  # the joint path ran (and the reference below did not)
    assert f._warm.scratch[0].size and not f._warm.scratch[0].any()  # left zero after use
    u_ref, status_ref, pred_ref, _ = closed_loop(policy, 16, radius, 50, joint=False)
    assert len(calls) == 50
    np.testing.assert_allclose(u, u_ref, atol=1e-6)
    np.testing.assert_array_equal(status, status_ref)
    assert np.count_nonzero(status == QP) > 50  # QPs were solved, not only nominal passes
    if pred.size:
        np.testing.assert_allclose(pred, pred_ref, atol=1e-6)


def test_least_infeasible_fallback_is_the_per_host_one(monkeypatch):
    """A host whose reduced QP fails goes to solve_rows on its full problem: with every DAQP
    call of the joint path failing, the controls are still the per-host loop's."""
    monkeypatch.setattr(hosts_mod, "solve_daqp_warm", lambda *a: (None, None))
    u, status, _, _ = closed_loop("pcca", 16, 8.0, 20)
    u_ref, status_ref, _, _ = closed_loop("pcca", 16, 8.0, 20, joint=False)
    np.testing.assert_allclose(u, u_ref, atol=1e-6)
    np.testing.assert_array_equal(status, status_ref)


@pytest.mark.parametrize("policy", ["pcca", "ccs2"])
@pytest.mark.parametrize("radius", [math.inf, 8.0])
def test_joint_path_never_reads_others_nominal(policy, radius):
    """On the joint path too, changing agent j's nominal changes no other agent's control."""
    n = 16
    prm, p, v, rng = crowd(7, n)
    p *= 0.5  # crowded: most hosts solve a QP
    s0 = PublicState(p, v, rng.normal(0, 2, (n, 2)), 0)
    s1 = s0._replace(step=1)
    u0a, u0b = rng.normal(0, 4, (n, 2)), rng.normal(0, 4, (n, 2))
    opts = {} if math.isinf(radius) else {"sensing_radius": radius}

    def run(u_last):
        f = make_policy(policy, prm, **opts)
        f.reset(n)
        f(s0, u0a)  # PCCA: memory from a first sample
        return f(s1, u_last)

    ref = run(u0b)
    assert np.count_nonzero(ref.status == QP) > n // 2
    for j in (0, 5, n - 1):
        u = u0b.copy()
        u[j] += rng.normal(0, 10, 2)
        others = np.arange(n) != j
        np.testing.assert_array_equal(run(u).u[others], ref.u[others])
