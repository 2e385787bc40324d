"""The lock-step batch runner gives exactly the per-trial results (cbf_marl.montecarlo.batch)."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from cbf_marl import qp
from cbf_marl.montecarlo.batch import batchable, simulate_batch
from cbf_marl.montecarlo.parallel import make_batches
from cbf_marl.montecarlo.runner import TrialSpec, lockstep_key, run_trials
from cbf_marl.montecarlo.trial import result_dict, run_trial
from cbf_marl.params import ArenaParams
from cbf_marl.policies import POLICIES, make_policy
from cbf_marl.policies.batch import batch_filter
from cbf_marl.scenarios import sample_trials
from cbf_marl.scenes import named_scenario

PRM = ArenaParams()
#: trials 0-5 of seed 0 and trial 84 (DF's and DR's QPs turn infeasible there, Table I)
TRIALS = [*sample_trials(6, 0, PRM), sample_trials(85, 0, PRM)[84]]


def _same(ref: list[dict], got: list[dict]) -> None:
    assert len(ref) == len(got)
    for k, (a, b) in enumerate(zip(ref, got, strict=True)):
        assert json.dumps(a) == json.dumps(b), (k, {f: (a[f], b[f]) for f in a if a[f] != b[f]})


def _per_trial(policy, scenarios, params, max_steps, **options):  # noqa: ANN001, ANN202
    return [
        result_dict(
            run_trial(policy, sc, params, record=True, max_steps=max_steps, **options),
            params.true_r_sq,
        )
        for sc in scenarios
    ]


@pytest.mark.parametrize("policy", list(POLICIES))
def test_batch_gives_the_per_trial_results_bit_for_bit(policy):
    ref = _per_trial(policy, TRIALS, PRM, 260)
    _same(ref, simulate_batch(policy, TRIALS, PRM, max_steps=260))
    # some trials converge within the 260 samples, some are cut: both ends are exercised
    assert {r["converge_time"] is None for r in ref} == {True, False}
    # a batch of one, and the trials in another order: the same numbers
    _same(ref[:1], simulate_batch(policy, TRIALS[:1], PRM, max_steps=260))
    _same(ref[::-1], simulate_batch(policy, TRIALS[::-1], PRM, max_steps=260))


def _flaky(H, f, A, lb):  # noqa: ANN001, ANN202
    """DAQP, except that it "fails" on a deterministic third of the problems (by their data):
    the filters' least-infeasible and braking fallbacks run, in both runners alike."""
    if int(abs(float(np.sum(lb))) * 1e3) % 3 == 0:
        return qp.Solution(None, "failed: test")
    return qp._solve_daqp(H, f, A, lb)


@pytest.mark.parametrize("policy", list(POLICIES))
def test_batch_fallbacks_and_options_match_the_per_trial_loop(policy, monkeypatch):
    monkeypatch.setitem(qp.SOLVERS, "flaky", _flaky)
    prm = replace(PRM, barrier_margin=1.0, max_accel=4.0)  # a Table II margin, clipping
    opts: dict = {"solver": "flaky"}
    if policy == "df":
        opts["least_infeasible"] = "linf"
    if policy == "dr":
        opts["infeasible_fallback"] = "brake"
    if policy == "pcca_lpf":
        opts["lowpass_init"] = "zero"
    ref = _per_trial(policy, TRIALS[:4], prm, 120, **opts)
    assert any(r["n_least_infeasible"] for r in ref)  # the fallbacks did run
    assert any(r["n_clipped"] for r in ref)  # and the action box
    _same(ref, simulate_batch(policy, TRIALS[:4], prm, options=opts, max_steps=120))


@pytest.mark.parametrize(
    "policy, options",
    [
        ("pcca", {"sensing_radius": 10.0}),
        ("df", {"pos_noise": 0.1}),
        ("centralized", {"deadlock_resolution": True}),
        ("ccs2", {"others_wall": False}),
        ("pcca", {"accel_source": "velocity_diff"}),
        ("pcca:4,none:1", {}),
        ("none", {}),
    ],
)
def test_unsupported_options_fall_back_to_the_per_trial_loop(policy, options):
    assert not batchable(policy, TRIALS[0], PRM, "lqr", options)
    if ":" not in policy:
        assert batch_filter(make_policy(policy, PRM, **options), 5) is None
    with pytest.raises(ValueError, match="no batched form"):
        simulate_batch(policy, TRIALS[:1], PRM, options=options)


def test_large_populations_run_trial_by_trial():
    big = replace(PRM, n_agents=40, arena_radius=40.0)
    sc = sample_trials(1, 0, big)[0]
    assert batchable("df", TRIALS[0], PRM) and not batchable("df", sc, big)
    assert not batchable("centralized", sample_trials(1, 0, replace(PRM, n_agents=11))[0],
                         replace(PRM, n_agents=11))  # beyond the dense joint QP


def test_run_trials_in_lock_step_equals_one_by_one():
    scene = named_scenario("doorway", 4, replace(PRM, n_agents=4), 0)
    assert scene.n_obstacles  # static obstacles: the per-trial loop
    specs = [TrialSpec.make("pcca", sc, PRM, max_steps=80) for sc in TRIALS[:3]]
    specs += [TrialSpec.make("df", sc, PRM, options={"pos_noise": 0.05}, max_steps=80)
              for sc in TRIALS[:2]]
    specs.append(TrialSpec.make("df", scene, replace(PRM, n_agents=4), max_steps=80))
    assert [lockstep_key(s) is not None for s in specs] == [True] * 3 + [False] * 3
    _same(run_trials(specs, 1, lockstep=False), run_trials(specs, 1))


def test_make_batches_keeps_lock_step_groups_together():
    costs = [float(c) for c in range(1, 21)]
    groups = ["a"] * 8 + ["b"] * 8 + [None] * 4
    batches = make_batches(list(range(20)), costs, n_workers=2, max_cost=600, groups=groups)
    flat = sorted(t for b in batches for t in b)
    assert flat == list(range(20))
    for b in batches:
        assert len({groups[t] for t in b}) == 1  # never mixed
    # a group is split into a few chunks of similar cost (longest first), not many small ones
    chunks_a = [b for b in batches if groups[b[0]] == "a"]
    assert 1 <= len(chunks_a) <= 3
    assert max(chunks_a[0]) == 7
