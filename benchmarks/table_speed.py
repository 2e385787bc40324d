"""Step cost of the lock-step batch runner against the per-trial loop, per policy, same run.

    python benchmarks/table_speed.py                      # Table I trials (100, seed 0)
    python benchmarks/table_speed.py --trials 30 --margin 1.05 --policies df,pcca
    python benchmarks/table_speed.py --margins-from DIR/tables.json   # Table II's margins

For each policy: the trials of ``cbf-marl table`` (``sample_trials(trials, seed)``, the paper's
parameters, optional barrier margin as in Table II) run once by
:func:`cbf_marl.montecarlo.run_trial` one by one and once by
:func:`cbf_marl.montecarlo.batch.simulate_batch` in one batch; prints the process CPU time per
control step (all agents) of each, their ratio, the lock-step samples (the longest trial), how
much of the batch's time DAQP took (``qp.solve_stack``), and whether every result dict is
identical. CPU time (``time.process_time``), so the ratio holds on a busy machine too.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace

import cbf_marl.policies.batch_base as batch_base
from cbf_marl.montecarlo.batch import simulate_batch
from cbf_marl.montecarlo.trial import result_dict, run_trial
from cbf_marl.params import ArenaParams
from cbf_marl.policies import POLICIES
from cbf_marl.scenarios import sample_trials

_QP = [0.0, 0]  # seconds in solve_stack, problems


def _timed_solve_stack(H, f, A, lb, solver="daqp"):  # noqa: ANN001, ANN202
    t0 = time.process_time()
    out = _SOLVE_STACK(H, f, A, lb, solver)
    _QP[0] += time.process_time() - t0
    _QP[1] += lb.shape[0]
    return out


_SOLVE_STACK = batch_base.solve_stack


def measure(policy: str, trials: int, seed: int, margin: float) -> dict[str, float | int | bool]:
    prm = replace(ArenaParams(), barrier_margin=margin)
    scenarios = sample_trials(trials, seed, prm)
    t0 = time.process_time()
    ref = [result_dict(run_trial(policy, sc, prm, record=True), prm.true_r_sq) for sc in scenarios]
    t1 = time.process_time()
    _QP[:] = [0.0, 0]
    got = simulate_batch(policy, scenarios, prm)
    t2 = time.process_time()
    steps = sum(r["steps"] for r in ref)
    return {
        "steps": steps,
        "lockstep_samples": max(r["steps"] for r in ref),
        "per_trial_us": (t1 - t0) / steps * 1e6,
        "batch_us": (t2 - t1) / steps * 1e6,
        "per_trial_s": t1 - t0,
        "batch_s": t2 - t1,
        "qp_s": _QP[0],
        "qps": _QP[1],
        "identical": all(json.dumps(a) == json.dumps(b) for a, b in zip(ref, got, strict=True)),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--margin", type=float, default=0.0, help="barrier margin m (Table II)")
    ap.add_argument("--policies", default=",".join(POLICIES))
    ap.add_argument("--margins-from", default=None, metavar="TABLES_JSON",
                    help="each policy with its Table II margin from a cbf-marl table tables.json")
    args = ap.parse_args()
    # the batch's DAQP time (same answers), in the module that calls it
    batch_base.solve_stack = _timed_solve_stack
    margins = {}
    if args.margins_from:
        with open(args.margins_from, encoding="utf-8") as fh:
            margins = json.load(fh)["margins"]
    where = "Table II margins" if margins else f"margin {args.margin:g}"
    print(f"{args.trials} trials, seed {args.seed}, {where}; CPU time per control step")
    print("| policy | steps | lock-step samples | per-trial loop | batch | ratio | DAQP share "
          "of the batch (QPs) | identical |")
    print("|---|---|---|---|---|---|---|---|")
    tot = [0, 0.0, 0.0, 0.0, 0]
    for pol in args.policies.split(","):
        r = measure(pol, args.trials, args.seed, float(margins.get(pol, args.margin)))
        for k, key in enumerate(("steps", "per_trial_s", "batch_s", "qp_s", "qps")):
            tot[k] += r[key]
        print(
            f"| {pol} | {r['steps']} | {r['lockstep_samples']} | {r['per_trial_us']:.1f} us | "
            f"{r['batch_us']:.1f} us | {r['per_trial_us'] / r['batch_us']:.2f}x | "
            f"{r['qp_s'] / r['batch_s']:.0%} ({r['qps']}) | {r['identical']} |",
            flush=True,
        )
    print(
        f"| all | {tot[0]} | | {tot[1] / tot[0] * 1e6:.1f} us | {tot[2] / tot[0] * 1e6:.1f} us | "
        f"{tot[1] / tot[2]:.2f}x | {tot[3] / tot[2]:.0%} ({tot[4]}) | |"
    )
    print(f"CPU seconds: per-trial loop {tot[1]:.2f}, batch {tot[2]:.2f} (DAQP {tot[3]:.2f})")


if __name__ == "__main__":
    main()
