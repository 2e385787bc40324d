"""The vectorised primal-dual active set (cbf_marl.qp_batch) and the batched filters' "pdas" path:
the KKT conditions, the same optimum as DAQP and Clarabel, the infeasible fallback."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cbf_marl import qp, qp_batch
from cbf_marl.params import ArenaParams
from cbf_marl.policies import POLICIES, make_policy
from cbf_marl.policies.base import LEAST_INFEASIBLE, NOMINAL, QP
from cbf_marl.policies.batch import batch_filter
from cbf_marl.policies.batch_base import pair_differences
from cbf_marl.qp import solve, solve_stack
from cbf_marl.qp_batch import KKT_TOL, solve_batch, solve_stack_pdas
from cbf_marl.scenarios import sample_trials

PRM = ArenaParams()


def random_qps(rng: np.random.Generator, K: int, m: int, nz: int, T: int | None = None):
    """K feasible QPs sharing a diagonal H: lb = A z0 - slack with slack >= 0 (many rows tight,
    some violated at the unconstrained optimum)."""
    hd = np.concatenate([np.ones(nz - 1), [1000.0]])
    T = K if T is None else T
    A = rng.normal(size=(T, m, nz))
    item = rng.integers(0, T, K) if T != K else None
    Ak = A if item is None else A[item]
    z0 = rng.normal(size=(K, nz))
    slack = np.where(rng.random((K, m)) < 0.5, 0.0, rng.exponential(1.0, (K, m)))
    lb = np.einsum("kmn,kn->km", Ak, z0) - slack
    f = rng.normal(scale=3.0, size=(K, nz))
    return hd, f, A, lb, item, Ak


def assert_kkt(hd, f, Ak, lb, X, lam):  # noqa: ANN001
    """The KKT conditions of min 1/2 z'diag(hd)z + f'z s.t. A z >= lb at (X, lam), per item."""
    r = np.einsum("kmn,kn->km", Ak, X) - lb
    scale = 1.0 + np.abs(lb)
    grad = hd * X + f - np.einsum("kmn,km->kn", Ak, lam)  # stationarity
    assert np.abs(grad).max(initial=0.0) <= 1e-8 * (1.0 + np.abs(f).max(initial=0.0))
    assert (lam >= -KKT_TOL * (1.0 + lam.max(initial=0.0))).all()  # dual feasibility
    assert (r >= -KKT_TOL * scale).all()  # primal feasibility
    assert (np.abs(lam * r) <= 1e-8 * scale * (1.0 + lam)).all()  # complementarity


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 10**6),
    m=st.integers(1, 15),
    nz=st.integers(2, 15),
    K=st.integers(1, 60),
    shared=st.booleans(),
)
def test_solve_batch_meets_kkt_and_daqp_optimum(seed, m, nz, K, shared):
    rng = np.random.default_rng(seed)
    hd, f, A, lb, item, Ak = random_qps(rng, K, m, nz, max(1, K // 4) if shared else None)
    sol = solve_batch(hd, f, A, lb, item)
    found = sol.found
    assert_kkt(hd, f[found], Ak[found], lb[found], sol.X[found], sol.lam[found])
    ok, Xd = solve_stack(np.diag(hd), f, Ak, lb)
    assert ok.all()  # feasible by construction
    assert np.allclose(sol.X[found], Xd[found], atol=1e-6, rtol=1e-6)
    # solve_stack_pdas answers the rest through DAQP: every item, the same optimum
    okp, Xp = solve_stack_pdas(np.diag(hd), f, A, lb, item=item)
    assert okp.all()
    assert np.allclose(Xp, Xd, atol=1e-6, rtol=1e-6)


def test_solve_batch_answers_most_small_qps_itself_and_agrees_with_clarabel():
    rng = np.random.default_rng(3)
    hd, f, A, lb, item, Ak = random_qps(rng, 200, 6, 4)
    sol = solve_batch(hd, f, A, lb, item, max_active=6, max_iter=20, min_batch=0)
    assert sol.found.mean() > 0.9  # not a DAQP wrapper in disguise
    assert sol.iterations[sol.found].min() >= 1
    H = np.diag(hd)
    for k in np.flatnonzero(sol.found)[:20]:
        ref = solve(H, f[k], Ak[k], lb[k], "clarabel")
        assert ref.found and np.allclose(sol.X[k], ref.x, atol=1e-6)


def test_solve_batch_gives_up_on_infeasible_items_and_solves_duplicate_rows():
    A = np.array([[[1.0, 0.0], [-1.0, 0.0]], [[1.0, 0.0], [1.0, 0.0]]])  # 2nd: duplicate rows
    lb = np.array([[1.0, 1.0], [1.0, 1.0]])  # x >= 1 and -x >= 1: infeasible
    f = np.zeros((2, 2))
    sol = solve_batch(np.ones(2), f, A, lb, min_batch=0)
    assert not sol.found[0] and not sol.X[0].any()  # infeasible: left to DAQP and the fallback
    # both duplicates violated at z*: G_SS singular for the primal-dual guess; Lawson-Hanson
    # takes one row at a time and stops with one multiplier, the other row tight
    assert sol.found[1] and np.allclose(sol.X[1], [1.0, 0.0])
    assert np.count_nonzero(sol.lam[1]) == 1
    ok, X = solve_stack_pdas(np.eye(2), f, A, lb)
    assert list(ok) == [False, True] and np.allclose(X[1], [1.0, 0.0])


def _rollout_states(B: int, steps: int, seed: int):
    """(p, v, a_prev, u_nom, k) of B arenas under random actions in +-10, shielded by DF (the
    loosest filter: agents get close and leave the disc)."""
    sc = sample_trials(B, seed, PRM)
    p = np.stack([s.starts for s in sc]).astype(float)
    v = np.zeros_like(p)
    a = np.zeros_like(p)
    rng = np.random.default_rng(seed)
    bf = batch_filter(make_policy("df", PRM), 5)
    bf.reset(B)
    out = []
    for k in range(steps):
        u0 = rng.uniform(-10.0, 10.0, p.shape)
        out.append((p, v, a, u0, k))
        X, xx = pair_differences(p, v)
        u = np.clip(bf.step(p, v, a, u0, k, X, xx).u, -10.0, 10.0)
        p, v, a = p + PRM.dt * v + 0.5 * PRM.dt**2 * u, v + PRM.dt * u, u
    return out


STATES = _rollout_states(64, 40, 0)


@pytest.mark.parametrize("policy", list(POLICIES))
def test_pdas_path_gives_the_loop_paths_controls_to_solver_tolerance(policy):
    loop = batch_filter(make_policy(policy, PRM), 5)
    fast = batch_filter(make_policy(policy, PRM), 5, batch_solver="pdas")
    assert loop.batch_solver == "loop" and fast.batch_solver == "pdas"
    loop.reset(64)
    fast.reset(64)
    n_qp = 0
    for p, v, a, u0, k in STATES:
        X, xx = pair_differences(p, v)
        ref = loop.step(p, v, a, u0, k, X, xx)
        got = fast.step(p, v, a, u0, k, X, xx)
        assert np.array_equal(ref.status, got.status)
        assert np.array_equal(ref.infeasible, got.infeasible)
        assert np.allclose(got.u, ref.u, atol=1e-6, rtol=1e-6)
        assert np.allclose(got.wall_slack, ref.wall_slack, atol=1e-6, rtol=1e-6)
        n_qp += int(np.count_nonzero(ref.status == QP))
    assert n_qp > 100  # the states do ask for QPs


def test_pdas_path_keeps_the_infeasible_fallback():
    """Host 0 between two overlapping, approaching neighbours on the x axis: its DF rows ask
    u_x <= -c and u_x >= c (infeasible): the least-infeasible point, flagged, as in the loop."""
    p = np.array([[[0.0, 0.0], [3.0, 0.0], [-3.0, 0.0], [0.0, 8.0], [0.0, -8.0]]])
    v = np.array([[[0.0, 0.0], [-4.0, 0.0], [4.0, 0.0], [0.0, 0.0], [0.0, 0.0]]])
    u0 = np.zeros((1, 5, 2))
    X, xx = pair_differences(p, v)
    res = {}
    for bs in ("loop", "pdas"):
        bf = batch_filter(make_policy("df", PRM), 5, batch_solver=bs)
        bf.reset(1)
        res[bs] = bf.step(p, v, u0, u0, 0, X, xx)
    assert res["loop"].status[0, 0] == LEAST_INFEASIBLE and res["loop"].infeasible[0, 0]
    for f in ("status", "infeasible"):
        assert np.array_equal(getattr(res["loop"], f), getattr(res["pdas"], f))
    # host 0: the per-trial fallback on the same arrays, the same floats; 1 and 2 solve QPs
    assert np.array_equal(res["loop"].u[0, 0], res["pdas"].u[0, 0])
    assert (res["pdas"].status[0, 1:3] == QP).all() and (res["pdas"].status[0, 3:] == NOMINAL).all()
    assert np.allclose(res["loop"].u, res["pdas"].u, atol=1e-9)


def test_unknown_batch_solver_names_the_parameter():
    with pytest.raises(ValueError, match="batch_solver must be one of loop, pdas"):
        batch_filter(make_policy("pcca", PRM), 5, batch_solver="fast")


@pytest.mark.parametrize("shield", ["pcca", "centralized", "df"])
def test_vector_env_pdas_shield_tracks_the_exact_one(shield):
    from cbf_marl import arena_rl_v0, arena_v0

    envs = {bs: arena_v0.vector_env(16, shield=shield, batch_solver=bs) for bs in ("loop", "pdas")}
    assert envs["pdas"].shield.bf.batch_solver == "pdas"
    out = {bs: [e.reset(seed=3)[0]] for bs, e in envs.items()}
    rng = np.random.default_rng(0)
    statuses = []
    for _ in range(25):
        act = rng.uniform(-10.0, 10.0, (16, 5, 2))
        for bs, e in envs.items():
            obs, rew, term, trunc, info = e.step(act)
            out[bs].append(obs)
            statuses.append(info["filter_status"])
        assert np.array_equal(statuses[-1], statuses[-2])
        assert np.allclose(out["pdas"][-1], out["loop"][-1], atol=1e-5)
    assert any((s == QP).any() for s in statuses)
    with pytest.raises(ValueError, match="batch_solver must be one of"):
        arena_v0.vector_env(2, shield=shield, batch_solver="daqp")
    rl = arena_rl_v0.vector_env(2, shield=shield, batch_solver="pdas")
    assert rl.shield.bf.batch_solver == "pdas"


def _flaky(H, f, A, lb):  # noqa: ANN001, ANN202
    """DAQP, except that it "fails" on a deterministic third of the problems (by their data)."""
    if int(abs(float(np.sum(lb))) * 1e3) % 3 == 0:
        return qp.Solution(None, "failed: test")
    return qp._solve_daqp(H, f, A, lb)


@pytest.mark.parametrize("policy", list(POLICIES))
def test_pdas_leftovers_go_to_the_filters_solver_and_fallback(policy, monkeypatch):
    """With the vectorised solver answering nothing, every QP goes to the filter's own solver
    (here one that fails a third of them) and on to the filter's fallback: the loop path's
    statuses and flags, least-infeasible and braking included, and its controls (bit for bit
    where the QP arrays are the loop's; PCCA's bounds come from a grouped product, round-off
    apart)."""
    monkeypatch.setitem(qp.SOLVERS, "flaky", _flaky)
    monkeypatch.setattr(qp_batch, "solve_batch", _answers_nothing)
    loop = batch_filter(make_policy(policy, PRM, solver="flaky"), 5)
    fast = batch_filter(make_policy(policy, PRM, solver="flaky"), 5, batch_solver="pdas")
    loop.reset(64)
    fast.reset(64)
    n_li = 0
    for p, v, a, u0, k in STATES[:15]:
        X, xx = pair_differences(p, v)
        ref = loop.step(p, v, a, u0, k, X, xx)
        got = fast.step(p, v, a, u0, k, X, xx)
        assert np.array_equal(ref.status, got.status)
        assert np.array_equal(ref.infeasible, got.infeasible)
        for name in ("u", "wall_slack", "violation"):
            assert np.allclose(getattr(ref, name), getattr(got, name), atol=1e-9), name
        n_li += int(np.count_nonzero(ref.status >= LEAST_INFEASIBLE))
    assert n_li > 0  # the fallbacks ran


def _answers_nothing(hd, f, A, lb, item=None, **kw):  # noqa: ANN001, ANN202
    K, nz = f.shape
    z = np.zeros(K, dtype=np.int64)
    return qp_batch.BatchSolution(np.zeros(K, bool), np.zeros((K, nz)), np.zeros(lb.shape), z)
