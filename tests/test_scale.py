"""Scale: exact shortcuts (blocks, constraint generation, screening) and the sensing radius."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cbf_marl.barriers import pair_index, pair_terms, wall_terms
from cbf_marl.neighbors import check_sensing_radius, neighbour_lists, radius_pairs
from cbf_marl.params import ArenaParams
from cbf_marl.params import scaled_arena_radius as _scaled
from cbf_marl.policies import POLICIES, PublicState, make_policy
from cbf_marl.policies import rows as rows_mod
from cbf_marl.policies.base import NOMINAL, QP
from cbf_marl.policies.joint import joint_rows
from cbf_marl.policies.rows import _block_qp, solve_rows
from cbf_marl.qp import get_backend

DAQP = get_backend("daqp")
BLOCK_MIN = rows_mod.BLOCK_MIN_AGENTS
SPARSE_MIN = rows_mod.SPARSE_MIN_AGENTS


def crowd(seed: int, n: int, vscale: float = 3.0, spread: float = 1.0):
    """n agents at the paper's density (scaled arena), random velocities; overlaps allowed."""
    rng = np.random.default_rng(seed)
    prm = ArenaParams(n_agents=n, arena_radius=_scaled(n))
    R = prm.wall_radius * spread
    rad = R * np.sqrt(rng.random(n))
    th = 2 * np.pi * rng.random(n)
    p = np.stack([rad * np.cos(th), rad * np.sin(th)], 1)
    v = rng.normal(0, vscale, (n, 2))
    return prm, PublicState(p, v, rng.normal(0, 3, (n, 2)), 1), rng.normal(0, 6, (n, 2))


def monolithic(rows, zref, c, cw):
    """The whole joint QP as one dense DAQP problem (the reference for blocks)."""
    lbp = -rows.pair_a - np.sum(rows.pair_b * (c[rows.pair_i] - c[rows.pair_j]), 1)
    lba = -rows.agent_a - np.sum(rows.agent_b * cw[rows.agent_j], 1)
    H, f, A, lb, _, _ = _block_qp(
        rows,
        np.arange(rows.n),
        np.arange(rows.pair_i.size),
        np.arange(rows.agent_j.size),
        zref,
        lbp,
        lba,
    )
    sol = DAQP(H, f, A, lb)
    return None if not sol.found else sol.x[: 2 * rows.n].reshape(-1, 2)


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 10**6),
    n=st.integers(6, 30),
    radius=st.sampled_from([8.0, 15.0, math.inf]),
    sparse=st.booleans(),
)
def test_blocks_and_constraint_generation_match_the_monolithic_qp(seed, n, radius, sparse):
    # pytest's monkeypatch (a context: hypothesis runs many examples in one test call), so the
    # module globals are restored whatever the example does
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(rows_mod, "BLOCK_MIN_AGENTS", 2)  # split every reduced QP into its blocks
        # sparse: every block of 2 agents or more to the sparse solver (Clarabel + polish)
        mp.setattr(rows_mod, "SPARSE_MIN_AGENTS", 2 if sparse else SPARSE_MIN)
        prm, s, u0 = crowd(seed, n)
        sel = None if math.isinf(radius) else radius_pairs(s.p, radius)
        pairs = pair_terms(s.p, s.v, prm.r_sq, prm.l0, prm.l1, sel)
        wall = wall_terms(s.p, s.v, prm.wall_radius, prm.l0, prm.l1)
        rows = joint_rows(pairs, wall, np.arange(n), prm.wall_weight)
        c = np.random.default_rng(seed + 1).normal(0, 1, (n, 2))
        z, _, status, _, _ = solve_rows(rows, u0, c, c, DAQP, "daqp")
        ref = monolithic(rows, u0, c, c)
    assert rows_mod.BLOCK_MIN_AGENTS == BLOCK_MIN and rows_mod.SPARSE_MIN_AGENTS == SPARSE_MIN
    if ref is None:  # infeasible: nothing to compare (least-infeasible tested elsewhere)
        return
    assert status in (NOMINAL, QP)
    np.testing.assert_allclose(z, ref, atol=1e-6)


def test_blocks_split_far_apart_groups(monkeypatch):
    """Two far-apart crowds give (at least) two blocks, and the answer is the monolithic one."""
    calls = []
    backend = get_backend("daqp")
    monkeypatch.setattr(rows_mod, "BLOCK_MIN_AGENTS", 2)
    prm, s1, u1 = crowd(1, 8)
    _, s2, u2 = crowd(2, 8)
    p = np.concatenate([s1.p, s2.p + 500.0])
    v = np.concatenate([s1.v, s2.v])
    u0 = np.concatenate([u1, u2])
    pairs = pair_terms(p, v, prm.r_sq, prm.l0, prm.l1, radius_pairs(p, 20.0))
    assert not np.any((pairs.iu < 8) & (pairs.ju >= 8))
    wall = wall_terms(p, v, 1e4, prm.l0, prm.l1)
    rows = joint_rows(pairs, wall, np.arange(16), prm.wall_weight)

    def counting(H, f, A, lb):
        calls.append(A.shape)
        return backend(H, f, A, lb)

    z, _, status, _, _ = solve_rows(rows, u0, 0 * u0, 0 * u0, counting, "daqp")
    assert status == QP
    assert max(c[1] for c in calls) < 2 * 16  # no block holds every agent
    np.testing.assert_allclose(z, monolithic(rows, u0, 0 * u0, 0 * u0), atol=1e-6)


def test_radius_pairs_match_brute_force():
    rng = np.random.default_rng(0)
    p = rng.uniform(-50, 50, (300, 2))
    iu, ju = radius_pairs(p, 9.0)
    ia, ja = pair_index(300)
    d = np.linalg.norm(p[ia] - p[ja], axis=1)
    np.testing.assert_array_equal(iu, ia[d <= 9.0])
    np.testing.assert_array_equal(ju, ja[d <= 9.0])
    nb = neighbour_lists(p, 9.0)
    for i in (0, 17, 299):
        want = np.flatnonzero(np.linalg.norm(p - p[i], axis=1) <= 9.0)
        np.testing.assert_array_equal(nb[i], want)
    assert radius_pairs(p, math.inf)[0] is pair_index(300)[0]


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), "5", True, None])
def test_bad_sensing_radius_rejected(bad):
    with pytest.raises(ValueError, match="sensing_radius"):
        check_sensing_radius(bad)
    with pytest.raises(ValueError, match="sensing_radius"):
        make_policy("pcca", sensing_radius=bad)


@pytest.mark.parametrize("obstacles", [False, True])
@pytest.mark.parametrize("policy", list(POLICIES))
def test_radius_covering_everyone_changes_nothing(policy, obstacles):
    """A finite radius larger than the arena takes the local code path yet gives the same
    controls as the paper's infinite radius (same rows, solved by blocks), obstacles too."""
    prm, s, u0 = crowd(3, 12, vscale=2.0, spread=0.6)
    if obstacles:
        s = s._replace(obstacles=np.array([[0.0, 0.0, 1.5], [5.0, -3.0, 1.0]]))
    out = []
    for r in (math.inf, 1e6):
        f = make_policy(policy, prm, sensing_radius=r)
        f.reset(12)
        f(s._replace(step=0), 0.5 * u0)  # PCCA: a first sample, so its memory is non-trivial
        out.append(f(s, u0))
    np.testing.assert_allclose(out[0].u, out[1].u, atol=1e-6)
    np.testing.assert_array_equal(out[0].infeasible, out[1].infeasible)


@pytest.mark.parametrize("policy", ["df", "dr", "ccs2", "pcca", "centralized"])
def test_agents_outside_the_radius_do_not_matter(policy):
    """Agent 0's control ignores an agent beyond its sensing radius (and, for the
    centralized filter, one that shares no row with agent 0's block)."""
    prm = ArenaParams(n_agents=4, arena_radius=200.0)
    p = np.array([[0.0, 0.0], [0.0, 7.0], [0.0, -7.0], [60.0, 0.0]])
    v = np.array([[2.0, 0.0], [0.0, -1.0], [0.0, 1.0], [-3.0, 0.0]])
    u0 = np.array([[2.0, 0.0], [0.0, -2.0], [0.0, 2.0], [-1.0, 0.0]])
    res = []
    for far in ([60.0, 0.0], [40.0, 3.0]):  # both beyond 10 of agent 0 (and of 1, 2)
        q = p.copy()
        q[3] = far
        f = make_policy(policy, prm, sensing_radius=10.0)
        f.reset(4)
        res.append(f(PublicState(q, v, np.zeros((4, 2)), 0), u0).u[0])
    np.testing.assert_array_equal(res[0], res[1])
    # control: with the infinite radius the far agent at (40, 3) is a row of agent 0
    f = make_policy(policy, prm)
    f.reset(4)
    q = p.copy()
    q[3] = [5.0, 0.5]
    assert not np.allclose(f(PublicState(q, v, np.zeros((4, 2)), 0), u0).u[0], res[0])


def _one_at_a_time(rng, n, params):
    """The sequential sampler as first written: one candidate at a time (the reference)."""
    from cbf_marl.scenarios import _uniform_disc

    d2 = (2.0 * params.agent_radius) ** 2
    pts = np.empty((n, 2))
    for k in range(n):
        while True:
            cand = _uniform_disc(rng, (), params.wall_radius)
            if k == 0 or np.min(np.sum((pts[:k] - cand) ** 2, axis=1)) >= d2:
                pts[k] = cand
                break
    return pts


@pytest.mark.parametrize("n", [9, 50, 300])
def test_fast_sequential_sampler_draws_exactly_the_same(n):
    """Batched draws + grid lookup give the same starts and goals, and leave the generator in
    the same state, as placing one candidate at a time."""
    from cbf_marl.scenarios import _sequential

    prm = ArenaParams(n_agents=n, arena_radius=_scaled(n))
    for seed in range(2):
        r_ref, r_new = np.random.default_rng(seed), np.random.default_rng(seed)
        for _ in range(2):  # starts, then goals from the same generator
            want = _one_at_a_time(r_ref, n, prm)
            got = _sequential(r_new, n, prm, 100_000)
            np.testing.assert_array_equal(got, want)
        assert r_ref.random() == r_new.random()


@pytest.mark.parametrize("n", [2, 5, 17, 60])
def test_pair_differences_by_gather_are_bit_for_bit_the_matrix_product(n):
    """pair_terms/pair_h gather p_i - p_j instead of multiplying by the difference matrix D:
    the same floats (one rounding either way), so the paper's tables cannot move."""
    from cbf_marl.barriers import difference_matrix, pair_h

    rng = np.random.default_rng(n)
    p, v = rng.normal(0, 30, (n, 2)), rng.normal(0, 3, (n, 2))
    X = difference_matrix(n) @ np.concatenate([p, v], axis=1)
    t = pair_terms(p, v, 16.0, 6.0, 5.0)
    np.testing.assert_array_equal(t.b, 2.0 * X[:, :2])
    xx = np.add.reduce(X[:, :2] * X[:, :2], axis=1)
    np.testing.assert_array_equal(t.h, xx - 16.0)
    np.testing.assert_array_equal(pair_h(p, 16.0), xx - 16.0)


@pytest.mark.parametrize("radius", [math.inf, 9.0])
@pytest.mark.parametrize("policy", ["df", "dr"])
def test_vectorised_nominal_shortcut_is_bit_for_bit(policy, radius, monkeypatch):
    """The all-hosts "nominal already feasible" screen changes no output bit: same controls,
    statuses and flags as asking every agent, and it does skip agents (so it can matter)."""
    from cbf_marl.policies.decentralized import DecentralizedFollower

    skipped = []
    screen = DecentralizedFollower.certain_nominal

    def counting(self, *args):
        out = screen(self, *args)
        skipped.append(int(out.sum()))
        return out

    for seed in range(4):
        prm, s, u0 = crowd(seed, 40, vscale=1.0)
        u0 *= 0.3
        outs = []
        for fast in (True, False):
            monkeypatch.setattr(
                DecentralizedFollower, "certain_nominal", counting if fast else lambda *a: None
            )
            f = make_policy(policy, prm, sensing_radius=radius)
            f.reset(40)
            outs.append(f(s, u0))
        np.testing.assert_array_equal(outs[0].u, outs[1].u)
        np.testing.assert_array_equal(outs[0].status, outs[1].status)
        np.testing.assert_array_equal(outs[0].wall_slack, outs[1].wall_slack)
    assert sum(skipped) > 0


def test_cli_sensing_radius_flags(tmp_path):
    """``cbf-marl bench/table --sensing-radius R`` reach the filters; bad values are one-line
    errors naming the flag."""
    import json

    from cbf_marl.cli import main

    out = tmp_path / "b.json"
    assert (
        main(
            [
                "bench",
                "--policies",
                "df",
                "--n-agents",
                "30",
                "--steps",
                "3",
                "--sensing-radius",
                "9",
                "--json",
                str(out),
            ]
        )
        == 0
    )
    (row,) = json.loads(out.read_text())
    assert row["sensing_radius"] == 9.0 and row["n_agents"] == 30
    assert (
        main(
            [
                "table",
                "--trials",
                "1",
                "--policies",
                "df",
                "--horizon",
                "1",
                "--jobs",
                "1",
                "--sensing-radius",
                "8",
                "--out",
                str(tmp_path / "t"),
                "--no-progress",
            ]
        )
        == 0
    )
    cfg = json.loads((tmp_path / "t" / "tables.json").read_text())
    assert "sensing_radius" in json.dumps(cfg)
    for cmd in (["bench", "--steps", "1"], ["table", "--trials", "1", "--out", str(tmp_path)]):
        assert main([*cmd, "--sensing-radius", "-1"]) == 2


def test_env_sensing_radius_is_the_shield_default():
    from cbf_marl.arena_v0 import parallel_env
    from cbf_marl.shield import SafetyShield

    env = parallel_env(n_agents=6, sensing_radius=7.5)
    assert env.sensing_radius == 7.5
    assert SafetyShield(env, "pcca").filter.sensing_radius == 7.5
    assert SafetyShield(env, "pcca", sensing_radius=3.0).filter.sensing_radius == 3.0
    assert math.isinf(SafetyShield(parallel_env(n_agents=6), "df").filter.sensing_radius)
    with pytest.raises(ValueError, match="sensing_radius"):
        parallel_env(n_agents=6, sensing_radius=0.0)


@pytest.mark.parametrize("policy", ["pcca", "ccs2"])
def test_library_matches_the_plain_per_agent_loop(policy):
    """benchmarks/plain_loop.py (every host one dense QP over all rows) and the library
    (screen, constraint generation, warm start) apply the same controls along a closed-loop
    trial at N = 14 (105 rows per host: the library's row path)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parent.parent / "benchmarks" / "plain_loop.py"
    spec = importlib.util.spec_from_file_location("plain_loop", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    prm = ArenaParams(n_agents=14, arena_radius=_scaled(14))
    from cbf_marl.scenarios import sample_trials

    (sc,) = sample_trials(1, seed=4, params=prm, n_agents=14)
    lib, ref = make_policy(policy, prm), mod.plain(policy, prm)
    lib.reset(14)
    ref.reset(14)
    assert not lib.agents[0].qp.L.dense and ref.agents[0].qp.L.dense
    from cbf_marl.dynamics import step as zoh_step
    from cbf_marl.policies.nominal import LQR

    nom = LQR(prm)
    nom.reset(sc.goals)
    p, v, a = sc.starts.copy(), np.zeros((14, 2)), np.zeros((14, 2))
    n_qp = 0
    for k in range(60):
        u0 = nom(p, v, a)
        s = PublicState(p, v, a, k)
        out, want = lib(s, u0), ref(s, u0)
        np.testing.assert_allclose(out.u, want.u, atol=1e-6)
        n_qp += int(np.count_nonzero(out.status == QP))
        p, v = zoh_step(p, v, want.u, prm.dt)
        a = want.u
    assert n_qp > 0


def _sparse_problem(seed: int, nv: int, m: int):
    """min 1/2 z'Hz + f'z, H diagonal, s.t. A z >= lb with 2-4 nonzeros per row, feasible."""
    rng = np.random.default_rng(seed)
    hdiag = rng.uniform(0.5, 1e3, nv) ** rng.integers(0, 2, nv)  # ones and wall-like weights
    A = np.zeros((m, nv))
    for r in range(m):
        cols = rng.choice(nv, size=min(nv, int(rng.integers(2, 5))), replace=False)
        A[r, cols] = rng.normal(0, 5, cols.size)
    z0 = rng.normal(0, 3, nv)
    lb = A @ z0 - rng.exponential(1.0, m) * (rng.random(m) < 0.7)  # some rows tight at z0
    f = -hdiag * rng.normal(0, 50, nv)  # cost centre far out: many active rows
    return hdiag, f, A, lb


def test_sparse_solver_matches_daqp():
    """Every answer the sparse path gives is DAQP's; it fails (the caller then uses DAQP) on
    few of these badly scaled problems (weights 1 to 1e3, cost centres ~1e4)."""
    import scipy.sparse as sp

    from cbf_marl.qp import solve_sparse

    rng = np.random.default_rng(0)
    found = 0
    for seed in range(60):
        nv = int(rng.integers(2, 120))
        m = max(1, int(nv * rng.uniform(0.2, 1.5)))
        hdiag, f, A, lb = _sparse_problem(seed, nv, m)
        ref = DAQP(np.diag(hdiag), f, A, lb)
        got = solve_sparse(hdiag, f, sp.csr_matrix(A), lb)
        assert ref.found and got.status != "infeasible"
        if got.found:
            found += 1
            np.testing.assert_allclose(got.x, ref.x, atol=1e-7 * (1.0 + np.abs(ref.x).max()))
    assert found >= 54


def test_sparse_solver_reports_infeasible_rows():
    import scipy.sparse as sp

    from cbf_marl.qp import solve_sparse

    A = sp.csr_matrix(np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0]]))
    sol = solve_sparse(np.ones(2), np.zeros(2), A, np.array([1.0, 0.0, -5.0]))  # z0 >= 1, <= 0
    assert sol.status == "infeasible" and sol.x is None


def test_cli_bench_param_reaches_the_arena(tmp_path):
    """``cbf-marl bench --param lqr_max_speed=3`` sets the saturated LQR; bad keys: exit 2."""
    import json

    from cbf_marl.cli import main

    out = tmp_path / "b.json"
    cmd = ["bench", "--policies", "centralized", "--n-agents", "8", "--steps", "2"]
    assert main([*cmd, "--param", "lqr_max_speed=3", "--json", str(out)]) == 0
    (row,) = json.loads(out.read_text())
    assert row["overrides"] == {"lqr_max_speed": 3.0}
    assert main([*cmd, "--param", "nope=1"]) == 2
    assert main([*cmd, "--param", "lqr_max_speed=-1"]) == 2
