"""The six CBF policies: registry, Proposition 1, solver cross-checks, information structure."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import FAR_APART, HEAD_ON, OVERLAP, SQUEEZE, state
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

from cbf_marl.barriers import pair_constraint_values, pair_terms
from cbf_marl.montecarlo import run_trial
from cbf_marl.params import ArenaParams
from cbf_marl.policies import EXTRA_FILTERS, POLICIES, DecentralizedFilter, PublicState, make_policy
from cbf_marl.policies.base import LEAST_INFEASIBLE, NOMINAL, QP
from cbf_marl.scenarios import sample_trials
from cbf_marl.scenes import named_scenario

PRM = ArenaParams()
ALWAYS_FEASIBLE = ["centralized", "ccs2", "pcca", "pcca_lpf"]  # Proposition 1


def random_cstar_state(seed: int, n: int, vscale: float) -> PublicState | None:
    """A random state in C* = {h_ij >= 0, h_ij >= -h'_ij / lambda1} (Proposition 1), or None."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(-8, 8, (n, 2))
    v = rng.normal(0, vscale, (n, 2))
    t = pair_terms(p, v, PRM.r_sq, PRM.l0, PRM.l1)
    hdot = (t.b * (v[t.iu] - v[t.ju])).sum(1)
    if np.any(t.h < 0) or np.any(PRM.lambda1 * t.h + hdot < 0):
        return None
    return PublicState(p, v, rng.normal(0, 3, (n, 2)), 1)


def test_registry_keys_and_names():
    paper = ["centralized", "df", "dr", "ccs2", "pcca", "pcca_lpf"]  # the paper's six, in order
    assert [k for k in POLICIES if k in paper] == paper
    names = [POLICIES[k].display_name for k in paper]
    assert names == ["Central", "DF", "DR", "CCS2", "PCCA", "PCCA_0.2"]
    for k, cls in {**POLICIES, **EXTRA_FILTERS}.items():
        assert cls.name == k and cls.display_name  # the key comes from the registry
        assert make_policy(k).name == k
    assert len({cls.display_name for cls in POLICIES.values()}) == len(POLICIES)


def test_unknown_policy_lists_known():
    with pytest.raises(ValueError, match="known policies: centralized, df, dr, ccs2, pcca"):
        make_policy("pcca2")
    with pytest.raises(ValueError, match="bad option"):
        make_policy("df", lowpass_tau=0.1)
    with pytest.raises(ValueError, match="lowpass_tau"):
        make_policy("pcca_lpf", lowpass_tau=-1.0)
    with pytest.raises(ValueError, match="solver must be one of"):
        make_policy("centralized", solver="nope")


@pytest.mark.parametrize("policy", list(POLICIES))
def test_far_apart_passes_nominal_through(policy):
    s = state(**FAR_APART)
    f = make_policy(policy)
    f.reset(5)
    u0 = np.random.default_rng(0).normal(0, 0.5, (5, 2))
    res = f(s, u0)
    np.testing.assert_array_equal(res.u, u0)
    assert (res.status == NOMINAL).all() and not res.infeasible.any()


@pytest.mark.parametrize("policy", list(POLICIES))
def test_bad_nominal_rejected(policy):
    f = make_policy(policy)
    f.reset(2)
    s = state(**HEAD_ON)
    with pytest.raises(ValueError, match="finite"):
        f(s, np.array([[np.nan, 0.0], [0.0, 0.0]]))
    with pytest.raises(ValueError, match="shape"):
        f(s, np.zeros((3, 2)))


@pytest.mark.parametrize("policy", ["centralized", "df", "dr", "ccs2"])
def test_head_on_constraint_enforced(policy):
    """Head-on pair: the applied controls satisfy F_12 >= 0 at once. DF and DR each enforce
    their share; CCS2's "x 2" makes the two-agent case exact (paper Sec. IV). PCCA's copies
    only converge within a sample or so (next test)."""
    s = state(**HEAD_ON)
    f = make_policy(policy)
    f.reset(2)
    u0 = np.array([[1.0, 0.0], [-1.0, 0.0]])  # both push towards each other
    res = f(s, u0)
    t = pair_terms(s.p, s.v, PRM.r_sq, PRM.l0, PRM.l1)
    F = pair_constraint_values(t, res.u)
    assert (res.status == QP).all()
    assert F.min() >= -1e-6
    assert res.u[0, 0] < 0 and res.u[1, 0] > 0  # both brake


@pytest.mark.parametrize("policy", ["pcca", "pcca_lpf"])
def test_head_on_pcca_error_of_order_dt(policy):
    """PCCA corrects its copy of the other agent from the measured mismatch (eq. hatwj): the
    first sample may violate F_12 but the pair never collides."""
    from cbf_marl.scenarios import Scenario

    sc = Scenario(np.array([[-6.0, 0.0], [6.0, 0.05]]), np.array([[6.0, 0.0], [-6.0, 0.05]]))
    r = run_trial(policy, sc, record=False, max_steps=600)
    assert r.h_min > -0.05


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(seed=st.integers(0, 10**6), n=st.integers(2, 5), vscale=st.floats(0.1, 4.0))
def test_proposition1_feasible_in_cstar(seed, n, vscale):
    """Proposition 1: on states in C*, the Centralized, CCS2 and PCCA QPs are feasible, and
    the constructive point u_i - u_j = -lambda1 v_ij gives F_ij >= 2 |v_ij|^2."""
    s = random_cstar_state(seed, n, vscale)
    assume(s is not None)
    t = pair_terms(s.p, s.v, PRM.r_sq, PRM.l0, PRM.l1)
    F = pair_constraint_values(t, -PRM.lambda1 * s.v)
    vij = s.v[t.iu] - s.v[t.ju]
    assert np.all(F >= 2 * (vij * vij).sum(1) - 1e-9)
    rng = np.random.default_rng(seed + 1)
    u0 = rng.normal(0, 5, (n, 2))
    for policy in ALWAYS_FEASIBLE:
        f = make_policy(policy)
        f.reset(n)
        f(s._replace(step=0), rng.normal(0, 5, (n, 2)))  # PCCA: make w_hat arbitrary next
        res = f(s, u0)
        assert not res.infeasible.any(), policy
        assert np.all(res.status <= QP), policy


def daqp_and_clarabel(policy, s, u0):
    """The FilterResults of ``policy`` with DAQP and with clarabel at state ``s``, nominal u0."""
    n = u0.shape[0]
    filters = []
    for solver in ("daqp", "clarabel"):
        f = make_policy(policy, solver=solver)
        f.reset(n)
        f(s._replace(step=0), u0 * 0.5)  # PCCA: a first sample, so w_hat is arbitrary next
        filters.append(f)
    if policy.startswith("pcca"):  # compare one QP on identical inputs: same PCCA memory
        for a_d, a_c in zip(filters[0].agents, filters[1].agents, strict=True):
            a_c.u_star[:] = a_d.u_star
            a_c.w_hat[:] = a_d.w_hat
    return [f(s, u0) for f in filters]


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(seed=st.integers(0, 10**6), n=st.integers(2, 5))
@example(seed=381625, n=2)  # clarabel stops with InsufficientProgress; answers differ by 1.2e-4
def test_daqp_agrees_with_clarabel(seed, n):
    """The native DAQP answers match clarabel (through qpsolvers) to 1e-6 where both solvers
    report the same status, to 1e-4 (relative) elsewhere; states outside C* are discarded
    (``assume``: about 60 %). The rate of status agreement: the test below."""
    s = random_cstar_state(seed, n, 2.0)
    assume(s is not None)
    u0 = np.random.default_rng(seed).normal(0, 6, (n, 2))
    for policy in POLICIES:
        out = daqp_and_clarabel(policy, s, u0)
        same = out[0].status == out[1].status
        np.testing.assert_allclose(
            out[0].u[same], out[1].u[same], atol=1e-6, rtol=0, err_msg=policy
        )
        # where clarabel reports a failure on a feasible QP (e.g. InsufficientProgress), our
        # least-infeasible fallback (stage 2 on a problem relaxed by 1e-9 (1 + |lb|), solved by
        # clarabel again) still lands within 1e-4 relative to the size of the control (seen:
        # 1.15e-4 on |u| = 7.6, i.e. 1.5e-5 relative)
        np.testing.assert_allclose(out[0].u, out[1].u, atol=1e-4, rtol=1e-4, err_msg=policy)
        np.testing.assert_array_equal(out[0].infeasible, out[1].infeasible)


def test_daqp_clarabel_status_agreement_rate():
    """DAQP vs clarabel on a fixed set (seeds 0..199, n = 2..5): how many random states are in
    C* (the others are discarded), how often both solvers report the same per-agent status,
    and the gaps with and without the same status (measured: 80 states, 1297 of 1302 agent
    decisions the same status; gaps 9.8e-8 and 6.2e-5)."""
    import warnings

    valid = same = total = 0
    gap_same = gap_other = 0.0
    for seed in range(200):
        n = 2 + seed % 4
        s = random_cstar_state(seed, n, 2.0)
        if s is None:
            continue
        valid += 1
        u0 = np.random.default_rng(seed).normal(0, 6, (n, 2))
        for policy in POLICIES:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # clarabel's InsufficientProgress, sparse hints
                out = daqp_and_clarabel(policy, s, u0)
            ok = out[0].status == out[1].status
            gap = np.abs(out[0].u - out[1].u).max(axis=1)
            same += int(ok.sum())
            total += n
            gap_same = max(gap_same, float(gap[ok].max(initial=0.0)))
            gap_other = max(gap_other, float(gap[~ok].max(initial=0.0)))
    print(f"DAQP vs clarabel: {valid}/200 states in C*, same status {same}/{total} "
          f"({same / total:.1%}), gap {gap_same:.2g} (same status), {gap_other:.2g} (other)")
    assert valid >= 60
    assert same / total >= 0.99
    assert gap_same <= 1e-6
    assert gap_other <= 1e-4 * 10  # |u| up to ~10 here: 1e-4 relative


def test_df_squeeze_is_infeasible_and_least_infeasible():
    """The boxed-in middle agent's DF QP is infeasible: the least-infeasible control is
    applied, finite, and flagged; it violates no more than the nominal does."""
    s = state(**SQUEEZE)
    f = make_policy("df")
    f.reset(5)
    res = f(s, np.zeros((5, 2)))
    assert res.infeasible[0] and res.status[0] == LEAST_INFEASIBLE
    assert np.all(np.isfinite(res.u)) and res.violation[0] > 0
    # least-infeasible: no control of agent 0 has a smaller sum of squared violations
    t = pair_terms(s.p, s.v, PRM.r_sq, PRM.l0, PRM.l1)
    k = np.flatnonzero((t.iu == 0) | (t.ju == 0))
    sign = np.where(t.iu[k] == 0, 1.0, -1.0)

    def sq_violation(u):
        F = t.a[k] + (t.b[k] * sign[:, None] * u).sum(1)
        return np.sum(np.minimum(F, 0) ** 2)

    best = sq_violation(res.u[0])
    rng = np.random.default_rng(0)
    for u in rng.normal(0, 20, (2000, 2)):
        assert sq_violation(u) >= best - 1e-6 * (1 + best)


@pytest.mark.parametrize("policy", list(POLICIES))
def test_overlap_never_crashes(policy):
    """Outside C* (agents overlap): no crash, no NaN, whatever the QP does."""
    s = state(**OVERLAP)
    f = make_policy(policy)
    f.reset(2)
    res = f(s, np.array([[1.0, 0.0], [-1.0, 0.0]]))
    assert np.all(np.isfinite(res.u))


@pytest.mark.parametrize(
    "policy", [k for k, c in POLICIES.items() if issubclass(c, DecentralizedFilter)]
)
def test_decentralized_never_reads_others_nominal(policy):
    """Changing agent j's nominal never changes agent i's control at that sample."""
    rng = np.random.default_rng(3)
    s = state(**SQUEEZE)
    u0 = rng.normal(0, 3, (5, 2))
    base = make_policy(policy)
    base.reset(5)
    ref = base(s, u0).u
    for j in range(5):
        u0b = u0.copy()
        u0b[j] += rng.normal(0, 10, 2)
        f = make_policy(policy)
        f.reset(5)
        u = f(s, u0b).u
        others = [i for i in range(5) if i != j]
        np.testing.assert_array_equal(u[others], ref[others])


def test_centralized_does_use_every_nominal():
    """(Control for the test above: the centralized filter is affected, so the test can fail.)"""
    s = state(**SQUEEZE)
    u0 = np.random.default_rng(3).normal(0, 3, (5, 2))
    f = make_policy("centralized")
    f.reset(5)
    ref = f(s, u0).u
    u0b = u0.copy()
    u0b[1] += 10.0
    assert not np.allclose(f(s, u0b).u[0], ref[0])


def test_centralized_safe_on_random_trials():
    for sc in sample_trials(6, seed=11):
        r = run_trial("centralized", sc, record=False, max_steps=600)
        assert r.h_min >= -0.05
        assert not r.infeasible


@pytest.mark.parametrize("policy", list(POLICIES))
def test_same_seed_same_trajectory(policy):
    sc = sample_trials(1, seed=5)[0]
    a = run_trial(policy, sc, max_steps=200)
    b = run_trial(policy, sc, max_steps=200)
    np.testing.assert_array_equal(a.p, b.p)
    np.testing.assert_array_equal(a.u, b.u)


def test_fig4_df_collides_others_safe():
    sc = named_scenario("fig4")
    assert run_trial("df", sc, record=False).h_min < -0.5
    for policy in ("centralized", "pcca"):
        r = run_trial(policy, sc, record=False)
        assert r.h_min >= -0.01 and r.converged


def test_fig5_dr_middle_infeasible_then_collision():
    sc = named_scenario("fig5")
    r = run_trial("dr", sc)
    assert r.infeasible_per_agent[0] > 0  # the stationary middle agent's QP
    assert r.infeasible_per_agent[1] == r.infeasible_per_agent[2] == 0  # the passers' are fine
    assert r.h_min < -0.5
    first_inf = None
    for policy in ("centralized", "pcca"):
        rr = run_trial(policy, sc, record=False)
        assert rr.h_min >= -0.01 and not rr.infeasible
    del first_inf


@pytest.mark.parametrize("policy", ["centralized", "ccs2", "pcca", "pcca_lpf"])
def test_wall_holds_for_joint_policies(policy):
    """The soft wall keeps agents inside |p| <= R0 - r0 on random trials (small tolerance)."""
    for sc in sample_trials(3, seed=2):
        r = run_trial(policy, sc, max_steps=500)
        assert np.linalg.norm(r.p, axis=2).max() <= PRM.wall_radius + 0.01


def test_wall_stops_lone_agent_pushed_outward():
    """A lone agent racing outward with an outward nominal stays (almost) inside: the wall slack
    is only used when hard agent-to-agent rows demand it."""
    from cbf_marl.scenarios import Scenario

    class Outward:
        def reset(self, goals):
            pass

        def __call__(self, p, v, a_prev):
            return np.array([[5.0, 0.0]])

    sc = Scenario(np.array([[5.0, 0.0]]), np.array([[5.0, 0.0]]), velocities=np.array([[4.0, 0.0]]))
    for policy in POLICIES:
        r = run_trial(policy, sc, nominal=Outward(), max_steps=200)
        assert np.linalg.norm(r.p, axis=2).max() <= PRM.wall_radius + 0.05, policy


def test_mixed_population_runs_each_agents_own_policy():
    from cbf_marl.policies.mixed import Mixed
    from cbf_marl.policies.spec import parse_mix

    assert parse_mix("pcca:3,none,df:1") == ["pcca"] * 3 + ["none", "df"]
    s = state(**SQUEEZE)
    u0 = np.random.default_rng(1).normal(0, 3, (5, 2))
    mixed = make_policy("pcca:2,df:2,none:1")
    assert isinstance(mixed, Mixed)
    mixed.reset(5)
    res = mixed(s, u0)
    np.testing.assert_array_equal(res.u[4], u0[4])  # "none" follows its nominal
    for name, idx in (("pcca", [0, 1]), ("df", [2, 3])):
        f = make_policy(name)
        f.reset(5)
        np.testing.assert_array_equal(res.u[idx], f(s, u0).u[idx])


def test_mixed_population_errors():
    with pytest.raises(ValueError, match="centralized"):
        make_policy("centralized:4,none:1")
    with pytest.raises(ValueError, match="unknown policy"):
        make_policy("pcca:4,zzz:1")
    with pytest.raises(ValueError, match="bad count"):
        make_policy("pcca:x")
    f = make_policy("pcca:4,none:1")
    with pytest.raises(ValueError, match="assigns 5 agents"):
        f.reset(3)


def test_pcca_velocity_difference_is_exact_without_noise():
    """Under a zero-order hold (v(k) - v(k-1)) / dt is exactly u(k-1): same trial."""
    sc = sample_trials(1, seed=4)[0]
    a = run_trial("pcca", sc, max_steps=300)
    b = run_trial("pcca", sc, max_steps=300, accel_source="velocity_diff")
    np.testing.assert_allclose(a.p, b.p, atol=1e-8)


def test_sensing_noise_is_seeded_and_matters():
    sc = sample_trials(1, seed=4)[0]
    kw = dict(max_steps=300, pos_noise=0.05, vel_noise=0.05)
    a = run_trial("pcca", sc, noise_seed=1, **kw)
    b = run_trial("pcca", sc, noise_seed=1, **kw)
    c = run_trial("pcca", sc, noise_seed=2, **kw)
    exact = run_trial("pcca", sc, max_steps=300)
    np.testing.assert_array_equal(a.p, b.p)
    k = min(len(a.p), len(c.p), len(exact.p))
    assert not np.allclose(a.p[:k], c.p[:k]) and not np.allclose(a.p[:k], exact.p[:k])
    with pytest.raises(ValueError, match="decentralized"):
        make_policy("centralized", pos_noise=0.1)
    with pytest.raises(ValueError, match="vel_noise"):
        make_policy("pcca", vel_noise=-1.0)
    with pytest.raises(ValueError, match="accel_source"):
        make_policy("pcca", accel_source="psychic")


@pytest.mark.parametrize("policy", ["df", "dr"])
def test_brake_fallback_option(policy):
    s = state(**SQUEEZE)
    f = make_policy(policy, infeasible_fallback="brake")
    f.reset(5)
    res = f(s, np.zeros((5, 2)))
    if res.infeasible[0]:
        np.testing.assert_allclose(res.u[0], -PRM.lambda1 * s.v[0])
    with pytest.raises(ValueError, match="infeasible_fallback"):
        make_policy(policy, infeasible_fallback="pray")


def test_least_infeasible_criteria_differ_on_an_asymmetric_conflict():
    """z >= 1 (twice) and z <= -1: the sum of squares splits 2:1, L-infinity evenly."""
    from cbf_marl.qp import solve_least_infeasible

    A, lb = np.array([[1.0], [1.0], [-1.0]]), np.ones(3)
    s2, v2 = solve_least_infeasible(np.eye(1), np.zeros(1), A, lb, criterion="sum_sq")
    si, vi = solve_least_infeasible(np.eye(1), np.zeros(1), A, lb, criterion="linf")
    assert s2.x[0] == pytest.approx(1 / 3, abs=1e-5) and v2 == pytest.approx(4 / 3, abs=1e-5)
    assert si.x[0] == pytest.approx(0.0, abs=1e-5) and vi == pytest.approx(1.0, abs=1e-5)


def test_least_infeasible_option_of_df_and_dr():
    from cbf_marl.policies.spec import option_accepted
    from cbf_marl.scenarios import sample_trials

    assert option_accepted("df", "least_infeasible") and option_accepted("dr", "least_infeasible")
    assert not option_accepted("pcca", "least_infeasible")
    with pytest.raises(ValueError, match="least_infeasible must be one of sum_sq, linf"):
        make_policy("df", least_infeasible="l2")
    # seed 0, trial 98 (docs/deviations.md): DF converges at 17.90 s or 21.75 s
    sc = sample_trials(100, 0, ArenaParams())[98]
    t = {c: run_trial("df", sc, least_infeasible=c, record=False).converge_time
         for c in ("sum_sq", "linf")}
    assert t["sum_sq"] == pytest.approx(17.90) and t["linf"] == pytest.approx(21.75)


def test_a_new_policy_is_one_class_and_one_registry_entry(tmp_path):
    """Registered under a new key, a filter runs in trials, tables, mixes and the CLI grammar
    with no other change (no paper.py entry needed)."""
    from cbf_marl.montecarlo import TableConfig, run_tables
    from cbf_marl.policies import registry
    from cbf_marl.policies.decentralized import DecentralizedFollower
    from cbf_marl.policies.spec import parse_policy_list, row_label

    class Cautious(DecentralizedFollower):  # DF with an extra option
        display_name = "Cautious"

    registry.register("cautious", Cautious)
    try:
        assert make_policy("cautious").name == "cautious" and row_label("cautious") == "Cautious"
        assert "cautious" in parse_policy_list("all")
        config = TableConfig(trials=2, seed=0, policies=("cautious", "cautious:4,none:1"),
                             tables=(1,), params=ArenaParams(horizon=5.0))
        run = run_tables(config, tmp_path, n_jobs=1, progress=False)
        assert set(run.rows[1]) == {"cautious", "cautious:4,none:1"}
        assert "Cautious" in (tmp_path / "tables.md").read_text()
        with pytest.raises(ValueError, match="identifier"):
            registry.register("bad:key", Cautious)
    finally:
        registry.POLICIES.pop("cautious")
