"""The batched shield's step: B arenas x N agents under random actions, per filter and QP path.

    python benchmarks/batch_shield.py                          # B = 1024, N = 5, every filter
    python benchmarks/batch_shield.py --envs 256 --steps 10 --policies pcca,centralized
    python benchmarks/batch_shield.py --json out.json          # also write the rows

States like the vector env's under random actions: B arenas from ``sample_trials(B, seed)``
(the paper's parameters), each agent's nominal drawn uniformly in the action box (+-10, the
env's ``DEFAULT_MAX_ACCEL``) at every step, filtered, clipped to the box and stepped (ZOH) by
the first ``--batch-solvers`` entry's answer; ``--warmup`` steps untimed, then ``--steps``
timed. Every batched filter (``cbf_marl.policies.batch.batch_filter``) of each QP path steps
on the very same states (PCCA's memory evolves from its own answers), so the paths are compared
on the same QPs in the same run. One thread (BLAS limited, as ``OMP_NUM_THREADS=1``).

Printed per filter and path: CPU ms per batched step, us per agent-step and agent-steps/s of the
filter alone, the breakdown (constraint rows, screen, QP build, QP solve, fallbacks to the
per-trial code, the rest), QPs solved per step, fallbacks per step, the largest |u - u_loop|
against the exact path, and the speed-up against ``loop`` measured in this run. Then the
QP-level comparison on the QPs of the last timed step: DAQP one by one (``qp.solve_stack``),
``qp_batch.solve_stack_pdas`` and, when installed (the ``bench`` extra: ``pip install -e
".[bench]"``), ProxQP's ``dense.BatchQP`` solved by ``solve_in_parallel`` with one thread: us
per QP and the largest difference from DAQP. CPU time (``time.process_time``): ratios hold on a
busy machine; say the load (``uptime``).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections import defaultdict
from collections.abc import Callable
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from cbf_marl.dynamics import step as zoh_step
from cbf_marl.envs.setup import DEFAULT_MAX_ACCEL
from cbf_marl.params import ArenaParams
from cbf_marl.policies import make_policy
from cbf_marl.policies.batch import BatchHostOnly, batch_filter
from cbf_marl.policies.batch_base import BatchFilter, pair_differences
from cbf_marl.policies.batch_joint import _DenseJoint
from cbf_marl.qp import solve_stack
from cbf_marl.qp_batch import BATCH_SOLVERS, solve_stack_pdas
from cbf_marl.scenarios import sample_trials

POLICIES = ("centralized", "df", "dr", "ccs2", "pcca", "pcca_lpf")
PHASES = ("rows", "screen", "QP build", "QP solve", "fallbacks", "rest")

#: the timers' accumulators: (filter id, phase) -> CPU seconds
_CLOCK: dict[tuple[int, str], float] = defaultdict(float)
_COUNT: dict[tuple[int, str], int] = defaultdict(int)
_CAPTURE: dict[int, list[tuple[np.ndarray, ...]]] = {}


def _timed(fn: Callable, phase: str, owner: Callable[[tuple], int]) -> Callable:
    """fn with its CPU time added to (owner(args), phase)."""

    def wrapper(*args: Any, **kw: Any) -> Any:
        t0 = time.process_time()
        out = fn(*args, **kw)
        _CLOCK[owner(args), phase] += time.process_time() - t0
        return out

    return wrapper


def _instrument() -> None:
    """Timers around the batched filters' phases (class methods: every instance)."""
    me = lambda a: id(a[0])  # noqa: E731 - the filter is the first argument
    joint = lambda a: id(a[1])  # noqa: E731 - _DenseJoint.solve(self, bf, ...)
    BatchFilter._terms = _timed(BatchFilter._terms, "rows", me)
    _DenseJoint.screen = _timed(_DenseJoint.screen, "screen", lambda a: a[0]._owner)
    _DenseJoint.fill = _timed(_DenseJoint.fill, "rows", lambda a: id(a[1]))
    _DenseJoint.solve = _timed(_DenseJoint.solve, "build+solve", joint)
    BatchHostOnly.host_rows = _timed(BatchHostOnly.host_rows, "rows", me)
    BatchHostOnly.screen = _timed(BatchHostOnly.screen, "screen", me)
    BatchHostOnly.host_qps = _timed(BatchHostOnly.host_qps, "QP build", me)
    BatchHostOnly.fallback = _timed(BatchHostOnly.fallback, "fallbacks", me)
    solve_qps = BatchFilter.solve_qps

    def counted(self: BatchFilter, H, f, A, lb, item=None):  # noqa: ANN001, ANN202
        _COUNT[id(self), "qps"] += lb.shape[0]
        if _CAPTURE.get(id(self)) is not None:
            Ak = A if item is None else A[item]
            _CAPTURE[id(self)].append((H, f.copy(), Ak.copy(), lb.copy()))
        t0 = time.process_time()
        found, X = solve_qps(self, H, f, A, lb, item)
        _CLOCK[id(self), "QP solve"] += time.process_time() - t0
        _COUNT[id(self), "fallbacks"] += int(np.count_nonzero(~found))
        return found, X

    BatchFilter.solve_qps = counted  # type: ignore[method-assign]


def _fallback_timers(bf: BatchFilter) -> None:
    """Timers around the per-trial code the joint filters hand infeasible QPs to."""
    if isinstance(bf, BatchHostOnly):
        return
    bf.J._owner = id(bf)  # type: ignore[attr-defined]
    qp = getattr(bf, "qp", None) or bf.filt.qp  # type: ignore[attr-defined]
    key = id(bf)
    qp.solve = _timed(qp.solve, "fallbacks", lambda a: key)


def _states(B: int, n: int, seed: int) -> tuple[ArenaParams, np.ndarray, np.ndarray]:
    prm = ArenaParams(n_agents=n) if n != ArenaParams().n_agents else ArenaParams()
    sc = sample_trials(B, seed, prm)
    p = np.stack([s.starts for s in sc]).astype(float)
    return prm, p, np.stack([s.velocities for s in sc]).astype(float)


def run_policy(
    policy: str, B: int, n: int, warmup: int, steps: int, solvers: list[str], seed: int
) -> dict[str, dict[str, Any]]:
    """Every QP path's filter on the same rollout (driven by solvers[0]): the rows printed."""
    prm, p, v = _states(B, n, seed)
    filters = {}
    for bs in solvers:
        bf = batch_filter(make_policy(policy, prm), n, bs)
        if bf is None:
            raise ValueError(f"{policy} has no batched form")
        _fallback_timers(bf)
        bf.reset(B)
        filters[bs] = bf
    a_prev = np.zeros_like(p)
    rng = np.random.default_rng(seed)
    umax = DEFAULT_MAX_ACCEL
    total = defaultdict(float)
    du = defaultdict(float)
    for k in range(warmup + steps):
        timed = k >= warmup
        if k == warmup:
            _CLOCK.clear()
            _COUNT.clear()
        if k == warmup + steps - 1:
            for bf in filters.values():
                _CAPTURE[id(bf)] = []
        u_nom = rng.uniform(-umax, umax, (B, n, 2))
        X, xx = pair_differences(p, v)
        u_ref = None
        for bs, bf in filters.items():
            t0 = time.process_time()
            res = bf.step(p, v, a_prev, u_nom, k, X, xx)
            if timed:
                total[bs] += time.process_time() - t0
            if u_ref is None:
                u_ref = res.u
            elif timed:
                du[bs] = max(du[bs], float(np.abs(res.u - u_ref).max()))
        u = np.clip(u_ref, -umax, umax)
        p, v = zoh_step(p, v, u, prm.dt)
        a_prev = u
    rows = {}
    for bs, bf in filters.items():
        key = id(bf)
        c = {ph: _CLOCK[key, ph] for ph in ("rows", "screen", "QP build", "QP solve", "fallbacks")}
        if not isinstance(bf, BatchHostOnly):  # J.solve = QP build + QP solve
            c["QP build"] = _CLOCK[key, "build+solve"] - c["QP solve"]
        c["rest"] = total[bs] - sum(c.values())
        ms = total[bs] / steps * 1e3
        rows[bs] = {
            "ms_per_step": ms,
            "agent_steps_per_s": B * n / (total[bs] / steps),
            "phases_ms": {ph: c[ph] / steps * 1e3 for ph in PHASES},
            "qps_per_step": _COUNT[key, "qps"] / steps,
            "fallbacks_per_step": _COUNT[key, "fallbacks"] / steps,
            "max_du_vs_first": du.get(bs, 0.0),
            "captured": _CAPTURE.pop(key, []),
        }
    return rows


def _best(fn: Callable[[], Any], repeat: int = 3) -> float:
    best = np.inf
    for _ in range(repeat):
        t0 = time.process_time()
        fn()
        best = min(best, time.process_time() - t0)
    return best


def qp_level(captured: list[tuple[np.ndarray, ...]]) -> dict[str, float] | None:
    """us per QP of each solver on one step's QPs, and the largest |x - x_daqp|."""
    if not captured:
        return None
    H = captured[0][0]
    f = np.concatenate([c[1] for c in captured])
    A = np.concatenate([c[2] for c in captured])
    lb = np.concatenate([c[3] for c in captured])
    K = lb.shape[0]
    found, X = solve_stack(H, f, A, lb)
    out = {"qps": K, "daqp_us": _best(lambda: solve_stack(H, f, A, lb)) / K * 1e6}
    out["pdas_us"] = _best(lambda: solve_stack_pdas(H, f, A, lb)) / K * 1e6
    fp, Xp = solve_stack_pdas(H, f, A, lb)
    both = found & fp
    out["pdas_max_dx"] = float(np.abs(Xp[both] - X[both]).max(initial=0.0))
    try:
        from proxsuite import proxqp
    except ImportError:
        return out
    n, m = A.shape[2], A.shape[1]
    ub = np.full(m, 1e30)

    def prox() -> np.ndarray:
        qps = proxqp.dense.BatchQP()
        for k in range(K):
            qp = qps.init_qp_in_place(n, 0, m)
            qp.settings.eps_abs, qp.settings.verbose = 1e-9, False
            qp.init(H, f[k], None, None, A[k], lb[k], ub)
        proxqp.dense.solve_in_parallel(qps, 1)
        return np.array([qps.get(k).results.x for k in range(K)])

    out["proxsuite_us"] = _best(prox, 1) / K * 1e6
    out["proxsuite_max_dx"] = float(np.abs(prox()[found] - X[found]).max(initial=0.0))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", type=int, default=1024, help="B, the batch of arenas")
    ap.add_argument("--agents", type=int, default=5, help="N per arena")
    ap.add_argument("--warmup", type=int, default=40, help="untimed steps first")
    ap.add_argument("--steps", type=int, default=20, help="timed steps")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--policies", default=",".join(POLICIES))
    ap.add_argument("--batch-solvers", default=",".join(BATCH_SOLVERS),
                    help="QP paths compared; the first drives the rollout and is the reference")
    ap.add_argument("--no-qp-level", action="store_true", help="skip the QP-level comparison")
    ap.add_argument("--json", default=None, help="also write the rows to this file")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    solvers = args.batch_solvers.split(",")
    B, n = args.envs, args.agents
    _instrument()
    print(f"B = {B} arenas x N = {n} agents, random actions in +-{DEFAULT_MAX_ACCEL:g}, "
          f"{args.warmup} steps untimed then {args.steps} timed, seed {args.seed}; "
          f"one thread; load {os.getloadavg()[0]:.1f}")
    print("| filter | QP path | ms / step | us / agent-step | agent-steps/s | speed-up | rows | "
          "screen | QP build | QP solve | fallbacks | rest | QPs / step | fallbacks / step | "
          "max abs du |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    out: dict[str, Any] = {"envs": B, "agents": n, "steps": args.steps, "rows": {}}
    with threadpool_limits(1):
        for pol in args.policies.split(","):
            rows = run_policy(pol, B, n, args.warmup, args.steps, solvers, args.seed)
            ref = rows[solvers[0]]["ms_per_step"]
            for bs, r in rows.items():
                ph = " | ".join(f"{r['phases_ms'][p]:.1f}" for p in PHASES)
                us = r["ms_per_step"] * 1e3 / (B * n)
                print(f"| {pol} | {bs} | {r['ms_per_step']:.1f} | {us:.2f} | "
                      f"{r['agent_steps_per_s']:,.0f} "
                      f"| {ref / r['ms_per_step']:.2f}x | {ph} | {r['qps_per_step']:.0f} | "
                      f"{r['fallbacks_per_step']:.1f} | {r['max_du_vs_first']:.1e} |", flush=True)
            cap = rows[solvers[0]].pop("captured")
            for r in rows.values():
                r.pop("captured", None)
            out["rows"][pol] = rows
            if not args.no_qp_level:
                out["rows"][pol]["qp_level"] = qp_level(cap)
    if not args.no_qp_level:
        print("\nQP level, the QPs of the last timed step (us per QP, best of 3; max |x - x_daqp|)")
        print("| filter | QPs | DAQP loop | pdas | ratio | pdas max dx | proxsuite BatchQP | "
              "proxsuite max dx |")
        print("|---|---|---|---|---|---|---|---|")
        for pol, rows in out["rows"].items():
            q = rows.get("qp_level")
            if not q:
                continue
            px = (f"{q['proxsuite_us']:.1f} | {q['proxsuite_max_dx']:.1e}"
                  if "proxsuite_us" in q else "not installed | ")
            print(f"| {pol} | {q['qps']} | {q['daqp_us']:.2f} | {q['pdas_us']:.2f} | "
                  f"{q['daqp_us'] / q['pdas_us']:.2f}x | {q['pdas_max_dx']:.1e} | {px} |")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()
