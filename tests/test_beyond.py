"""Beyond the paper: mixed populations, policy options, liveness outcomes, scaled arenas,
falsification and the noise sweep. Tiny runs (2-3 trials, short horizons): a few seconds."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from cbf_marl.cli import main
from cbf_marl.montecarlo import TableConfig, run_trial
from cbf_marl.montecarlo.cache import CACHE_FORMAT, TrialCache, policy_dirname
from cbf_marl.montecarlo.outcomes import classify, pair_split, trajectory_extras, trial_outcome
from cbf_marl.montecarlo.report import (
    LIVENESS_CSV_COLUMNS,
    SAFETY_CSV_COLUMNS,
    TABLE_CSV_COLUMNS,
    TRIAL_CSV_COLUMNS,
)
from cbf_marl.montecarlo.tables import row_margin
from cbf_marl.params import scaled_arena_radius
from cbf_marl.params import scaled_params as bench_params
from cbf_marl.policies.spec import canonical_row, option_accepted, row_label
from cbf_marl.scenarios import Scenario

#: two agents swapping places head-on on one line: every symmetric CBF policy stops them
#: nose to nose (a gridlock)
HEAD_ON_SWAP = Scenario([[-5.0, 0.0], [5.0, 0.0]], [[5.0, 0.0], [-5.0, 0.0]])


def read_csv(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    with path.open(newline="") as f:
        r = csv.DictReader(f)
        return list(r.fieldnames or []), list(r)


def table(out: Path, *argv: str) -> int:
    return main(
        [
            "table",
            "--trials",
            "2",
            "--horizon",
            "10",
            "--jobs",
            "1",
            "--no-progress",
            "--out",
            str(out),
            *argv,
        ]
    )


def one_line_error(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    return err


# ----- 1. mixed populations ------------------------------------------------------------------
@pytest.fixture(scope="module")
def mix_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("mix")
    assert table(out, "--policies", "pcca", "--mix", "pcca:4,none:1;dr:3,none:2") == 0
    return out


def test_mix_rows_and_fixed_table_columns(mix_run):
    for t in (1, 2):
        header, rows = read_csv(mix_run / f"table{t}.csv")
        assert header == list(TABLE_CSV_COLUMNS)  # the public interface is unchanged
        assert header == [
            "policy",
            "t_min",
            "t_max",
            "t_mean",
            "h_min",
            "n_no_converge",
            "n_infeasible",
        ]
        assert [r["policy"] for r in rows] == ["pcca", "pcca:4,none:1", "dr:3,none:2"]
    meta = json.loads((mix_run / "tables.json").read_text())
    assert set(meta["margins"]) == {"pcca", "pcca:4,none:1", "dr:3,none:2"}
    assert "--mix pcca:4,none:1 --mix dr:3,none:2" in meta["command"]
    assert (mix_run / "cache" / "table2" / "pcca-4+none-1").is_dir()
    md = (mix_run / "tables.md").read_text()
    assert "| PCCA:4,none:1 |" in md and "## Collisions by pair type" in md


def test_mix_pair_split_matches_trajectories(mix_run):
    _, trials = read_csv(mix_run / "trials.csv")
    _, safety = read_csv(mix_run / "safety.csv")
    from cbf_marl.scenarios import sample_trials

    scs = sample_trials(2, 0)
    for rec in (r for r in trials if r["table"] == "1" and r["policy"] == "dr:3,none:2"):
        res = run_trial("dr:3,none:2", scs[int(rec["trial"])], max_steps=200)
        d = np.linalg.norm(res.p[:, :, None, :] - res.p[:, None, :, :], axis=-1) ** 2 - 16.0
        want = {
            "h_min_coop": d[:, :3, :3][:, np.triu_indices(3, 1)[0], np.triu_indices(3, 1)[1]],
            "h_min_noncoop": d[:, :3, 3:],
            "h_min_none_none": d[:, 3, 4],
        }
        for col, vals in want.items():
            assert float(rec[col]) == pytest.approx(vals.min(), rel=1e-8, abs=1e-9)
        assert min(float(rec[c]) for c in want) == pytest.approx(float(rec["h_min"]))
    row = next(r for r in safety if r["table"] == "1" and r["policy"] == "pcca")
    assert row["h_min_noncoop"] == "" and row["h_min_coop"] == row["h_min"]


def test_mix_margin_ignores_pairs_of_two_noncooperating_agents():
    # pairs of 3 agents (0,1), (0,2), (1,2); agents 1 and 2 do not cooperate
    res = [
        {"pair_h_min": [0.5, -0.2, -9.0], "h_min": -9.0, "converge_time": None, "infeasible": False}
    ]
    assert row_margin("pcca:1,none:2", res, 3) == pytest.approx(0.2)
    assert row_margin("pcca", res, 3) == pytest.approx(9.0)
    assert pair_split([0.5, -0.2, -9.0], ["pcca", "none", "none"]) == {
        "h_min_coop": None,
        "h_min_noncoop": -0.2,
        "h_min_none_none": -9.0,
    }


def test_mix_spec_helpers():
    assert canonical_row(" pcca,pcca:3,none ") == "pcca:4,none:1"
    assert canonical_row("pcca_lpf") == "pcca_lpf"
    assert row_label("pcca_lpf:3,none:2") == "PCCA_0.2:3,none:2"
    assert policy_dirname("pcca_lpf:3,none:2") == "pcca_lpf-3+none-2"


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["--mix", "centralized:4,none:1"], "centralized"),
        (["--mix", "pcca:3,none:1"], "assigns 4 agents"),
        (["--mix", "pcca"], "policy:count"),
        (["--mix", "warp:4,none:1"], "unknown policy 'warp'"),
    ],
)
def test_bad_mixes_one_line_error(argv, needle, tmp_path, capsys):
    assert table(tmp_path / "bad", *argv) == 2
    assert needle in one_line_error(capsys)


# ----- 2. policy options ---------------------------------------------------------------------
def test_policy_option_reaches_only_the_rows_that_take_it(tmp_path):
    out = tmp_path / "opt"
    assert (
        table(
            out,
            "--policies",
            "centralized,pcca",
            "--mix",
            "df:4,none:1",
            "--tables",
            "1",
            "--policy-option",
            "accel_source=velocity_diff",
            "--policy-option",
            "vel_noise=0.01",
            "--policy-option",
            "accel_tau=None",
        )
        == 0
    )
    meta = json.loads((out / "tables.json").read_text())
    assert meta["policy_options"] == {
        "pcca": {"accel_source": "velocity_diff", "vel_noise": 0.01, "accel_tau": None},
        "df:4,none:1": {"vel_noise": 0.01},
    }
    assert "--policy-option vel_noise=0.01" in meta["command"]
    assert option_accepted("pcca:4,none:1", "lowpass_tau")
    assert not option_accepted("df:4,none:1", "lowpass_tau")
    assert not option_accepted("centralized", "pos_noise")


def test_policy_option_enters_the_cache_key(tmp_path):
    out = tmp_path / "key"
    base = ("--policies", "pcca", "--tables", "1")
    assert table(out, *base) == 0
    cache = TrialCache(out / "cache")
    before = [json.loads(cache.path(1, "pcca", k).read_text())["key"] for k in range(2)]
    with pytest.warns(RuntimeWarning, match="do not match this run"):
        assert table(out, *base, "--policy-option", "vel_noise=0.003") == 0
    after = [json.loads(cache.path(1, "pcca", k).read_text())["key"] for k in range(2)]
    assert not set(before) & set(after)


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["--policy-option", "warp=1"], "no row of this run accepts it"),
        (["--policy-option", "lowpass_tau"], "KEY=VALUE"),
        (["--policies", "pcca", "--policy-option", "accel_source=psychic"], "accel_source"),
    ],
)
def test_bad_policy_options_one_line_error(argv, needle, tmp_path, capsys):
    assert table(tmp_path / "bad", *argv) == 2
    assert needle in one_line_error(capsys)


# ----- 4. liveness outcomes ------------------------------------------------------------------
def test_classify_and_trial_outcome_of_a_gridlock():
    res = run_trial("centralized", HEAD_ON_SWAP, max_steps=400)
    ex = trajectory_extras(res.p, res.v, HEAD_ON_SWAP.goals, 16.0)
    assert max(ex["final_speed"]) < 1e-6 and min(ex["final_dist"]) > 2.9
    r = {
        "converge_time": None,
        "time_to_goal": res.time_to_goal,
        "path_length": res.path_length,
        **ex,
    }
    out = trial_outcome(r, HEAD_ON_SWAP, "centralized", bench_params(2))
    assert out["outcome"] == "gridlock" and out["n_reached"] == 0
    assert out["mean_time_to_goal"] is None
    assert out["mean_path_ratio"] == pytest.approx(0.3, abs=1e-3)  # 3 of 10 travelled
    assert classify(False, [0.01, 0.2]) == "moving"
    assert classify(True, [0.2]) == "converged"


def test_liveness_columns_in_trials_and_liveness_csv(mix_run):
    header, trials = read_csv(mix_run / "trials.csv")
    assert header == list(TRIAL_CSV_COLUMNS)
    for col in (
        "outcome",
        "mean_time_to_goal",
        "max_time_to_goal",
        "mean_path_ratio",
        "max_path_ratio",
    ):
        assert col in header
    assert {r["outcome"] for r in trials} <= {"converged", "gridlock", "moving"}
    for r in trials:
        assert (r["outcome"] == "converged") == (r["converge_time"] != "")
        if r["outcome"] == "converged":
            assert float(r["max_time_to_goal"]) <= float(r["converge_time"]) + 1e-9
            assert int(r["n_reached"]) == 5
        if r["mean_path_ratio"]:
            assert float(r["mean_path_ratio"]) >= 1.0 - 1e-9
    lh, live = read_csv(mix_run / "liveness.csv")
    assert lh == list(LIVENESS_CSV_COLUMNS)
    sh, _ = read_csv(mix_run / "safety.csv")
    assert sh == list(SAFETY_CSV_COLUMNS)
    for row in live:
        mine = [r for r in trials if r["table"] == row["table"] and r["policy"] == row["policy"]]
        n = {o: sum(r["outcome"] == o for r in mine) for o in ("converged", "gridlock", "moving")}
        assert [int(row[f"n_{o}"]) for o in n] == list(n.values())


def test_old_cache_format_is_stale_not_reused(tmp_path):
    cache = TrialCache(tmp_path)
    cache.store(1, "pcca", 0, "k", {"converge_time": 1.0}, 0.0, 0.1)
    path = cache.path(1, "pcca", 0)
    entry = json.loads(path.read_text())
    entry["format"] = CACHE_FORMAT - 1
    path.write_text(json.dumps(entry))
    assert cache.load(1, "pcca", 0, "k") == ("stale", None)


# ----- 5. scale: the arena follows n_agents --------------------------------------------------
def test_n_agents_scales_the_arena(tmp_path):
    out = tmp_path / "n8"
    assert table(out, "--policies", "df", "--n-agents", "8", "--tables", "1", "--horizon", "2") == 0
    meta = json.loads((out / "tables.json").read_text())
    assert meta["params"]["arena_radius"] == pytest.approx(scaled_arena_radius(8))
    assert "--arena-radius" not in meta["command"]
    out2 = tmp_path / "n8fixed"
    assert (
        table(
            out2,
            "--policies",
            "df",
            "--n-agents",
            "8",
            "--tables",
            "1",
            "--horizon",
            "2",
            "--arena-radius",
            "13",
        )
        == 0
    )
    meta = json.loads((out2 / "tables.json").read_text())
    assert meta["params"]["arena_radius"] == 13 and "--arena-radius 13" in meta["command"]
    assert TableConfig().command().endswith("--tables 1,2")


# ----- 3. falsification ----------------------------------------------------------------------
@pytest.fixture(scope="module")
def falsified(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("falsify")
    assert (
        main(
            [
                "falsify",
                "--policy",
                "df",
                "--n-agents",
                "3",
                "--budget",
                "14",
                "--seed",
                "1",
                "--horizon",
                "6",
                "--top-k",
                "2",
                "--no-progress",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    return out


def test_falsify_saves_replayable_worst_scenarios(falsified):
    summary = json.loads((falsified / "falsify.json").read_text())
    assert summary["evaluations"] == 14 and len(summary["worst"]) == 2
    hist = (falsified / "history.csv").read_text().strip().splitlines()
    assert len(hist) == 1 + 14
    w = summary["worst"]
    assert w[0]["h_min"] <= w[1]["h_min"]
    assert w[0]["h_min"] == min(float(line.split(",")[3]) for line in hist[1:])
    params = bench_params(3)
    for item in w:
        sc = Scenario(**json.loads((falsified / item["file"]).read_text()))
        sc.validate(params)
        res = run_trial("df", sc, params, record=False, max_steps=120)
        assert res.h_min == item["h_min"]  # bit-for-bit replay
        assert item["h_min_full"] <= item["h_min"]  # a longer horizon can only go lower


def test_falsify_is_deterministic_for_any_jobs(falsified, tmp_path):
    from cbf_marl.falsify import falsify

    res = falsify("df", 3, budget=14, seed=1, n_jobs=2, horizon=6, top_k=2, replay=False)
    hist = (falsified / "history.csv").read_text().strip().splitlines()[1:]
    assert [f"{i},{r},{g},{fit:.17g}" for i, r, g, fit in res.history] == hist


def test_decode_separates_and_stays_inside():
    from cbf_marl.falsify import decode, encode, squash

    params = bench_params(5)
    x = np.zeros(20)  # every point at the centre: pushed apart deterministically
    sc, overlap = decode(x, 5, params)
    assert overlap == 0 and sc is not None
    sc.validate(params)
    z = np.random.default_rng(0).normal(size=(10, 2)) * 5
    assert np.all(np.linalg.norm(squash(z, 9.0), axis=1) < 9.0)
    sc2, _ = decode(encode(sc, params), 5, params)
    np.testing.assert_allclose(sc2.starts, sc.starts, atol=1e-6)


def test_animate_a_scenario_file(falsified, tmp_path, capsys):
    gif = tmp_path / "w.gif"
    rc = main(
        [
            "animate",
            "--policy",
            "df",
            "--scenario",
            str(falsified / "worst_01.json"),
            "--horizon",
            "1",
            "--stride",
            "10",
            "--out",
            str(gif),
        ]
    )
    assert rc == 0 and gif.is_file()
    assert "scenario" in capsys.readouterr().out


def test_falsify_bad_arguments(tmp_path, capsys):
    assert (
        main(
            [
                "falsify",
                "--policy",
                "centralized:2,none:1",
                "--n-agents",
                "3",
                "--budget",
                "2",
                "--out",
                str(tmp_path),
            ]
        )
        == 2
    )
    assert "centralized" in one_line_error(capsys)
    assert main(["falsify", "--budget", "0", "--out", str(tmp_path)]) == 2
    assert "--budget" in one_line_error(capsys)


# ----- 2. noise sweep ------------------------------------------------------------------------
def test_noise_sweep_velocity_differences_are_exact_without_noise():
    from dataclasses import replace

    from cbf_marl.params import ArenaParams
    from cbf_marl.studies import ACCEL_VARIANTS, noise_sweep

    variants = {k: ACCEL_VARIANTS[k] for k in ("measured", "velocity_diff")}
    rows, recs = noise_sweep(
        2, 0, (0.0, 0.01), variants, params=replace(ArenaParams(), horizon=8.0), n_jobs=1
    )
    assert [(r["variant"], r["level"]) for r in rows] == [
        ("measured", 0.0),
        ("measured", 0.01),
        ("velocity_diff", 0.0),
        ("velocity_diff", 0.01),
    ]
    by = {(r["variant"], r["level"], r["trial"]): r for r in recs}
    for k in range(2):  # under ZOH the velocity difference is the applied acceleration
        assert by["measured", 0.0, k]["h_min"] == pytest.approx(
            by["velocity_diff", 0.0, k]["h_min"], abs=1e-9
        )
    assert all(r["trials"] == 2 for r in rows)


def test_replace_section_is_idempotent(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "scripts"))
    from _docs import replace_section

    doc = tmp_path / "d.md"
    doc.write_text("# Title\n\nintro\n")
    replace_section(doc, "x", "one")
    replace_section(doc, "x", "two")
    text = doc.read_text()
    assert text.count("<!-- x:begin -->") == 1 and "two" in text and "one" not in text
    assert text.startswith("# Title\n\nintro\n")


def test_worst_pair_names_the_cooperating_agent_first():
    from cbf_marl.montecarlo.outcomes import worst_pair

    # agent 0 (none) closes in on agent 1 (pcca); agent 2 (pcca) far away
    p = np.array([[[0.0, 0.0], [5.0, 0.0], [0.0, 8.0]], [[1.5, 0.0], [5.0, 0.0], [0.0, 8.0]]])
    h, k, i, j = worst_pair(p, ["none", "pcca", "pcca"], 16.0)
    assert (k, i, j) == (1, 1, 0) and h == pytest.approx(3.5**2 - 16.0)
    assert worst_pair(p, ["none", "pcca", "pcca"], 16.0, "none_none")[1] == -1
    assert worst_pair(p, ["none", "pcca", "pcca"], 16.0, "coop")[2:] == (1, 2)


def test_figures_of_a_mix_run(mix_run, tmp_path):
    from cbf_marl.montecarlo.report import load_trials_csv
    from cbf_marl.plotting import _save, make_figures, sorted_per_trial

    recs = load_trials_csv(mix_run)
    fig = sorted_per_trial(
        recs, [("one", ["pcca:4,none:1"]), ("two", ["dr:3,none:2"])], "h_min_noncoop"
    )
    assert _save(fig, tmp_path, "mix", ["png"])[0].is_file()
    names = [p.name for p in make_figures(mix_run, tmp_path / "figs", formats=["png"])]
    assert "fig3_hmin.png" in names  # Figs. 2 and 3 label mix rows
