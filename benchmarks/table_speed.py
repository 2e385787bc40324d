"""Step cost of the lock-step batch runner against the per-trial loop, per policy, same run.

    python benchmarks/table_speed.py                      # Table I trials (100, seed 0)
    python benchmarks/table_speed.py --trials 30 --margin 1.05 --policies df,pcca

For each policy: the Table I trials of ``cbf-marl table`` (``sample_trials(trials, seed)``, the
paper's parameters, optional barrier margin as in Table II) run once by
:func:`cbf_marl.montecarlo.run_trial` one by one and once by
:func:`cbf_marl.montecarlo.batch.simulate_batch` in one batch; prints the process CPU time per
control step (all agents) of each, their ratio, and whether every result dict is identical.
CPU time (``time.process_time``), so the ratio holds on a busy machine too.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace

from cbf_marl.montecarlo.batch import simulate_batch
from cbf_marl.montecarlo.trial import result_dict, run_trial
from cbf_marl.params import ArenaParams
from cbf_marl.policies import POLICIES
from cbf_marl.scenarios import sample_trials


def measure(policy: str, trials: int, seed: int, margin: float) -> dict[str, float | int | bool]:
    prm = replace(ArenaParams(), barrier_margin=margin)
    scenarios = sample_trials(trials, seed, prm)
    t0 = time.process_time()
    ref = [result_dict(run_trial(policy, sc, prm, record=True), prm.true_r_sq) for sc in scenarios]
    t1 = time.process_time()
    got = simulate_batch(policy, scenarios, prm)
    t2 = time.process_time()
    steps = sum(r["steps"] for r in ref)
    return {
        "steps": steps,
        "per_trial_us": (t1 - t0) / steps * 1e6,
        "batch_us": (t2 - t1) / steps * 1e6,
        "per_trial_s": t1 - t0,
        "batch_s": t2 - t1,
        "identical": all(json.dumps(a) == json.dumps(b) for a, b in zip(ref, got, strict=True)),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--margin", type=float, default=0.0, help="barrier margin m (Table II)")
    ap.add_argument("--policies", default=",".join(POLICIES))
    args = ap.parse_args()
    print(f"{args.trials} trials, seed {args.seed}, margin {args.margin:g}; CPU time per step")
    print("| policy | steps | per-trial loop | batch | ratio | identical |")
    print("|---|---|---|---|---|---|")
    tot = [0, 0.0, 0.0]
    for pol in args.policies.split(","):
        r = measure(pol, args.trials, args.seed, args.margin)
        tot[0] += int(r["steps"])
        tot[1] += float(r["per_trial_s"])
        tot[2] += float(r["batch_s"])
        print(
            f"| {pol} | {r['steps']} | {r['per_trial_us']:.1f} us | {r['batch_us']:.1f} us | "
            f"{r['per_trial_us'] / r['batch_us']:.2f}x | {r['identical']} |",
            flush=True,
        )
    print(
        f"| all | {tot[0]} | {tot[1] / tot[0] * 1e6:.1f} us | {tot[2] / tot[0] * 1e6:.1f} us | "
        f"{tot[1] / tot[2]:.2f}x | |"
    )


if __name__ == "__main__":
    main()
