"""Replay every reproduction of issue 20 (items 1-12) and print, per item, what happened.

Each reproduction runs the real ``cbf-marl`` command (or a few lines of Python) in a fresh
subprocess, in a temporary folder, with a time limit; the line printed is the item, the case,
the exit code (negative: killed by that signal), the seconds it took, and the first line of the
error (a library call: the exception it raised, exit 1) or the check that was made. ``T`` is
the issue's ``table --trials 60 --tables 1 --out O``.

Usage (from the repository root; about 3-6 minutes on 2 cores)::

    python scripts/hardening_replay.py            # every item
    python scripts/hardening_replay.py --items 1,2,10

Only loopback addresses are used (a local ``python -m http.server`` and a closed port). Every
process it starts is ended before it returns.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PY = sys.executable
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
for _k in ("RAY_ADDRESS", "DASK_SCHEDULER_ADDRESS"):
    ENV.pop(_k, None)


def cli(*args: str) -> list[str]:
    return [PY, "-m", "cbf_marl.cli", *args]


def first_line(text: str) -> str:
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    if lines and lines[0].startswith("Traceback"):  # a library call: the exception line
        return "raised " + lines[-1]
    errs = [ln for ln in lines if ": error:" in ln or "Error" in ln]
    return (errs or lines or [""])[0]


def run(cmd: list[str], cwd: Path, timeout: float = 300, env: dict | None = None,
        ) -> tuple[str, float, str, str]:
    """(exit code, seconds, stdout, stderr) of ``cmd``; "timeout" when it had to be killed."""
    t0 = time.monotonic()
    try:
        p = subprocess.run(cmd, cwd=cwd, env=env or ENV, capture_output=True, text=True,
                           timeout=timeout)
        return str(p.returncode), time.monotonic() - t0, p.stdout, p.stderr
    except subprocess.TimeoutExpired as exc:
        out = exc.stdout.decode() if isinstance(exc.stdout, bytes) else (exc.stdout or "")
        err = exc.stderr.decode() if isinstance(exc.stderr, bytes) else (exc.stderr or "")
        return "timeout", time.monotonic() - t0, out, err


_TMP: list[str] = []  # the temporary folder, shown as $TMP


def report(item: str, case: str, rc: str, secs: float, line: str) -> None:
    for t in _TMP:
        line = line.replace(t, "$TMP")
    print(f"{item:>3} | {case:<44} | exit {rc:>7} | {secs:6.1f} s | {line[:170]}", flush=True)


def py(code: str) -> list[str]:
    return [PY, "-c", code]


# ----- the items --------------------------------------------------------------------------------
def T(out: Path, *extra: str) -> list[str]:
    return cli("table", "--trials", "60", "--tables", "1", "--out", str(out), "--no-progress",
               *extra)


def cache_items(tmp: Path) -> None:
    base = tmp / "O"
    rc, s, out, err = run(T(base), tmp)
    report("1-2", "reference run T", rc, s, first_line(out.splitlines()[-2] if out else err))
    ref = (base / "table1.csv").read_bytes()

    def case(item: str, name: str, mutate) -> None:
        o = tmp / f"O_{len(list(tmp.iterdir()))}"
        subprocess.run(["cp", "-r", str(base), str(o)], check=True)
        entry = o / "cache" / "table1" / "df" / "trial_00004.json"
        mutate(entry)
        rc, s, out, err = run(T(o), tmp)
        same = (o / "table1.csv").exists() and (o / "table1.csv").read_bytes() == ref
        warn = [ln for ln in err.splitlines() if "trial_00004" in ln]
        line = warn[0] if warn else first_line(err)
        report(item, name, rc, s, f"table1.csv {'unchanged' if same else 'CHANGED'}; {line}")

    def tamper(field, value):
        def m(p: Path) -> None:
            e = json.loads(p.read_text())
            e["result"][field] = value
            p.write_text(json.dumps(e))
        return m

    case("1", "non-UTF-8 byte in an entry", lambda p: p.write_bytes(b'{"format": 4, \xe9}'))
    case("2", "converge_time 1e6 (horizon 100 s)", tamper("converge_time", 1e6))
    case("2", "h_min NaN", tamper("h_min", float("nan")))
    case("2", "h_min -999", tamper("h_min", -999.0))
    case("2", "pair_h_min of the wrong length", tamper("pair_h_min", [1.0, 2.0]))

    def to_dir(p: Path) -> None:
        p.unlink()
        p.mkdir()
    case("2", "a directory in place of the entry", to_dir)


def output_items(tmp: Path) -> None:
    f = tmp / "afile"
    f.write_text("x")
    cases = [
        ("table --out FILE", cli("table", "--out", str(f))),
        ("table --out FILE/x", cli("table", "--out", str(f / "x"))),
        ("table --out ''", cli("table", "--out", "")),
        ("bench --json FILE/x.json", cli("bench", "--json", str(f / "x.json"))),
        ("animate --out FILE/x.gif", cli("animate", "--out", str(f / "x.gif"))),
        ("train --out FILE", cli("train", "--out", str(f))),
        ("figures --out FILE", cli("figures", "--out", str(f))),
        ("falsify --out FILE", cli("falsify", "--out", str(f))),
    ]
    for name, cmd in cases:
        rc, s, out, err = run(cmd, tmp, timeout=120)
        report("3", name, rc, s, first_line(err))


def descendants(pid: int) -> set[int]:
    """Every process below ``pid`` (Linux /proc): children, grandchildren, ..."""
    out: set[int] = set()
    frontier = {pid}
    while frontier:
        nxt = set()
        for st in Path("/proc").glob("[0-9]*/stat"):
            try:
                ppid = int(st.read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            if ppid in frontier:
                nxt.add(int(st.parent.name))
        out |= nxt
        frontier = nxt
    return out


def alive(pid: int) -> bool:
    """Whether process ``pid`` runs (exists and is no zombie)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


def signal_items(tmp: Path) -> None:
    if not Path("/proc/self/stat").exists():
        report("4", "signals", "-", 0.0, "skipped: needs Linux /proc")
        return
    for sig in (signal.SIGTERM, signal.SIGHUP, signal.SIGKILL):
        out = tmp / f"sig_{sig.name}"
        err_path = tmp / f"sig_{sig.name}.err"
        t0 = time.monotonic()
        with err_path.open("w") as err:
            p = subprocess.Popen(T(out, "--trials", "300", "--policies", "df,dr", "--jobs", "2"),
                                 cwd=tmp, env=ENV, stdout=subprocess.DEVNULL, stderr=err)
            kids: set[int] = set()
            while time.monotonic() - t0 < 120 and p.poll() is None:
                kids = descendants(p.pid)
                if len(list(out.glob("cache/*/*/*.json"))) >= 5 and len(kids) >= 2:
                    break
                time.sleep(0.2)
            p.send_signal(sig)
            rc = p.wait(60)
        deadline = time.monotonic() + 10
        while any(alive(k) for k in kids) and time.monotonic() < deadline:
            time.sleep(0.2)
        left = [k for k in kids if alive(k)]
        for k in left:
            with contextlib.suppress(OSError):
                os.kill(k, signal.SIGKILL)
        kept = len(list(out.glob("cache/*/*/*.json")))
        text = err_path.read_text().strip()
        last = "(SIGKILL: no message possible)" if sig == signal.SIGKILL else (
            text.splitlines()[-1] if text else "")
        report("4", f"table --jobs 2, {sig.name} mid-run", str(rc), time.monotonic() - t0,
               f"{len(left)} of {len(kids)} children left; {kept} entries kept; {last}")
    # train: killed after its first checkpoint, then --resume
    out = tmp / "train"
    args = ["train", "--timesteps", "3840", "--n-envs", "2", "--max-cycles", "40",
            "--no-progress", "--eval-trials", "0", "--checkpoint-every", "1280",
            "--out", str(out)]
    t0 = time.monotonic()
    p = subprocess.Popen(cli(*args), cwd=tmp, env=ENV, stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL)
    from cbf_marl.rl.training import _complete_checkpoint  # the rl extra

    while not any(_complete_checkpoint(c) for c in out.glob("checkpoints/*.zip")) \
            and p.poll() is None and time.monotonic() - t0 < 300:
        time.sleep(0.1)
    p.kill()
    p.wait(30)
    rc, s, so, se = run(cli(*args, "--resume"), tmp)
    said = [ln for ln in so.splitlines() if ln.startswith("resumed")]
    report("4", "train SIGKILLed, then --resume", rc, s, (said or [first_line(se)])[0])


def address_items(tmp: Path) -> None:
    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        closed = sk.getsockname()[1]
    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        http = sk.getsockname()[1]
    srv = subprocess.Popen([PY, "-m", "http.server", str(http), "--bind", "127.0.0.1"],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        for _ in range(100):
            try:
                socket.create_connection(("127.0.0.1", http), timeout=1).close()
                break
            except OSError:
                time.sleep(0.1)
        small = ["--trials", "2", "--horizon", "5"]
        for backend, scheme in (("ray", ""), ("ray", "ray://"), ("dask", "tcp://")):
            addr = f"{scheme}127.0.0.1:{http}"
            rc, s, _, err = run(T(tmp / "a", *small, "--backend", backend, "--address", addr),
                                tmp, timeout=120)
            report("5", f"{backend} --address {scheme}<http.server>", rc, s, first_line(err))
        for var, backend, addr in (("RAY_ADDRESS", "ray", "127.0.0.1:1"),
                                   ("DASK_SCHEDULER_ADDRESS", "dask", f"tcp://127.0.0.1:{closed}"),
                                   ("RAY_ADDRESS", "ray", f"127.0.0.1:{http}"),
                                   ("DASK_SCHEDULER_ADDRESS", "dask", f"tcp://127.0.0.1:{http}")):
            rc, s, _, err = run(T(tmp / "a", *small, "--backend", backend), tmp, timeout=120,
                                env={**ENV, var: addr})
            what = "<http.server>" if str(http) in addr else addr
            report("6", f"{var}={what}", rc, s, first_line(err))
    finally:
        srv.terminate()
        srv.wait(10)


def size_items(tmp: Path) -> None:
    rc, s, _, err = run(py("from cbf_marl import arena_v0; arena_v0.parallel_env(n_agents=100000)"),
                        tmp, timeout=120)
    report("7", "arena_v0.parallel_env(n_agents=100000)", rc, s, first_line(err))
    for name, extra in (("T --trials 1000000000", ["--trials", "1000000000"]),
                        ("T --n-agents 5000", ["--n-agents", "5000"])):
        rc, s, _, err = run(T(tmp / "s", *extra), tmp, timeout=120)
        report("7", name, rc, s, first_line(err))
    code = ("import numpy as np\nfrom cbf_marl.shield import shielded_env\n"
            "e = shielded_env('{p}', n_agents=3); e.reset(seed=0)\n"
            "e.step({{a: np.array([{u}, 0.0]) for a in e.agents}})")
    for pol, u in (("pcca", "1e20"), ("centralized", "1e15")):
        rc, s, _, err = run(py(code.format(p=pol, u=u)), tmp, timeout=120)
        report("8", f"shielded_env('{pol}') nominal {u}", rc, s, first_line(err))
    for kw in ("max_accel=1e300", "arena_radius=1e300"):
        rc, s, _, err = run(py(f"from cbf_marl import arena_v0; arena_v0.parallel_env({kw})"),
                            tmp, timeout=120)
        report("9", f"arena_v0.parallel_env({kw})", rc, s, first_line(err))


def small_items(tmp: Path) -> None:
    t = ["table", "--trials", "2", "--tables", "1", "--horizon", "5", "--no-progress",
         "--jobs", "1", "--out", str(tmp / "t10")]
    cases = [
        ("table --sensing-radius=-inf", cli(*t, "--sensing-radius=-inf")),
        ("table --policies ''", cli(*t, "--policies", "")),
        ("table --policies df,df", cli(*t, "--policies", "df,df")),
        ("table --mix X --mix X", cli(*t, "--mix", "pcca:4,none:1", "--mix", "pcca:4,none:1")),
        ("bench --policies df,df", cli("bench", "--policies", "df,df", "--steps", "1")),
        ("--policy-option sensing_radius + --sensing-r.",
         cli(*t, "--policies", "df", "--policy-option", "sensing_radius=5",
             "--sensing-radius", "10")),
        ("table --out ''", cli("table", "--out", "")),
        ("--scene obstacles --scene-jitter 0.5",
         cli(*t, "--scene", "obstacles", "--scene-jitter", "0.5", "--n-agents", "4")),
        ("--scene antipodal -N 24 --scene-jitter 2",
         cli(*t, "--scene", "antipodal", "--n-agents", "24", "--scene-jitter", "2")),
        ("--scene doorway -N 8 --scene-jitter 2",
         cli(*t, "--scene", "doorway", "--n-agents", "8", "--scene-jitter", "2")),
        ("train --log-std-init nan",
         cli("train", "--timesteps", "64", "--log-std-init", "nan", "--out", str(tmp / "r1"))),
        ("train --reward reward_progress=nan",
         cli("train", "--timesteps", "64", "--reward", "reward_progress=nan",
             "--out", str(tmp / "r2"))),
        ("train --max-accel 0",
         cli("train", "--timesteps", "64", "--max-accel", "0", "--out", str(tmp / "r3"))),
        ("a complex action",
         py("import numpy as np\nfrom cbf_marl import arena_v0\n"
            "e = arena_v0.parallel_env(n_agents=2); e.reset(seed=0)\n"
            "e.step({'agent_0': np.array([1+2j, 0]), 'agent_1': np.zeros(2)})")),
        ("an AEC step for a done agent",
         py("import numpy as np\nfrom cbf_marl import arena_v0\n"
            "e = arena_v0.env(n_agents=2, max_cycles=1); e.reset(seed=0)\n"
            "e.step(np.zeros(2)); e.step(np.zeros(2)); e.step(np.zeros(2))")),
    ]
    for name, cmd in cases:
        rc, s, _, err = run(cmd, tmp, timeout=120)
        left = [d for d in ("r1", "r2", "r3") if (tmp / d).exists()]
        note = f" [left folders: {left}]" if left else ""
        report("10", name, rc, s, first_line(err) + note)


def bug_items(tmp: Path) -> None:
    tests = [
        ("11", "DF/DR obstacle row, N - M - 1 neighbours",
         "tests/test_obstacles.py::test_host_only_obstacle_row_stays_hard_with_n_minus_m_minus_1_"
         "neighbours"),
        ("12", "deadlock_resolution={} reported",
         "tests/test_scenes.py::test_deadlock_resolution_empty_dict_is_on_and_reported"),
    ]
    for item, name, test in tests:
        rc, s, out, _ = run([PY, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(ROOT / test)],
                            ROOT, timeout=300)
        report(item, name, rc, s, (out.strip().splitlines() or [""])[-1])


ITEMS = {"1": cache_items, "3": output_items, "4": signal_items, "5": address_items,
         "7": size_items, "10": small_items, "11": bug_items}
ALIASES = {"2": "1", "6": "5", "8": "7", "9": "7", "12": "11"}


@contextlib.contextmanager
def workdir() -> Iterator[Path]:
    with tempfile.TemporaryDirectory(prefix="cbf_marl_replay_") as d:
        yield Path(d)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--items", default="all", help="comma-separated item numbers (default all)")
    args = ap.parse_args(argv)
    wanted = list(ITEMS) if args.items == "all" else sorted(
        {ALIASES.get(i.strip(), i.strip()) for i in args.items.split(",") if i.strip()},
        key=int)
    unknown = [i for i in wanted if i not in ITEMS]
    if unknown:
        ap.error(f"unknown items {unknown}; known: 1-12")
    print(f"item | {'case':<44} | exit code | time     | first line / what was checked")
    with workdir() as tmp:
        _TMP[:] = [str(tmp)]
        for key in wanted:
            ITEMS[key](tmp)
    return 0


if __name__ == "__main__":
    sys.exit(main())
