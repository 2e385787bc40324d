"""Agent-steps per second of the vectorised arena, side by side with VMAS and MPE2, in one run.

Usage (from the repository root)::

    python benchmarks/vector_env.py                 # B = 1024 arenas of N = 5, one process
    python benchmarks/vector_env.py --workers 2     # also two processes at once, the ratio

Every row steps random actions drawn uniformly in the action box (drawn before the clock
starts) for ``--steps`` vector steps after ``--warmup`` untimed ones, ``--repeats`` rounds
over all rows in turn (so that a burst of load on a shared machine hits every row alike; each
row's best round is reported), one process, one thread
(``OMP_NUM_THREADS=1``, threadpoolctl's BLAS limit, ``torch.set_num_threads(1)``), and prints
agent-steps/s (``steps * B * N / seconds``, wall seconds, with ``--cpu`` process CPU seconds;
autoresets included where an episode ends):

* ``arena_v0.vector_env(B)``: plain, and behind the PCCA, Centralized and DF shields;
* ``arena_rl_v0.vector_env(B, shield="pcca")``: the RL face (features, normalised actions);
* VMAS ``navigation`` (CPU, ``num_envs = B``, ``n_agents = N``, continuous actions), if
  ``vmas`` is installed (``pip install -e ".[bench]"``), else the row says "not installed";
* MPE2 ``simple_spread_v4`` (one PettingZoo ParallelEnv, N agents), if ``mpe2`` is installed.

``--batch-solver loop,pdas`` runs every shielded row once per QP path of the batched shield
(``vector_env(..., batch_solver=...)``: ``loop`` the single env's floats, ``pdas`` all QPs of a
step at once, :mod:`cbf_marl.qp_batch`). ``--workers 2`` then prints two more tables:

* the arena rows in one process and, right after, in two processes at once (each its own B
  arenas, started together at a barrier): summed agent-steps/s and their ratio, in wall time
  and in each process's own CPU time (what the processes would give with a free core each:
  on a machine shared with other jobs the wall ratio measures the load, not the code);
* one vector env of B arenas split over the workers (B / 2 each, stepped in lock step from the
  parent: actions out, obs, rewards, ends and infos back through a pipe per step, as
  Gymnasium's ``AsyncVectorEnv`` does) against the same B in one process, wall time.

The measured tables are in docs/env.md ("Vectorised env", Speed).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # before numpy / torch load their thread pools
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import multiprocessing as mp  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from threadpoolctl import threadpool_limits  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from cbf_marl import arena_rl_v0, arena_v0  # noqa: E402

#: the arena rows: label -> (factory of the vector env, action bound)
ARENA_ROWS: dict[str, tuple[str, str | None]] = {
    "arena_v0 plain": ("arena", None),
    "arena_v0 + PCCA shield": ("arena", "pcca"),
    "arena_v0 + Centralized shield": ("arena", "centralized"),
    "arena_v0 + DF shield": ("arena", "df"),
    "arena_rl_v0 + PCCA shield": ("rl", "pcca"),
}


def _arena_runner(  # noqa: ANN202
    kind: str, shield: str | None, B: int, n: int, steps: int, seed: int, bs: str = "loop"
):
    if kind == "arena":
        ve = arena_v0.vector_env(B, shield=shield, n_agents=n, batch_solver=bs)
    else:
        ve = arena_rl_v0.vector_env(B, shield=shield or "none", n_agents=n, batch_solver=bs)
    ve.reset(seed=seed)
    rng = np.random.default_rng(seed)
    lo, hi = ve.single_action_space.low, ve.single_action_space.high
    acts = rng.uniform(lo, hi, (steps, B, n, 2)).astype(np.float32)

    def run(k: int) -> None:
        ve.step(acts[k])

    return run


def _vmas_runner(B: int, n: int, steps: int, seed: int) -> Callable[[int], None] | str:
    try:
        import torch
        import vmas
    except ImportError:
        return "not installed"
    torch.set_num_threads(1)
    env = vmas.make_env(
        "navigation", num_envs=B, device="cpu", continuous_actions=True, n_agents=n, seed=seed
    )
    env.reset()
    g = torch.Generator().manual_seed(seed)
    u = [float(a.u_range) for a in env.agents]
    acts = [
        [(torch.rand(B, 2, generator=g) * 2.0 - 1.0) * u[i] for i in range(n)] for _ in range(steps)
    ]

    def run(k: int) -> None:
        _, _, dones, _ = env.step(acts[k])
        if dones.any():  # reset the finished sub-envs, as the arena's autoreset does
            for i in torch.nonzero(dones).flatten().tolist():
                env.reset_at(i)

    return run


def _mpe2_runner(n: int, steps: int, seed: int) -> Callable[[int], None] | str:
    try:
        from mpe2 import simple_spread_v4
    except ImportError:
        return "not installed"
    env = simple_spread_v4.parallel_env(N=n, continuous_actions=True, max_cycles=10**9)
    env.reset(seed=seed)
    space = env.action_space(env.possible_agents[0])
    rng = np.random.default_rng(seed)
    acts = rng.uniform(space.low, space.high, (steps, n, space.shape[0])).astype(np.float32)
    names = list(env.possible_agents)

    def run(k: int) -> None:
        env.step(dict(zip(names, acts[k], strict=True)))

    return run


#: the clock of the one-process rows (``--cpu``: process CPU time, robust to a busy machine)
_CLOCK: list[Callable[[], float]] = [time.perf_counter]


def _time(
    run: Callable[[int], None], warmup: int, steps: int, clock: Callable[[], float] | None = None
) -> float:
    for k in range(warmup):
        run(k)
    clock = clock or _CLOCK[0]
    t0 = clock()
    for k in range(warmup, warmup + steps):
        run(k)
    return clock() - t0


def _worker(args: tuple) -> tuple[float, float]:  # noqa: ANN001
    kind, shield, B, n, warmup, steps, seed, barrier, bs = args
    with threadpool_limits(1):
        run = _arena_runner(kind, shield, B, n, warmup + steps, seed, bs)
        for k in range(warmup):
            run(k)
        barrier.wait()
        t0, c0 = time.perf_counter(), time.process_time()
        for k in range(warmup, warmup + steps):
            run(k)
        return time.perf_counter() - t0, time.process_time() - c0


def _parallel(
    kind: str, shield: str | None, a: argparse.Namespace, bs: str, workers: int
) -> tuple[float, float]:
    """Summed agent-steps/s of ``workers`` processes stepping their own B arenas at once:
    (in wall time, in each process's own CPU time)."""
    ctx = mp.get_context("spawn")
    with ctx.Manager() as mgr:
        barrier = mgr.Barrier(workers)
        jobs = [
            (kind, shield, a.num_envs, a.n_agents, a.warmup, a.steps, a.seed + w, barrier, bs)
            for w in range(workers)
        ]
        with ctx.Pool(workers) as pool:
            secs = pool.map(_worker, jobs)
    work = a.steps * a.num_envs * a.n_agents
    return sum(work / w for w, _ in secs), sum(work / c for _, c in secs)


def _split_worker(conn, kind: str, shield: str | None, B: int, n: int, seed: int, bs: str):  # noqa: ANN001, ANN201
    """One worker of :func:`_split`: its B arenas, stepped on every actions message."""
    with threadpool_limits(1):
        if kind == "arena":
            ve = arena_v0.vector_env(B, shield=shield, n_agents=n, batch_solver=bs)
        else:
            ve = arena_rl_v0.vector_env(B, shield=shield or "none", n_agents=n, batch_solver=bs)
        ve.reset(seed=seed)
        conn.send(None)
        while (acts := conn.recv()) is not None:
            conn.send(ve.step(acts))
    conn.close()


def _split(kind: str, shield: str | None, a: argparse.Namespace, bs: str) -> tuple[float, float]:
    """(agent-steps/s of one process stepping B arenas, of B split over ``a.workers`` worker
    processes driven in lock step from this one), wall time, the same actions."""
    B, n, T, W, nw = a.num_envs, a.n_agents, a.steps, a.warmup, a.workers
    if B % nw:
        raise ValueError(f"--num-envs {B} must be a multiple of --workers {nw}")
    with threadpool_limits(1):
        run = _arena_runner(kind, shield, B, n, W + T, a.seed, bs)
        secs_one = _time(run, W, T, time.perf_counter)  # wall: the parent mostly waits
    ctx = mp.get_context("spawn")
    Bw = B // nw
    pipes, procs = [], []
    for w in range(nw):
        here, there = ctx.Pipe()
        proc = ctx.Process(
            target=_split_worker, args=(there, kind, shield, Bw, n, a.seed + w * Bw, bs)
        )
        proc.start()
        pipes.append(here)
        procs.append(proc)
    for c in pipes:
        c.recv()
    rng = np.random.default_rng(a.seed)
    lo, hi = (-1.0, 1.0) if kind == "rl" else (-10.0, 10.0)
    acts = rng.uniform(lo, hi, (W + T, B, n, 2)).astype(np.float32)

    def step(k: int) -> None:
        for w, c in enumerate(pipes):
            c.send(acts[k, w * Bw : (w + 1) * Bw])
        for c in pipes:
            c.recv()

    secs_split = _time(step, W, T, time.perf_counter)  # on pipes, its CPU time is not it
    for c in pipes:
        c.send(None)
    for proc in procs:
        proc.join()
    work = T * B * n
    return work / secs_one, work / secs_split


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--num-envs", type=int, default=1024, help="B, arenas per vector env")
    p.add_argument("--n-agents", type=int, default=5, help="N, agents per arena")
    p.add_argument("--steps", type=int, default=50, help="timed vector steps per row")
    p.add_argument("--warmup", type=int, default=5, help="untimed vector steps first")
    p.add_argument("--mpe2-steps", type=int, default=2000, help="timed steps of MPE2's one env")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--repeats",
        type=int,
        default=3,
        help="rounds over all rows in turn; each row's best round is reported (default 3)",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=1,
        help="also run the arena rows in this many processes at once (default 1: no)",
    )
    p.add_argument(
        "--rows",
        default="all",
        help="comma list of arena row labels' shields (plain,pcca,centralized,df,rl) or all",
    )
    p.add_argument(
        "--batch-solver",
        default="loop",
        help="comma list of the shields' QP paths (loop: per QP, the single env's floats; "
        "pdas: all QPs at once, cbf_marl.qp_batch); each shielded row once per path",
    )
    p.add_argument(
        "--cpu",
        action="store_true",
        help="time the one-process rows in process CPU time instead of wall time",
    )
    a = p.parse_args(argv)
    solvers = a.batch_solver.split(",")
    _CLOCK[0] = time.process_time if a.cpu else time.perf_counter
    B, n, T, W = a.num_envs, a.n_agents, a.steps, a.warmup
    want = None if a.rows == "all" else {s.strip() for s in a.rows.split(",")}
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover - torch is in the rl extra
        pass
    R = a.repeats
    rows: list[tuple[str, str, Callable[[int], None] | str, int, int]] = []
    with threadpool_limits(1):
        for label0, (kind, shield) in ARENA_ROWS.items():
            key = "rl" if kind == "rl" else (shield or "plain")
            if want is not None and key not in want:
                continue
            for bs in solvers if shield else solvers[:1]:
                label = label0 if not shield or len(solvers) == 1 else f"{label0} ({bs})"
                run = _arena_runner(kind, shield, B, n, W + R * T, a.seed, bs)
                rows.append((label, f"B = {B}", run, T, B * n))
        vm = _vmas_runner(B, n, W + R * T, a.seed)
        rows.append(("VMAS navigation (CPU)", f"num_envs = {B}", vm, T, B * n))
        mp2 = _mpe2_runner(n, W + R * a.mpe2_steps, a.seed)
        rows.append(("MPE2 simple_spread_v4", "1 env", mp2, a.mpe2_steps, n))
        # every row warmed up, then R rounds over all rows in turn; each row's best round
        best: dict[str, float] = {}
        for _label, _, run, _, _ in rows:
            if not isinstance(run, str):
                _time(run, 0, W)
        for r in range(R):
            for label, _, run, steps, agents in rows:
                if isinstance(run, str):
                    continue
                clock = _CLOCK[0]
                t0 = clock()
                for k in range(W + r * steps, W + (r + 1) * steps):
                    run(k)
                rate = steps * agents / (clock() - t0)
                best[label] = max(best.get(label, 0.0), rate)
                print(f"round {r + 1}: {label}: {rate:,.0f} agent-steps/s", file=sys.stderr)
    results: list[tuple[str, str, float | None, str]] = [
        (
            label,
            batch,
            None if isinstance(run, str) else best[label],
            run if isinstance(run, str) else "",
        )
        for label, batch, run, _, _ in rows
    ]
    vmas_rate = next((r for lbl, _, r, _ in results if lbl.startswith("VMAS")), None)
    load = os.getloadavg()
    print(
        f"N = {n} agents, random actions in the box, one process, one thread, "
        f"{'CPU' if a.cpu else 'wall'} time; best of {R} rounds of {T} timed steps (rows in "
        f"turn) after {W}; load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}\n"
    )
    print("| env | batch | agent-steps/s | / VMAS |")
    print("|---|---|---|---|")
    for label, batch, rate, note in results:
        cell = note if rate is None else f"{rate:,.0f}"
        ratio = "" if rate is None or not vmas_rate else f"{rate / vmas_rate:.2f}x"
        print(f"| {label} | {batch} | {cell} | {ratio} |")
    if a.workers > 1:
        W_ = a.workers
        print(
            f"\n{W_} processes at once, each its own B = {B} arenas, against 1 process run the "
            "same way just before (summed agent-steps/s; wall time, and each process's own "
            "CPU time, which a busy machine does not divide among the processes):\n"
        )
        print(f"| env | 1 process | {W_} processes | ratio | CPU-time ratio |")
        print("|---|---|---|---|---|")
        for label0, (kind, shield) in ARENA_ROWS.items():
            key = "rl" if kind == "rl" else (shield or "plain")
            if want is not None and key not in want:
                continue
            for bs in solvers if shield else solvers[:1]:
                label = label0 if not shield or len(solvers) == 1 else f"{label0} ({bs})"
                one, one_cpu = _parallel(kind, shield, a, bs, 1)
                many, many_cpu = _parallel(kind, shield, a, bs, W_)
                print(
                    f"| {label} | {one:,.0f} | {many:,.0f} | {many / one:.2f}x "
                    f"| {many_cpu / one_cpu:.2f}x |"
                )
        print(
            f"\nOne vector env of B = {B} split over {W_} worker processes (B / {W_} arenas "
            "each, in lock step: the actions out, obs, rewards, ends and infos back through a "
            "pipe per step), against the same B in one process (wall time):\n"
        )
        print(f"| env | 1 process | {W_} workers | ratio |")
        print("|---|---|---|---|")
        for label0, (kind, shield) in ARENA_ROWS.items():
            key = "rl" if kind == "rl" else (shield or "plain")
            if want is not None and key not in want:
                continue
            for bs in solvers if shield else solvers[:1]:
                label = label0 if not shield or len(solvers) == 1 else f"{label0} ({bs})"
                one, split = _split(kind, shield, a, bs)
                print(f"| {label} | {one:,.0f} | {split:,.0f} | {split / one:.2f}x |")


if __name__ == "__main__":
    main()
