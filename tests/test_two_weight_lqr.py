"""The two-weight LQR (``ArenaParams.lqr_qv``, Q = diag(qp, qp, qv, qv), R = r I2): its gains
against the closed form and against scipy's CARE, the paper's default untouched, the lock-step
batch equal to the trial loop, the gated LQR equal to the respecified model's interface."""

from __future__ import annotations

import math
import runpy
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg

from cbf_marl.montecarlo.batch import simulate_batch
from cbf_marl.montecarlo.trial import result_dict, run_trial
from cbf_marl.params import ArenaParams, apply_param_overrides
from cbf_marl.policies.nominal import LQR, GatedLQR, lqr_gain, make_nominal
from cbf_marl.rl.features import RLSpec, contact_gate, lqr_axis_gains
from cbf_marl.scenarios import sample_trials

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"
sys.path.insert(0, str(SCRIPTS))  # rl_front.py imports rl_respec
CASES = [(0.2, 0.2, 1.0), (20.0, 1.0, 1.0), (50.0, 1.0, 1.0), (2.0, 0.2, 1.0), (5.0, 5.0, 2.0),
         (100.0, 0.2, 0.5), (0.2, 5.0, 1.0)]


def _care_gain(qp: float, qv: float, r: float) -> np.ndarray:
    """K of the double integrator from scipy's solve_continuous_are, built here independently."""
    A = np.block([[np.zeros((2, 2)), np.eye(2)], [np.zeros((2, 2)), np.zeros((2, 2))]])
    B = np.vstack([np.zeros((2, 2)), np.eye(2)])
    P = scipy.linalg.solve_continuous_are(A, B, np.diag([qp, qp, qv, qv]), r * np.eye(2))
    return B.T @ P / r


@pytest.mark.parametrize(("qp", "qv", "r"), CASES)
def test_gains_are_the_closed_form_and_the_care(qp, qv, r):
    K = lqr_gain(qp, r, qv)
    kp, kv = math.sqrt(qp / r), math.sqrt(qv / r + 2.0 * math.sqrt(qp / r))
    np.testing.assert_allclose(K, np.hstack([kp * np.eye(2), kv * np.eye(2)]), atol=1e-9)
    np.testing.assert_allclose(K, _care_gain(qp, qv, r), atol=1e-9)
    if r == 1.0:  # the residual policies' base LQR (rl/features.py) uses the same closed form
        np.testing.assert_allclose(lqr_axis_gains(qp, qv), (kp, kv), rtol=1e-12)
    nom = LQR(ArenaParams(lqr_q=qp, lqr_qv=qv, lqr_r=r))
    assert nom._scalar == pytest.approx((kp, kv), rel=1e-9)


def test_the_velocity_weight_moves_the_slowest_pole():
    # Q = q I4: the slowest closed-loop pole tends to -1 as q grows; with qv small it does not
    def slowest(kp: float, kv: float) -> float:
        return float(max(np.roots([1.0, kv, kp]).real))

    kp, kv = lqr_axis_gains(50.0)
    assert -1.2 < slowest(kp, kv) < -0.9
    kp, kv = lqr_axis_gains(50.0, 1.0)
    assert slowest(kp, kv) < -1.9  # complex pair at -k_v / 2 = -1.95


def test_default_is_the_paper_bit_for_bit():
    paper = ArenaParams()
    assert paper.lqr_qv is None and paper.lqr_q_velocity == paper.lqr_q
    K = LQR(paper).K
    A, B = (np.block([[np.zeros((2, 2)), np.eye(2)], [np.zeros((2, 2)), np.zeros((2, 2))]]),
            np.vstack([np.zeros((2, 2)), np.eye(2)]))
    P = scipy.linalg.solve_continuous_are(A, B, 0.2 * np.eye(4), np.eye(2))
    np.testing.assert_array_equal(K, np.linalg.solve(np.eye(2), B.T @ P))
    # lqr_qv = lqr_q is the same Q matrix, so the same floats
    np.testing.assert_array_equal(LQR(ArenaParams(lqr_q=2.0, lqr_qv=2.0)).K,
                                  LQR(ArenaParams(lqr_q=2.0)).K)


def test_lqr_qv_validation_and_the_param_flag():
    with pytest.raises(ValueError, match="lqr_qv must be > 0"):
        ArenaParams(lqr_qv=0.0)
    with pytest.raises(ValueError, match="lqr_qv must be a real number"):
        ArenaParams(lqr_qv="1")  # type: ignore[arg-type]
    prm = apply_param_overrides(ArenaParams(), ["lqr_q=20", "lqr_qv=1"])
    assert (prm.lqr_q, prm.lqr_qv, prm.lqr_q_velocity) == (20.0, 1.0, 1.0)
    with pytest.raises(ValueError, match="--param lqr_qv=x: lqr_qv must be a real number"):
        apply_param_overrides(ArenaParams(), ["lqr_qv=x"])


def test_the_lock_step_batch_runs_the_two_weight_lqr_like_the_trial_loop():
    prm = replace(ArenaParams(), lqr_q=20.0, lqr_qv=1.0)
    trials = sample_trials(3, seed=12)
    batch = simulate_batch("centralized", trials, prm)
    for sc, b in zip(trials, batch, strict=True):
        one = result_dict(run_trial("centralized", sc, prm), prm.true_r_sq)
        assert b["converge_time"] == one["converge_time"]
        assert b["h_min"] == pytest.approx(one["h_min"], abs=1e-9)
    # and the velocity weight changed the result (the test has teeth)
    plain = simulate_batch("centralized", trials, replace(prm, lqr_qv=None))
    assert [b["converge_time"] for b in plain] != [b["converge_time"] for b in batch]


def test_gated_lqr_is_the_lqr_through_the_contact_gate():
    prm = ArenaParams(lqr_q=20.0, lqr_qv=1.0)
    nom = make_nominal("lqr:contact_gate=0.3,k_neighbors=4", prm)
    assert isinstance(nom, GatedLQR)
    rng = np.random.default_rng(3)
    goals = rng.uniform(-6, 6, (5, 2))
    p = np.array([[0.0, 0.0], [3.99, 0.0], [-6.0, 6.0], [-6.0, -6.0], [6.0, -7.0]])
    v = rng.normal(0, 1, (5, 2))
    nom.reset(goals)
    lqr = LQR(prm)
    lqr.reset(goals)
    spec = RLSpec(residual_q=1.0, residual_contact=0.3, residual_contact_lqr=True)
    expected = contact_gate(lqr(p, v), p, spec, prm)
    np.testing.assert_array_equal(nom(p, v), expected)
    assert not np.allclose(expected, lqr(p, v))  # the pair in contact was gated
    with pytest.raises(ValueError, match="contact_gate=EPS"):
        make_nominal("lqr:contact_gate=big", prm)
    with pytest.raises(ValueError, match="k_neighbors must be an integer"):
        make_nominal("lqr:contact_gate=0.3,k_neighbors=0", prm)


def test_gated_lqr_equals_the_respecified_models_interface(tmp_path):
    """What ``rl_front.py --two-weight --gated-front`` runs (GatedLQR) is the shipped model's
    interface with residual_q = qp, residual_qv = qv and its residual switched off."""
    pytest.importorskip("stable_baselines3")
    from rl_respec import respec

    from cbf_marl.policies.rl import RLNominal

    respec("shipped", {"accel_scale": 1e-9, "residual_q": 20.0, "residual_qv": 1.0}, tmp_path)
    prm = ArenaParams(lqr_q=20.0, lqr_qv=1.0)
    mod = runpy.run_path(str(SCRIPTS / "rl_front.py"), run_name="imported_by_test")
    spec = mod["gated_lqr_nominal"]("shipped")
    assert spec == "lqr:contact_gate=0.3,k_neighbors=4"
    gated, rl = make_nominal(spec, prm), RLNominal(tmp_path, prm)
    rng = np.random.default_rng(0)
    for _ in range(5):
        goals = rng.uniform(-7, 7, (5, 2))
        p = rng.uniform(-7, 7, (5, 2))
        p[1] = p[0] + [3.95, 0.3]  # one pair in contact
        v = rng.normal(0, 1.5, (5, 2))
        gated.reset(goals)
        rl.reset(goals)
        np.testing.assert_allclose(gated(p, v), rl(p, v), atol=1e-7)


def test_the_grid_points_and_the_bar_over_labels():
    mod = runpy.run_path(str(SCRIPTS / "rl_front.py"), run_name="imported_by_test")
    pts = mod["two_weight_points"]((0.2, 20.0), (0.2, 1.0, "qp"))
    assert pts == {"0.2/0.2": (0.2, None), "0.2/1": (0.2, 1.0), "20/0.2": (20.0, 0.2),
                   "20/1": (20.0, 1.0), "20/20": (20.0, None)}
    front = {"20/1": {"success": 100, "t_mean": 5.7, "h_min": -0.058},
             "20/20": {"success": 100, "t_mean": 6.9, "h_min": -1.2},
             "0.2/0.2": {"success": 100, "t_mean": 12.9, "h_min": -0.03}}
    v = mod["verdict"]({"success": 100, "t_mean": 6.06, "h_min": -0.102}, front, 100)
    assert v["reference_gain"] == "20/1" and v["margin_s"] == pytest.approx(5.7 - 6.06)
    assert not v["meets_bar"]
    with pytest.raises(SystemExit, match="positive number or qp"):
        mod["parse_grid"]("1,x", allow_qp=True)


def test_the_summary_states_each_seeds_reference_and_verdict(tmp_path):
    import json

    mod = runpy.run_path(str(SCRIPTS / "rl_front.py"), run_name="imported_by_test")
    verdict = mod["verdict"]
    front = {"20/1": {f: {"success": 100, "t_mean": 5.7, "h_min": -0.058}
                      for f in ("pcca", "centralized")},
             "0.2/0.2": {f: {"success": 100, "t_mean": 12.9, "h_min": -0.03}
                         for f in ("pcca", "centralized")}}
    model = {f: {"success": 100, "t_mean": 6.06, "h_min": -0.102} for f in ("pcca", "centralized")}
    rec = {"command": "x", "trials": 100, "seed": 13, "gated": True, "nominal": "lqr",
           "front": front, "model": {"spec": "shipped", **model},
           "verdict": {f: verdict(model[f], {k: front[k][f] for k in front}, 100)
                       for f in ("pcca", "centralized")}}
    (tmp_path / "rl_front_2w_gated_seed13.json").write_text(json.dumps(rec))
    text = mod["two_weight_summary"](tmp_path, [13], {12})
    row = next(line for line in text.splitlines() if line.startswith("| 13 | clean | PCCA"))
    assert "6.06 / -0.102" in row and "20/1 (5.70 / -0.058) | -0.36 | **no**" in row
    assert "| – | – | – |" in row  # no plain record for this seed
    page = mod["render_two_weight"](rec)
    assert "| 20 | 5.70 / -0.058 |" in page and "| PCCA | 100/100 | 6.06 | -0.102 | 20/1 |" in page
