"""DAQP's Python interfaces on the very QPs of the tables: cost per problem and exactness.

    python benchmarks/daqp_interfaces.py [--trials 40] [--steps 600]

Captures every QP the lock-step batch runner solves (``cbf_marl.qp.solve_stack``) on the first
``--trials`` Table I trials of DF, DR, Centralized, CCS2 and PCCA (margin 1, at most ``--steps``
samples), then solves them again with

* ``daqp.solve`` one by one (what the filters call: the reference),
* ``cbf_marl.qp.solve_stack`` (the same calls, solutions copied into one array),
* ``daqp.Model``: ``setup`` once, then ``update(f, A, blower, sense=0)`` and ``solve`` per
  problem (the interface DAQP recommends for repeated solves; the working set is reset),

and prints the process CPU time per problem and how many answers differ from ``daqp.solve``'s
(exit flag, or any bit of x). A faster interface is usable by the tables only with 0 mismatches.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import daqp
import numpy as np

import cbf_marl.policies.batch_base as batch_base
from cbf_marl.montecarlo.batch import simulate_batch
from cbf_marl.params import ArenaParams
from cbf_marl.qp import solve_stack
from cbf_marl.scenarios import sample_trials

_CAPTURED: dict[tuple[int, int], list[tuple[np.ndarray, ...]]] = {}


def _capture(H, f, A, lb, solver="daqp"):  # noqa: ANN001, ANN202
    _CAPTURED.setdefault(A.shape[1:], []).append((H, f.copy(), A.copy(), lb.copy()))
    return solve_stack(H, f, A, lb, solver)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=40)
    ap.add_argument("--steps", type=int, default=600)
    args = ap.parse_args()
    prm = replace(ArenaParams(), barrier_margin=1.0)
    scenarios = sample_trials(args.trials, 0, prm)
    batch_base.solve_stack = _capture
    for pol in ("df", "dr", "centralized", "ccs2", "pcca"):
        simulate_batch(pol, scenarios, prm, max_steps=args.steps)
    batch_base.solve_stack = solve_stack
    print("| QP shape (rows, vars) | problems | daqp.solve | solve_stack | daqp.Model | "
          "Model answers that differ |")
    print("|---|---|---|---|---|---|")
    for shape, parts in _CAPTURED.items():
        H = parts[0][0]
        f = np.concatenate([x[1] for x in parts])
        A = np.concatenate([x[2] for x in parts])
        lb = np.concatenate([x[3] for x in parts])
        K, m = lb.shape
        ub = np.full(m, 1e30)
        t0 = time.process_time()
        ref = [daqp.solve(H, f[k], A[k], ub, lb[k]) for k in range(K)]
        t1 = time.process_time()
        solve_stack(H, f, A, lb)
        t2 = time.process_time()
        model, sense = daqp.Model(), np.zeros(m, dtype=np.intc)
        model.setup(H, f[0], A[0], ub, lb[0], sense)
        got = []
        t3 = time.process_time()
        for k in range(K):
            sense[:] = 0
            model.update(f=f[k], A=A[k], blower=lb[k], sense=sense)
            x, _, flag, _ = model.solve()
            got.append((np.array(x), flag))
        t4 = time.process_time()
        bad = sum(
            r[2] != g[1] or (r[2] == 1 and not np.array_equal(r[0], g[0]))
            for r, g in zip(ref, got, strict=True)
        )
        us = [(b - a) / K * 1e6 for a, b in ((t0, t1), (t1, t2), (t3, t4))]
        print(f"| {shape} | {K} | {us[0]:.2f} us | {us[1]:.2f} us | {us[2]:.2f} us | "
              f"{bad} ({bad / K:.0%}) |", flush=True)


if __name__ == "__main__":
    main()
