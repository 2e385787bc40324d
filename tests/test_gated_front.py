"""scripts/rl_front.py --gated-front: the front's nominal is the model's interface with its
residual switched off, i.e. the LQR(q) passed through the same contact gate."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
from rl_respec import respec  # noqa: E402

from cbf_marl.params import ArenaParams  # noqa: E402
from cbf_marl.policies.nominal import make_nominal  # noqa: E402
from cbf_marl.policies.rl import RLNominal, read_spec  # noqa: E402
from cbf_marl.rl.features import contact_gate  # noqa: E402


@pytest.fixture(scope="module")
def gated(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("gated") / "q20"
    respec("shipped", {"accel_scale": 1e-9, "residual_q": 20.0}, out)
    return out


def test_respec_changes_only_the_named_fields(gated):
    new, old = read_spec(gated / "model.zip"), read_spec(RLNominal("shipped").path)
    assert (new.accel_scale, new.residual_q) == (1e-9, 20.0)
    assert {**old.to_dict(), "accel_scale": 1e-9, "residual_q": 20.0} == new.to_dict()
    with pytest.raises(ValueError, match="accel_scale"):
        respec("shipped", {"accel_scale": 0.0}, gated.parent / "bad")


def test_the_gated_front_is_the_lqr_through_the_contact_gate(gated):
    prm = ArenaParams(lqr_q=20.0)
    rng = np.random.default_rng(3)
    goals = rng.uniform(-6, 6, (5, 2))
    p = np.array([[0.0, 0.0], [3.99, 0.0], [-6.0, 6.0], [-6.0, -6.0], [6.0, -7.0]])
    v = rng.normal(0, 1, (5, 2))
    nom = RLNominal(gated, prm)
    nom.reset(goals)
    lqr = make_nominal("lqr", prm)
    lqr.reset(goals)
    u_lqr = lqr(p, v)
    expected = contact_gate(u_lqr, p, nom.spec, prm)
    got = nom(p, v)
    np.testing.assert_allclose(got, expected, atol=1e-7)  # the residual is 1e-9 * pi(o)
    # the pair in contact lost its inward components, so the gate did act here
    assert not np.allclose(expected, u_lqr)


def test_rl_tune_gated_front_shares_one_front_between_models(tmp_path, monkeypatch):
    import json

    import rl_tune

    other = tmp_path / "other"
    respec("shipped", {"residual_park_speed": 1.0}, other)  # another model, the same gate
    cache = tmp_path / "cache"
    out = tmp_path / "tune.json"
    argv = ["rl_tune.py", "--model", str(other), "--gated-front", "--front-of", "shipped",
            "--trials", "1", "--block", "1", "--seed", "2", "--cache", str(cache),
            "--json", str(out)]
    monkeypatch.setattr(sys, "argv", argv)
    assert rl_tune.main() == 0
    rows = sorted(p.name for p in (cache / "seed2").iterdir())
    assert [r for r in rows if r.startswith("gated_")] == sorted(
        f"gated_shipped_q{q:g}" for q in rl_tune.GAINS
    )  # the front is built from --front-of, not from --model
    res = json.loads(out.read_text())
    assert set(res) >= {"pcca", "centralized"}
    assert res["pcca"]["blocks"][0]["reference_gain"] in rl_tune.GAINS
    monkeypatch.setattr(sys, "argv", ["rl_tune.py", "--model", "shipped", "--front-of", "x"])
    with pytest.raises(SystemExit, match="--front-of needs --gated-front"):
        rl_tune.main()
