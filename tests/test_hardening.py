"""Issue 20: a hostile but realistic user. Corrupt or impossible cache entries, unwritable
outputs, signals, wrong cluster addresses and extreme sizes each give one line (exit 2) or are
survived with nothing lost and nothing wrong in the outputs."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cbf_marl.cli import main
from cbf_marl.montecarlo.cache import EntryBounds, TrialCache, check_result

ROOT = Path(__file__).resolve().parent.parent
BASE = ["--trials", "3", "--policies", "centralized,df", "--tables", "1", "--horizon", "14",
        "--no-progress", "--jobs", "1"]


def table(out: Path, *extra: str) -> int:
    return main(["table", *BASE, "--out", str(out), *extra])


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ref")
    assert table(out) == 0
    return out


@pytest.fixture
def run(reference, tmp_path) -> Path:
    import shutil

    dst = tmp_path / "run"
    shutil.copytree(reference, dst)
    return dst


def _entry(run: Path, policy: str = "df", trial: int = 1) -> tuple[Path, dict]:
    path = TrialCache(run / "cache").path(1, policy, trial)
    return path, json.loads(path.read_text())


def _one_line(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    return lines[0]


# ----- items 1, 2: cache entries validated on load --------------------------------------------
def _tamper(entry: dict, field: str, value) -> dict:
    entry["result"][field] = value
    return entry


BAD_VALUES = [
    ("converge_time", 1e6, "converge_time"),
    ("converge_time", 1.0, "converge_time"),  # not steps * dt
    ("h_min", float("nan"), "h_min"),
    ("h_min", -999.0, "h_min"),
    ("h_min", 1e9, "h_min"),
    ("pair_h_min", [1.0, 2.0], "pair_h_min has 2 entries"),
    ("steps", 10**9, "steps"),
    ("infeasible", "no", "infeasible"),
    ("time_to_goal", [None], "time_to_goal has 1 entries"),
    ("final_speed", [-1.0] * 5, "final_speed"),
    ("collided", True, None),  # flipped: disagrees with h_min (whichever it was)
]


@pytest.mark.parametrize("field, value, needle", BAD_VALUES)
def test_impossible_values_are_named_recomputed_and_never_reach_a_table(
    reference, run, field, value, needle, recwarn
):
    path, entry = _entry(run)
    if field == "collided":
        value = not entry["result"]["collided"]
    path.write_text(json.dumps(_tamper(entry, field, value), allow_nan=True))
    assert table(run) == 0
    msgs = [str(w.message) for w in recwarn if issubclass(w.category, RuntimeWarning)]
    named = [m for m in msgs if str(path) in m]
    assert len(named) == 1, msgs
    assert needle is None or needle in named[0]
    for name in ("table1.csv", "trials.csv"):
        assert (run / name).read_bytes() == (reference / name).read_bytes()
    assert json.loads(path.read_text()) == json.loads(
        (reference / path.relative_to(run)).read_text()
    ) | {"elapsed": json.loads(path.read_text())["elapsed"]}


@pytest.mark.parametrize(
    "content",
    [b'{"format": 4, \xe9}', b"\xff\xfe\x00", b"", b"[1, 2]", b'{"format": 4, "key": 1'],
)
def test_unreadable_bytes_are_named_and_recomputed(reference, run, content, recwarn):
    path, _ = _entry(run, "df", 2)
    path.write_bytes(content)
    assert table(run) == 0
    named = [str(w.message) for w in recwarn if str(path) in str(w.message)]
    assert len(named) == 1
    assert (run / "table1.csv").read_bytes() == (reference / "table1.csv").read_bytes()
    json.loads(path.read_text(encoding="utf-8"))  # rewritten


def test_directory_in_place_of_an_entry_is_survived(reference, run, recwarn):
    path, _ = _entry(run, "centralized", 0)
    path.unlink()
    path.mkdir()
    (path / "x").write_text("keep me")
    assert table(run) == 0
    msgs = [str(w.message) for w in recwarn]
    assert any(str(path) in m and "directory" in m for m in msgs), msgs
    assert (run / "table1.csv").read_bytes() == (reference / "table1.csv").read_bytes()
    assert (path / "x").read_text() == "keep me"  # never deletes what it did not write


def test_check_result_bounds_come_from_the_run():
    from cbf_marl.montecarlo.runner import TrialSpec, run_spec
    from cbf_marl.params import ArenaParams
    from cbf_marl.scenarios import sample_trials

    prm = ArenaParams(horizon=5.0)
    sc = sample_trials(1, 0, prm, 5)[0]
    r = run_spec(TrialSpec.make("df", sc, prm))
    b = EntryBounds.of(prm, sc, None)
    assert check_result(r, b) is None
    assert check_result(r) is None
    assert "beyond the horizon" in check_result(dict(r, steps=101), b)
    assert check_result({**r, "h_min": math.inf}, b) is not None
    assert "missing fields" in check_result({k: v for k, v in r.items() if k != "h_min"})


# ----- item 3 (and 10: --out ""): every output path checked before any work ---------------------
def _cases(tmp: Path):
    f = tmp / "afile"
    f.write_text("x")
    return [
        (["table", "--out", str(f)], "--out", "not a directory"),
        (["table", "--out", str(f / "x")], "--out", "lies under"),
        (["table", "--out", ""], "--out", "empty"),
        (["table", "--out", "/proc/cbf_marl_x"], "--out", "cannot write"),
        (["bench", "--json", str(f / "x.json")], "--json", "lies under"),
        (["bench", "--json", str(tmp)], "--json", "is a directory"),
        (["animate", "--out", str(f / "x.gif")], "--out", "lies under"),
        (["animate", "--out", ""], "--out", "empty"),
        (["demo", "--out", str(f / "x.gif")], "--out", "lies under"),
        (["train", "--out", str(f)], "--out", "not a directory"),
        (["figures", "--out", str(f)], "--out", "not a directory"),
        (["figures", "--from", str(f)], "--out (default FROM/figures)", "lies under"),
        (["falsify", "--out", str(f)], "--out", "not a directory"),
    ]


@pytest.mark.parametrize("k", range(13))
def test_bad_output_paths_fail_before_any_work(k, tmp_path, capsys, monkeypatch):
    """One line naming the flag, exit 2, and no simulation (run_trial is never reached)."""
    import cbf_marl.montecarlo.runner as runner
    import cbf_marl.montecarlo.trial as trial

    def boom(*a, **k):  # pragma: no cover - reaching it is the failure
        raise AssertionError("simulated before checking the output path")

    monkeypatch.setattr(runner, "run_trial", boom)
    monkeypatch.setattr(trial, "_simulate", boom)
    argv, flag, needle = _cases(tmp_path)[k]
    assert main(argv) == 2
    line = _one_line(capsys)
    assert f"error: {flag}" in line and needle in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"]  # nothing created


# ----- item 4: SIGTERM / SIGHUP / SIGKILL of a running table ------------------------------------
def _replay():
    """scripts/hardening_replay.py as a module (its process helpers)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("hardening_replay",
                                                  ROOT / "scripts" / "hardening_replay.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux /proc")
@pytest.mark.parametrize(
    "signame", ["SIGTERM", pytest.param("SIGHUP", marks=pytest.mark.slow), "SIGKILL"]
)
def test_signalled_table_leaves_no_process_and_keeps_finished_trials(signame, tmp_path):
    """A real ``cbf-marl table --jobs 2`` signalled mid-run: every worker and resource tracker
    is gone within 10 s (SIGKILL: the workers' parent watchdog), the finished trials stay in
    the cache, and SIGTERM/SIGHUP exit with 128 + signum and one line."""
    replay = _replay()
    _descendants, _alive = replay.descendants, replay.alive
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    err = (tmp_path / "stderr").open("w")
    proc = subprocess.Popen(
        [sys.executable, "-m", "cbf_marl.cli", "table", "--trials", "300", "--tables", "1",
         "--policies", "df,dr", "--jobs", "2", "--no-progress", "--out", str(out)],
        env=env, stdout=subprocess.DEVNULL, stderr=err, cwd=tmp_path,
    )
    try:
        t0 = time.monotonic()
        kids: set[int] = set()
        while time.monotonic() - t0 < 120:
            kids = _descendants(proc.pid)
            if len(list(out.glob("cache/*/*/*.json"))) >= 5 and len(kids) >= 2:
                break
            assert proc.poll() is None, (tmp_path / "stderr").read_text()
            time.sleep(0.2)
        assert len(kids) >= 2, "no workers started"
        assert proc.poll() is None, "the run ended before the signal"
        proc.send_signal(getattr(signal, signame))
        rc = proc.wait(30)
        deadline = time.monotonic() + 10
        while any(_alive(k) for k in kids) and time.monotonic() < deadline:
            time.sleep(0.2)
        left = [k for k in kids if _alive(k)]
    finally:
        if proc.poll() is None:
            proc.kill()
        err.close()
    for k in left:  # do not leave them behind for the next test either
        os.kill(k, signal.SIGKILL)
    assert not left, f"{len(left)} of {len(kids)} child processes outlived the parent"
    entries = list(out.glob("cache/*/*/*.json"))
    assert len(entries) >= 5
    for f in entries:  # what was kept is complete
        assert check_result(json.loads(f.read_text())["result"]) is None
    if signame != "SIGKILL":
        signum = getattr(signal, signame)
        assert rc == 128 + signum
        last = (tmp_path / "stderr").read_text().strip().splitlines()[-1]
        assert f"terminated by {signame}" in last


# ----- item 4: cbf-marl train resumes from its last checkpoint after a kill ----------------------
TRAIN = ["train", "--timesteps", "3840", "--n-envs", "2", "--max-cycles", "40", "--no-progress",
         "--eval-trials", "0", "--checkpoint-every", "1280"]


def test_killed_training_resumes_from_its_last_checkpoint(tmp_path, capsys):
    pytest.importorskip("stable_baselines3")
    from cbf_marl.rl.training import _complete_checkpoint
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "cbf_marl.cli", *TRAIN, "--out", str(out)],
                            env=dict(os.environ, PYTHONPATH=str(ROOT)),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        t0 = time.monotonic()
        while not any(_complete_checkpoint(c) for c in out.glob("checkpoints/*.zip")):
            assert proc.poll() is None and time.monotonic() - t0 < 300
            time.sleep(0.1)
        proc.kill()  # SIGKILL: nothing can be saved on the way out
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not (out / "model.zip").exists()
    done = sorted(out.glob("checkpoints/*.zip"), key=lambda c: int(c.name.split("_")[1]))
    # the kill may tear the checkpoint being written: make sure the newest one is torn
    torn = out / "checkpoints" / "model_2561_steps.zip"
    torn.write_bytes(done[0].read_bytes()[:300])
    done = [c for c in done if _complete_checkpoint(c)]
    first = [c.name for c in done]
    assert first and "model_3840_steps.zip" not in first
    # another configuration is refused, in one line
    assert main([*TRAIN, "--seed", "7", "--out", str(out), "--resume"]) == 2
    assert "seed differ" in _one_line(capsys)
    with pytest.warns(RuntimeWarning, match="model_2561_steps.zip is incomplete"):
        assert main([*TRAIN, "--out", str(out), "--resume"]) == 0
    said = capsys.readouterr().out
    assert f"resumed from {first[-1]}" in said
    cfg = json.loads((out / "train_config.json").read_text())
    assert cfg["timesteps_done"] >= 3840 and cfg["resumed_from"]["checkpoint"] == first[-1]
    lines = (out / "training_curve.csv").read_text().splitlines()
    steps = [int(ln.split(",")[0]) for ln in lines[1:]]
    assert steps == sorted(steps) and steps[-1] >= 3840 and len(steps) == len(set(steps))
    episodes = [int(ln.split(",")[1]) for ln in lines[1:]]
    assert episodes == sorted(episodes)
    assert (out / "checkpoints" / "model_3840_steps.zip").exists()


def test_resume_needs_checkpoints_and_no_lagrangian(tmp_path, capsys):
    pytest.importorskip("stable_baselines3")
    base = [a for a in TRAIN if a not in ("--checkpoint-every", "1280")]
    assert main([*base, "--out", str(tmp_path / "a"), "--resume"]) == 2
    assert "--resume needs --checkpoint-every" in _one_line(capsys)
    assert main([*TRAIN, "--shield", "none", "--lagrangian", "--cost-limit", "1",
                 "--out", str(tmp_path / "b"), "--resume"]) == 2
    assert "cannot be resumed" in _one_line(capsys)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


# ----- items 5, 6: a protocol-level check of every cluster address (flags and environment) -----
def _free_port() -> int:
    import socket

    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        return sk.getsockname()[1]


@pytest.fixture(scope="module")
def http_port():
    """A local ``python -m http.server`` on 127.0.0.1: it accepts TCP, it is no cluster."""
    import socket

    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "http.server", str(port), "--bind",
                             "127.0.0.1"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        t0 = time.monotonic()
        while time.monotonic() - t0 < 30:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                time.sleep(0.1)
        yield port
    finally:
        proc.terminate()
        proc.wait(10)


@pytest.mark.parametrize("backend, scheme", [("dask", "tcp://"), ("ray", ""), ("ray", "ray://")])
@pytest.mark.parametrize("via", ["flag", "env"])
@pytest.mark.parametrize("target", ["http", "closed"])
def test_every_cluster_address_is_checked_within_15_s(backend, scheme, via, target, http_port,
                                                      tmp_path, capsys, monkeypatch):
    from cbf_marl.montecarlo.parallel import ADDRESS_ENV

    port = http_port if target == "http" else _free_port()
    address = f"{scheme}127.0.0.1:{port}"
    for env in ADDRESS_ENV.values():
        monkeypatch.delenv(env, raising=False)
    extra = ["--backend", backend]
    if via == "flag":
        extra += ["--address", address]
    else:
        monkeypatch.setenv(ADDRESS_ENV[backend], address)
    t0 = time.monotonic()
    assert table(tmp_path / "x", *extra) == 2
    elapsed = time.monotonic() - t0
    line = _one_line(capsys)
    assert address in line and elapsed < 15.0
    if via == "env":
        assert ADDRESS_ENV[backend] in line
    assert ("is not a" in line) if target == "http" else ("cannot connect" in line)
    assert not list(tmp_path.rglob("*.json"))


def _serve_once(payload: bytes):
    """A loopback listener that sends ``payload`` to its first client (a fake endpoint)."""
    import socket
    import threading

    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)

    def run():
        conn, _ = srv.accept()
        with conn:
            conn.sendall(payload)
            conn.settimeout(2)
            try:
                conn.recv(1024)
            except OSError:
                pass
        srv.close()

    threading.Thread(target=run, daemon=True).start()
    return srv.getsockname()[1]


def test_protocol_check_accepts_dask_and_grpc_answers():
    """The check itself without ray/dask: a Dask-style handshake prelude and an HTTP/2
    SETTINGS frame pass; the same bytes for the other backend do not."""
    import struct

    from cbf_marl.montecarlo.parallel import BackendUnavailableError, check_reachable

    dask_hello = struct.pack("<QQQ", 8 * 2 + 40, 1, 40) + b"\x80" * 40
    h2_settings = b"\x00\x00\x06\x04\x00\x00\x00\x00\x00" + b"\x00\x03\x00\x00\x00\x64"
    check_reachable("dask", f"tcp://127.0.0.1:{_serve_once(dask_hello)}", timeout=2)
    check_reachable("ray", f"127.0.0.1:{_serve_once(h2_settings)}", timeout=2)
    check_reachable("ray", f"ray://127.0.0.1:{_serve_once(h2_settings)}", timeout=2)
    with pytest.raises(BackendUnavailableError, match="not a Dask scheduler"):
        check_reachable("dask", f"127.0.0.1:{_serve_once(h2_settings)}", timeout=2)
    with pytest.raises(BackendUnavailableError, match="not a Ray cluster"):
        check_reachable("ray", f"127.0.0.1:{_serve_once(dask_hello)}", timeout=2)


# ----- item 7: sizes checked with the memory they would need, before allocating ------------------
def test_huge_env_is_refused_before_allocating():
    from cbf_marl import arena_v0

    with pytest.raises(ValueError, match=r"n_agents=100000 .* would need about .* of memory"):
        arena_v0.parallel_env(n_agents=100000)


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["--trials", "1000000000"], "--trials 1000000000"),
        (["--n-agents", "5000"], "--n-agents must be in 1..1000"),
    ],
)
def test_huge_tables_are_refused_before_any_trial(argv, needle, tmp_path, capsys, monkeypatch):
    import cbf_marl.scenarios as scenarios

    def boom(*a, **k):  # pragma: no cover - drawing the trials is the failure
        raise AssertionError("the trial set was drawn")

    monkeypatch.setattr(scenarios, "sample_trials", boom)
    assert main(["table", "--out", str(tmp_path / "o"), "--no-progress", *argv]) == 2
    assert needle in _one_line(capsys)
    assert not (tmp_path / "o").exists()


def test_table_memory_estimate_is_linear_in_trials():
    from cbf_marl.montecarlo.config import TableConfig, table_memory_bytes

    cfg = TableConfig(trials=100)
    assert cfg.memory_bytes() == pytest.approx(table_memory_bytes(100, 5, 6, 2))
    assert cfg.memory_bytes(10**9) == pytest.approx(10**7 * cfg.memory_bytes())
    cfg.check_size()  # the paper's run fits anywhere


# ----- item 9: float32-safe limits of every Box bound and observation ----------------------------
@pytest.mark.parametrize("kw", [{"max_accel": 1e300}, {"arena_radius": 1e300}])
def test_values_beyond_float32_are_refused(kw):
    from cbf_marl import arena_v0
    from cbf_marl.params import ArenaParams

    with pytest.raises(ValueError, match=f"{next(iter(kw))} must be at most 1e\\+15"):
        arena_v0.parallel_env(**kw)
    with pytest.raises(ValueError, match=f"{next(iter(kw))} must be at most"):
        ArenaParams(**kw)


def test_largest_allowed_values_keep_spaces_and_observations_finite():
    import numpy as np

    from cbf_marl import arena_v0

    env = arena_v0.parallel_env(n_agents=3, max_accel=1e15, arena_radius=1e15)
    obs, _ = env.reset(seed=0)
    a = env.possible_agents[0]
    assert np.isfinite(env.action_space(a).high).all()
    assert np.isfinite(env.observation_space(a).high[4:6]).all()
    big = {k: env.action_space(k).high.astype(float) for k in env.agents}
    for _ in range(3):
        obs, rew, *_ = env.step(big)
        assert all(np.isfinite(o).all() for o in obs.values())
        assert all(np.isfinite(r) for r in rew.values())


# ----- item 8: a shielded env given a huge finite nominal ----------------------------------------
def test_shield_refuses_a_nominal_it_cannot_filter_and_filters_one_it_can():
    import numpy as np

    from cbf_marl.shield import shielded_env

    for policy in ("pcca", "centralized"):
        env = shielded_env(policy, n_agents=3)
        env.reset(seed=0)
        with pytest.raises(ValueError, match=r"nominal actions of \['agent_0'\] exceed 1e\+06"):
            env.step({a: np.array([1e20 if a == "agent_0" else 0.0, 0.0]) for a in env.agents})
        _, _, _, _, infos = env.step({a: np.array([1e6, 0.0]) for a in env.agents})
        assert all(infos[a]["filter_status"] in (0, 1) for a in env.agents)  # a QP answer
    from cbf_marl import arena_v0

    venv = arena_v0.vector_env(num_envs=2, shield="pcca", n_agents=3)
    venv.reset(seed=0)
    u = np.zeros((2, 3, 2))
    u[1, 2, 0] = 1e20
    with pytest.raises(ValueError, match=r"\[sub-env, agent\] \[\[1, 2\]\]"):
        venv.step(u)


# ----- item 10: the smaller ones, each a one-line error -----------------------------------------
SMALL = [
    (["--sensing-radius=-inf"], "--sensing-radius must be > 0"),
    (["--policies", ""], "--policies needs 'all' or at least one"),
    (["--policies", "df,df"], "--policies names df more than once"),
    (["--mix", "pcca:4,none:1", "--mix", "pcca:4,none:1"], "is given more than once"),
    (["--policies", "df", "--policy-option", "sensing_radius=5", "--sensing-radius", "10"],
     "give the sensing radius once"),
    (["--scene", "obstacles", "--scene-jitter", "0.5", "--n-agents", "4"], "takes no jitter"),
    (["--scene", "antipodal", "--scene-jitter", "2", "--n-agents", "24"],
     "jitter=2 does not fit scene 'antipodal'"),
    (["--scene", "doorway", "--scene-jitter", "2", "--n-agents", "8"],
     "jitter=2 does not fit scene 'doorway'"),
]


@pytest.mark.parametrize("argv, needle", SMALL)
def test_small_table_mistakes_are_one_line(argv, needle, tmp_path, capsys):
    assert main(["table", "--trials", "2", "--horizon", "5", "--no-progress", "--jobs", "1",
                 "--out", str(tmp_path / "o"), *argv]) == 2
    assert needle in _one_line(capsys)
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["--policies", "df,df"], "--policies names df more than once"),
        (["--n-agents", "5,5"], "--n-agents names 5 more than once"),
        (["--sensing-radius=-inf"], "--sensing-radius must be > 0"),
    ],
)
def test_small_bench_mistakes_are_one_line(argv, needle, capsys):
    assert main(["bench", "--steps", "1", *argv]) == 2
    assert needle in _one_line(capsys)


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["--log-std-init", "nan"], "log_std_init must be a number"),
        (["--reward", "reward_progress=nan"], "reward weight reward_progress must be finite"),
        (["--max-accel", "0"], "max_accel must be a finite number > 0"),
    ],
)
def test_small_train_mistakes_leave_no_folder(argv, needle, tmp_path, capsys):
    pytest.importorskip("stable_baselines3")
    assert main(["train", "--timesteps", "64", "--out", str(tmp_path / "o"), *argv]) == 2
    assert needle.replace("must be finite", "must be a finite number") in _one_line(capsys)
    assert not (tmp_path / "o").exists()


def test_complex_actions_and_done_agents_are_value_errors():
    import numpy as np

    from cbf_marl import arena_v0

    env = arena_v0.parallel_env(n_agents=2)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action of agent_0 must be real"):
        env.step({"agent_0": np.array([1 + 2j, 0]), "agent_1": np.zeros(2)})
    venv = arena_v0.vector_env(num_envs=1, n_agents=2)
    venv.reset(seed=0)
    with pytest.raises(ValueError, match="must be real"):
        venv.step(np.zeros((1, 2, 2)) + 1j)
    aec = arena_v0.env(n_agents=2, max_cycles=1)
    aec.reset(seed=0)
    aec.step(np.zeros(2))
    aec.step(np.zeros(2))  # the episode is truncated: both agents are done
    with pytest.raises(ValueError, match="is done .* step it with None"):
        aec.step(np.zeros(2))
    aec.step(None)  # PettingZoo's convention still works
