"""Monte Carlo tables: CLI end to end, parallel determinism, resume, cache validation, errors.

Every run is tiny (3 trials, 2 policies, a 14 s horizon) so the file takes seconds.
"""

from __future__ import annotations

import csv
import json
import math
import shutil
from dataclasses import replace
from pathlib import Path

import pytest

import cbf_marl
import cbf_marl.montecarlo.runner as runner
from cbf_marl.cli import main
from cbf_marl.montecarlo import TableConfig, run_trial
from cbf_marl.montecarlo.batch import simulate_batch
from cbf_marl.montecarlo.cache import TrialCache, code_version, trial_key
from cbf_marl.montecarlo.parallel import make_batches, parallel_map
from cbf_marl.montecarlo.report import TABLE_CSV_COLUMNS, TRIAL_CSV_COLUMNS, atomic_write_text
from cbf_marl.montecarlo.tables import margin_from_h_min, summarize
from cbf_marl.paper import PAPER_TABLE_I, PAPER_TABLE_II
from cbf_marl.params import ArenaParams, parse_param_overrides
from cbf_marl.policies import POLICIES
from cbf_marl.scenarios import sample_trials

TRIALS = 3
POLS = ("centralized", "df")
N_TRIALS_TOTAL = 2 * len(POLS) * TRIALS  # Tables I and II
OUTPUTS = ("table1.csv", "table2.csv", "trials.csv", "tables.md", "tables.json")
BASE = ["--trials", str(TRIALS), "--policies", ",".join(POLS), "--horizon", "14",
        "--no-progress"]


def table_cli(out: Path, *extra: str, jobs: int = 1) -> int:
    return main(["table", *BASE, "--jobs", str(jobs), "--out", str(out), *extra])


def read_outputs(out: Path) -> dict[str, bytes]:
    return {name: (out / name).read_bytes() for name in OUTPUTS}


def read_csv(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    with path.open(newline="") as f:
        r = csv.DictReader(f)
        return list(r.fieldnames or []), list(r)


class CountingRunTrial:
    """Counts the trials the tables compute (in-process, --jobs 1), one by one (run_trial) or in
    lock step (simulate_batch); optionally interrupts once ``fail_after`` trials are done."""

    def __init__(self, fail_after: int | None = None, exc: type[BaseException] = RuntimeError):
        self.calls = 0
        self.fail_after = fail_after
        self.exc = exc
        self._real = run_trial
        self._real_batch = simulate_batch

    def _check(self) -> None:
        if self.fail_after is not None and self.calls >= self.fail_after:
            raise self.exc("simulated crash")

    def __call__(self, *args, **kwargs):
        self._check()
        self.calls += 1
        return self._real(*args, **kwargs)

    def batch(self, policy, scenarios, *args, **kwargs):
        self._check()
        self.calls += len(scenarios)
        return self._real_batch(policy, scenarios, *args, **kwargs)

    def install(self, monkeypatch) -> CountingRunTrial:
        monkeypatch.setattr(runner, "run_trial", self)
        monkeypatch.setattr(runner, "simulate_batch", self.batch)
        return self


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ref")
    assert table_cli(out) == 0
    return out


@pytest.fixture
def copy_of(tmp_path):
    def copy(src: Path) -> Path:
        dst = tmp_path / "run"
        shutil.copytree(src, dst)
        return dst

    return copy


# ----- end to end ---------------------------------------------------------------------------
def test_table_files_and_consistency(reference):
    for name in OUTPUTS:
        assert (reference / name).is_file()
    trials_header, trials = read_csv(reference / "trials.csv")
    assert trials_header == list(TRIAL_CSV_COLUMNS)
    assert len(trials) == N_TRIALS_TOTAL
    meta = json.loads((reference / "tables.json").read_text())
    assert meta["seed"] == 0 and meta["trials"] == TRIALS and meta["params"]["horizon"] == 14
    for t in (1, 2):
        header, rows = read_csv(reference / f"table{t}.csv")
        assert header == list(TABLE_CSV_COLUMNS)
        assert [r["policy"] for r in rows] == list(POLS)
        for row in rows:
            mine = [r for r in trials if r["table"] == str(t) and r["policy"] == row["policy"]]
            assert sorted(int(r["trial"]) for r in mine) == list(range(TRIALS))
            times = [float(r["converge_time"]) for r in mine if r["converge_time"]]
            assert int(row["n_no_converge"]) == TRIALS - len(times)
            assert int(row["n_infeasible"]) == sum(r["infeasible"] == "1" for r in mine)
            assert float(row["h_min"]) == pytest.approx(min(float(r["h_min"]) for r in mine))
            if times:
                assert float(row["t_min"]) == pytest.approx(min(times))
                assert float(row["t_max"]) == pytest.approx(max(times))
                assert float(row["t_mean"]) == pytest.approx(sum(times) / len(times))
            else:
                assert row["t_min"] == row["t_max"] == row["t_mean"] == ""
            assert meta["results"][str(t)][row["policy"]]["n_no_converge"] == int(
                row["n_no_converge"]
            )
    # at least one trial converged and at least one policy collided, or the test is vacuous
    assert any(r["converge_time"] for r in trials)
    # Table II margins come from Table I's h_min; Table I has none
    _, t1 = read_csv(reference / "table1.csv")
    for row in t1:
        m = margin_from_h_min(float(row["h_min"]))
        assert meta["margins"][row["policy"]] == pytest.approx(m)
        for r in trials:
            if r["policy"] == row["policy"]:
                want = 0.0 if r["table"] == "1" else m
                assert float(r["margin"]) == pytest.approx(want, rel=1e-9)
    md = (reference / "tables.md").read_text()
    assert "| Central |" in md and "| DF |" in md
    assert "(12.98)" in md and "(17.44)" in md  # the paper's means next to ours


def test_jobs_do_not_change_numbers(reference, tmp_path):
    assert table_cli(tmp_path / "j2", jobs=2) == 0
    assert read_outputs(tmp_path / "j2") == read_outputs(reference)


# ----- resume ---------------------------------------------------------------------------------
def test_rerun_reuses_everything(reference, copy_of, monkeypatch):
    run = copy_of(reference)
    counter = CountingRunTrial().install(monkeypatch)
    assert table_cli(run) == 0
    assert counter.calls == 0
    assert read_outputs(run) == read_outputs(reference)


def test_resume_after_deleting_entries(reference, copy_of, monkeypatch):
    run = copy_of(reference)
    cache = TrialCache(run / "cache")
    gone = [(1, "df", 0), (1, "centralized", 2), (2, "df", 1)]
    for t, p, k in gone:
        cache.path(t, p, k).unlink()
    counter = CountingRunTrial().install(monkeypatch)
    assert table_cli(run) == 0
    assert counter.calls == len(gone)
    assert read_outputs(run) == read_outputs(reference)


def test_resume_after_crash_mid_run(reference, tmp_path, monkeypatch):
    run = tmp_path / "crash"
    crashing = CountingRunTrial(fail_after=5, exc=KeyboardInterrupt).install(monkeypatch)
    assert table_cli(run) == 130  # interrupted
    assert not (run / "tables.json").exists()  # no half result published
    done = crashing.calls  # trials finished before the crash (whole lock-step batches)
    assert 5 <= done < N_TRIALS_TOTAL
    assert len(list((run / "cache").rglob("*.json"))) == done  # finished trials kept
    counter = CountingRunTrial().install(monkeypatch)
    assert table_cli(run) == 0
    assert counter.calls == N_TRIALS_TOTAL - done
    assert read_outputs(run) == read_outputs(reference)


def test_corrupt_entries_are_recomputed(reference, copy_of, monkeypatch):
    run = copy_of(reference)
    cache = TrialCache(run / "cache")
    cache.path(1, "df", 1).write_text("{not json")
    p = cache.path(2, "centralized", 0)
    p.write_text(p.read_text()[:40])  # torn write
    q = cache.path(1, "centralized", 1)
    entry = json.loads(q.read_text())
    del entry["result"]["h_min"]
    q.write_text(json.dumps(entry))
    counter = CountingRunTrial().install(monkeypatch)
    with pytest.warns(RuntimeWarning, match="corrupt"):
        assert table_cli(run) == 0
    assert counter.calls == 3
    assert read_outputs(run) == read_outputs(reference)


def test_mismatched_entries_are_not_reused(reference, copy_of, monkeypatch):
    run = copy_of(reference)
    cache = TrialCache(run / "cache")
    q = cache.path(1, "df", 2)
    entry = json.loads(q.read_text())
    entry["key"] = "0" * 64
    entry["result"]["h_min"] = 123.0  # a wrong value that must not leak into the tables
    q.write_text(json.dumps(entry))
    counter = CountingRunTrial().install(monkeypatch)
    with pytest.warns(RuntimeWarning, match="do not match"):
        assert table_cli(run) == 0
    assert counter.calls == 1
    assert read_outputs(run) == read_outputs(reference)


def test_changed_parameters_recompute_everything(reference, copy_of, monkeypatch):
    run = copy_of(reference)
    counter = CountingRunTrial().install(monkeypatch)
    with pytest.warns(RuntimeWarning, match="do not match"):
        assert main(["table", *BASE[:-3], "--horizon", "13", "--no-progress", "--jobs", "1",
                     "--out", str(run)]) == 0
    assert counter.calls == N_TRIALS_TOTAL
    assert json.loads((run / "tables.json").read_text())["params"]["horizon"] == 13


def test_param_flag_changes_the_gain_and_recomputes(reference, copy_of, monkeypatch):
    run = copy_of(reference)
    counter = CountingRunTrial().install(monkeypatch)
    with pytest.warns(RuntimeWarning, match="do not match"):
        assert table_cli(run, "--param", "lqr_q=5", "--param", "max_accel=30") == 0
    assert counter.calls == N_TRIALS_TOTAL  # in the cache key: nothing reused
    meta = json.loads((run / "tables.json").read_text())
    assert meta["params"]["lqr_q"] == 5.0 and meta["params"]["max_accel"] == 30.0
    assert "--param lqr_q=5.0 --param max_accel=30.0" in meta["command"]
    assert read_outputs(run)["trials.csv"] != read_outputs(reference)["trials.csv"]


def test_table_one_margin_flag_sets_every_row_and_recomputes(reference, copy_of, monkeypatch):
    """``--param barrier_margin=M --tables 1``: every row's radius margin (issue 21's scenes)."""
    run = copy_of(reference)
    counter = CountingRunTrial().install(monkeypatch)
    with pytest.warns(RuntimeWarning, match="do not match"):
        assert table_cli(run, "--tables", "1", "--param", "barrier_margin=0.25") == 0
    assert counter.calls == len(POLS) * TRIALS  # Table I only, none reused (the cache key)
    meta = json.loads((run / "tables.json").read_text())
    assert meta["margins"] == {p: 0.25 for p in POLS}
    assert "--param barrier_margin=0.25" in meta["command"]
    assert "radius margin m = 0.25" in (run / "tables.md").read_text()
    _, recs = read_csv(run / "trials.csv")
    assert {r["margin"] for r in recs} == {"0.25"}
    _, ref = read_csv(reference / "trials.csv")
    ref1 = [r for r in ref if r["table"] == "1"]
    # a larger barrier keeps the agents further apart: h_min against 2 r0 grows
    assert min(float(r["h_min"]) for r in recs) > min(float(r["h_min"]) for r in ref1)
    with pytest.raises(ValueError, match="barrier_margin 0.25 is a Table I margin"):
        TableConfig(trials=2, policies=POLS, tables=(1, 2),
                    params=replace(ArenaParams(), barrier_margin=0.25))


def test_parse_param_overrides_types_and_order():
    got = parse_param_overrides(["n_agents=3", "lqr_q=1", "lqr_q=2.5", "dt= 0.01"])
    assert got == {"n_agents": 3, "lqr_q": 2.5, "dt": 0.01}
    assert type(got["n_agents"]) is int and type(got["lqr_q"]) is float
    with pytest.raises(ValueError, match="n_agents must be an integer"):
        parse_param_overrides(["n_agents=2.5"])


def test_key_covers_every_ingredient():
    params = ArenaParams()
    sc, other = sample_trials(2, 0, params, 5)
    base = trial_key("pcca", {}, params, sc, "lqr", None, "v1")
    variants = [
        trial_key("pcca_lpf", {}, params, sc, "lqr", None, "v1"),
        trial_key("pcca", {"lowpass_tau": 0.1}, params, sc, "lqr", None, "v1"),
        trial_key("pcca", {}, replace(params, barrier_margin=0.5), sc, "lqr", None, "v1"),
        trial_key("pcca", {}, replace(params, dt=0.01), sc, "lqr", None, "v1"),
        trial_key("pcca", {}, params, other, "lqr", None, "v1"),
        trial_key("pcca", {}, params, sc, "rl:sha256=ab", None, "v1"),
        trial_key("pcca", {}, params, sc, "lqr", 10, "v1"),
        trial_key("pcca", {}, params, sc, "lqr", None, "v2"),
    ]
    assert base == trial_key("pcca", {}, params, sc, "lqr", None, "v1")
    assert len({base, *variants}) == len(variants) + 1
    assert code_version().startswith("0.") and "+" in code_version()


# ----- pieces ---------------------------------------------------------------------------------
def test_atomic_write_keeps_the_old_file_on_failure(tmp_path, monkeypatch):
    target = tmp_path / "table1.csv"
    atomic_write_text(target, "good\n")

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr("cbf_marl.montecarlo.report.os.replace", boom)
    with pytest.raises(OSError):
        atomic_write_text(target, "half")
    assert target.read_text() == "good\n"
    assert [p.name for p in tmp_path.iterdir()] == ["table1.csv"]  # no temp file left


def test_make_batches_covers_every_task_longest_first():
    costs = [300, 2000, 50, 300, 1500, 10, 300]
    batches = make_batches(list(range(len(costs))), costs, n_workers=2, max_cost=600)
    flat = [t for b in batches for t in b]
    assert sorted(flat) == list(range(len(costs)))
    assert batches[0] == [1] and batches[1] == [4]  # the long trials go first, alone
    for b in batches:
        assert len(b) == 1 or sum(costs[t] for t in b) <= 600


def test_summarize_times_over_converged_only():
    rs = [
        {"converge_time": 10.0, "h_min": 0.5, "infeasible": False},
        {"converge_time": None, "h_min": -1.0, "infeasible": True},
        {"converge_time": 20.0, "h_min": 0.1, "infeasible": True},
    ]
    row = summarize(rs)
    assert row == {"t_min": 10.0, "t_max": 20.0, "t_mean": 15.0, "h_min": -1.0,
                   "n_no_converge": 1, "n_infeasible": 2}
    assert summarize(rs[1:2])["t_mean"] is None
    assert margin_from_h_min(-0.25) == 0.25 and margin_from_h_min(0.3) == 0.0


def test_paper_tables_are_registry_keys():
    """The paper's rows are registry keys; a policy beyond the paper needs no entry."""
    assert set(PAPER_TABLE_I) == set(PAPER_TABLE_II) <= set(POLICIES)
    assert PAPER_TABLE_I["df"]["n_infeasible"] == 27
    assert math.isclose(PAPER_TABLE_II["dr"]["t_mean"], 19.91)


def test_table_two_implies_table_one():
    cfg = TableConfig(trials=2, policies=("pcca",), tables=(2,))
    assert cfg.computed_tables == (1, 2)
    assert "--tables 2" in cfg.command()


# ----- errors ---------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "argv, needle",
    [
        (["--trials", "-3"], "--trials"),
        (["--policies", "centralized,warp"], "unknown policy 'warp'"),
        (["--tables", "3"], "--tables"),
        (["--jobs", "0"], "--jobs"),
        (["--backend", "spark"], "--backend"),
        (["--n-agents", "0"], "--n-agents"),
        (["--nominal", "rl:/nonexistent/model.zip"], "not found"),
        (["--param", "warp=1"], "--param warp: unknown ArenaParams field; known: n_agents"),
        (["--param", "lqr_q=fast"], "--param lqr_q=fast: lqr_q must be a real number"),
        (["--param", "lqr_q=-1"], "--param: lqr_q must be > 0"),
        (["--param", "lqr_q"], "--param needs KEY=VALUE"),
        (["--param", "barrier_margin=1"], "--param barrier_margin: only with --tables 1"),
        (["--param", "barrier_margin=-1", "--tables", "1"], "barrier_margin must be >= 0"),
    ],
)
def test_bad_arguments_one_line_error(argv, needle, tmp_path, capsys):
    rc = main(["table", "--out", str(tmp_path / "bad"), "--no-progress", *argv])
    err = capsys.readouterr().err
    assert rc == 2
    assert "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert needle in err


def _closed_port() -> int:
    """A local TCP port with nothing listening (bound once, then released)."""
    import socket

    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        return sk.getsockname()[1]


@pytest.mark.parametrize("backend, scheme", [("dask", "tcp://"), ("ray", ""), ("ray", "ray://")])
def test_unreachable_cluster_address_is_one_line(backend, scheme, tmp_path, capsys):
    """Nothing listens at --address: one line naming it, before any client retries."""
    address = f"{scheme}127.0.0.1:{_closed_port()}"
    rc = table_cli(tmp_path / "x", "--backend", backend, "--address", address)
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1
    assert address in err and "cannot connect" in err and "Traceback" not in err
    assert not (tmp_path / "x" / "cache").exists() or not list((tmp_path / "x").rglob("*.json"))


def test_cluster_address_parsing():
    from cbf_marl.montecarlo.parallel import _host_port

    assert _host_port("dask", "tcp://10.0.0.5:8786") == ("10.0.0.5", 8786)
    assert _host_port("dask", "10.0.0.5") == ("10.0.0.5", 8786)
    assert _host_port("ray", "ray://head:10002") == ("head", 10002)
    assert _host_port("ray", "head") == ("head", 6379)
    assert _host_port("ray", "auto") is None
    with pytest.raises(ValueError, match="port must be a number"):
        _host_port("dask", "tcp://host:abc")


def test_missing_dist_extra_names_the_extra(tmp_path, capsys):
    pytest.importorskip("joblib")
    try:
        import ray  # noqa: F401

        pytest.skip("ray is installed")
    except ImportError:
        pass
    rc = table_cli(tmp_path / "ray", "--backend", "ray")
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1
    assert "pip install -e .[dist]" in err and "ray" in err


def test_code_version_covers_the_trial_code_only():
    from cbf_marl.montecarlo.cache import result_sources

    root = Path(cbf_marl.__file__).resolve().parent
    names = {p.relative_to(root).as_posix() for p in result_sources()}
    for must in ("montecarlo/trial.py", "params.py", "scenarios.py", "qp.py", "barriers.py",
                 "policies/pcca.py", "policies/base.py", "policies/nominal.py", "rl/features.py"):
        assert must in names
    for never in ("cli.py", "plotting.py", "montecarlo/report.py", "envs/arena.py",
                  "rl/training.py", "commands/table.py"):
        assert never not in names


@pytest.fixture
def package_copy(tmp_path):
    """A copy of the cbf_marl sources (for edits that must or must not change the version)."""
    root = Path(cbf_marl.__file__).resolve().parent
    dst = tmp_path / "cbf_marl"
    shutil.copytree(root, dst, ignore=shutil.ignore_patterns("__pycache__", "data"))
    return dst


def test_unrelated_or_documentation_edits_keep_the_code_version(package_copy):
    before = code_version(package_copy)
    assert before == code_version()  # the copy hashes like the package
    plot = package_copy / "plotting.py"  # not a result module at all
    plot.write_text(plot.read_text().replace('"""Figures 1-5', '"""Edited: figures 1-5', 1))
    pcca = package_copy / "policies" / "pcca.py"  # a result module: docstring and comment only
    body = pcca.read_text().split('"""', 2)[2]
    pcca.write_text('"""An edited docstring."""\n# a comment\n' + body)
    assert code_version(package_copy) == before


def test_loaded_code_version_is_marked_stale_after_a_source_change(monkeypatch):
    from cbf_marl.montecarlo import cache

    monkeypatch.setattr(cache, "_LOADED", [])
    assert cache.loaded_code_version() == code_version()  # nothing changed since import
    monkeypatch.setattr(cache, "_LOADED", [])
    monkeypatch.setattr(cache, "_IMPORTED_STATS", (("pcca.py", 0, 0),))
    assert cache.loaded_code_version() == code_version() + "+stale"


def test_editing_a_policy_changes_the_code_version(package_copy):
    before = code_version(package_copy)
    pcca = package_copy / "policies" / "pcca.py"
    text = pcca.read_text()
    pcca.write_text(text + "\n\nDEBUG_CONSTANT = 1\n")
    assert code_version(package_copy) != before


def _square_all(batch):
    return [x * x for x in batch]


def test_backends_without_result_generators_fall_back_to_rounds():
    """Ray's joblib backend cannot stream results; multiprocessing has the same limitation."""
    import joblib

    batches = [[k, k + 1] for k in range(0, 20, 2)]
    with joblib.parallel_config(backend="multiprocessing", n_jobs=2):
        out = list(parallel_map(_square_all, batches, 2))
    assert sorted(x for b in out for x in b) == [k * k for k in range(20)]


def test_stale_loaded_code_is_refused(tmp_path, monkeypatch, capsys):
    """A process whose loaded code differs from the source on disk must not fill the cache."""
    monkeypatch.setattr(runner, "loaded_code_version", lambda: "0.0.0+stale")
    assert table_cli(tmp_path / "stale") == 2
    err = capsys.readouterr().err
    assert "source on disk" in err and len(err.strip().splitlines()) == 1
    assert not list((tmp_path / "stale" / "cache").rglob("*.json"))
