"""The issue-11 bar of scripts/rl_front.py (``verdict``), and rl_respec's --set parser."""

from __future__ import annotations

import runpy
import sys
from pathlib import Path

import pytest

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"
if str(SCRIPTS) not in sys.path:  # rl_front.py imports _docs and rl_respec from scripts/
    sys.path.insert(0, str(SCRIPTS))


@pytest.fixture(scope="module")
def front_mod():
    return runpy.run_path(str(SCRIPTS / "rl_front.py"), run_name="imported_by_test")


def _front(rows):
    gains = (0.2, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0)
    return {
        q: {"success": 100, "t_mean": t, "h_min": h}
        for q, (t, h) in zip(gains, rows, strict=True)
    }


FRONT = _front(
    [(12.6, -0.018), (9.6, -0.020), (8.5, -0.024), (7.8, -0.034), (7.3, -0.070), (7.1, -0.10),
     (6.9, -0.13)]
)


def test_the_reference_is_the_fastest_gain_at_least_as_safe(front_mod):
    verdict = front_mod["verdict"]
    v = verdict({"success": 100, "t_mean": 6.2, "h_min": -0.05}, FRONT, 100)
    assert v["reference_gain"] == 2.0 and not v["safer_than_front"]
    assert v["margin_s"] == pytest.approx(1.6) and v["meets_bar"]
    # a hair less safe than q = 5 (-0.070): q = 5 is the reference and the margin is too small
    v = verdict({"success": 100, "t_mean": 6.8, "h_min": -0.071}, FRONT, 100)
    assert v["reference_gain"] == 5.0 and not v["meets_bar"]
    # >= 99 % converged is required
    assert not verdict({"success": 98, "t_mean": 6.2, "h_min": -0.05}, FRONT, 100)["meets_bar"]
    assert not verdict({"success": 0, "t_mean": None, "h_min": -0.05}, FRONT, 100)["meets_bar"]


def test_safer_than_every_gain_must_still_beat_the_safest_gain_by_a_second(front_mod):
    verdict = front_mod["verdict"]
    v = verdict({"success": 100, "t_mean": 6.9, "h_min": 0.004}, FRONT, 100)
    assert v["safer_than_front"] and v["reference_gain"] == 0.2
    assert v["margin_s"] == pytest.approx(12.6 - 6.9) and v["meets_bar"]
    slow = verdict({"success": 100, "t_mean": 11.7, "h_min": 0.004}, FRONT, 100)
    assert slow["safer_than_front"] and not slow["meets_bar"]


def test_respec_parses_numbers_booleans_and_none():
    mod = runpy.run_path(str(SCRIPTS / "rl_respec.py"), run_name="imported_by_test")
    parse = mod["parse_sets"]
    assert parse(["residual_contact=0.3", "residual_contact_lqr=true", "residual_q=none"]) == {
        "residual_contact": 0.3,
        "residual_contact_lqr": True,
        "residual_q": None,
    }
    with pytest.raises(SystemExit, match="--set"):
        parse(["residual_contact"])
    with pytest.raises(SystemExit, match="--set"):
        parse(["residual_contact=big"])


def test_bare_plot_writes_beside_the_other_figures(tmp_path, monkeypatch):
    """``--plot`` without a path: docs/figures/rl_front_2w_seedS.png (where docs/rl.md links
    them), not a figures folder of its own."""
    import json

    src = Path(__file__).resolve().parents[1] / "docs" / "results" / "rl_front_2w_seed12.json"
    rec = json.loads(src.read_text())
    (tmp_path / "rec.json").write_text(json.dumps(rec))
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "argv", ["rl_front.py", "--render", "rec.json", "--out", "pages",
                                      "--plot"])
    with pytest.raises(SystemExit) as done:
        runpy.run_path(str(SCRIPTS / "rl_front.py"), run_name="__main__")
    assert done.value.code == 0
    assert (tmp_path / "docs" / "figures" / f"rl_front_2w_seed{rec['seed']}.png").is_file()
    assert not (tmp_path / "docs" / "results").exists()
