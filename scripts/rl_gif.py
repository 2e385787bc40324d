"""The GIF of a learned nominal next to the LQR under PCCA on the same trial (issue 11).

    python scripts/rl_gif.py --model shipped --gain 2 --seed 1 --out docs/figures/rl_vs_lqr_pcca.gif

Runs the model and the LQR (Q = gain I4) behind ``--policy`` on the first ``--trials`` trials of
``--seed``, picks the *typical* trial (the one whose convergence-time gain, LQR minus model, is
the median over the trials both converge in: not the best case), and draws it with
``cbf-marl animate --policy P --nominal rl:MODEL --vs lqr --param lqr_q=GAIN --trial K``
(printed, so the GIF can be remade by hand).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace

import numpy as np

from cbf_marl.cli import main as cli
from cbf_marl.montecarlo import run_trial
from cbf_marl.params import scaled_params
from cbf_marl.scenarios import sample_trials


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="shipped", help="rl:MODEL (default shipped)")
    ap.add_argument("--gain", type=float, default=2.0, help="the LQR's lqr_q (default 2)")
    ap.add_argument("--policy", default="pcca")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--stride", type=int, default=3)
    ap.add_argument("--out", default="docs/figures/rl_vs_lqr_pcca.gif")
    args = ap.parse_args()
    params = replace(scaled_params(5), lqr_q=args.gain)
    gains = {}
    for k, sc in enumerate(sample_trials(args.trials, args.seed, params)):
        rl = run_trial(args.policy, sc, params, nominal=f"rl:{args.model}")
        lqr = run_trial(args.policy, sc, params, nominal="lqr")
        if rl.converged and lqr.converged:
            gains[k] = lqr.converge_time - rl.converge_time
    if not gains:
        raise SystemExit("no trial in which both converge")
    median = float(np.median(list(gains.values())))
    trial = min(gains, key=lambda k: (abs(gains[k] - median), k))
    argv = [
        "animate", "--policy", args.policy, "--nominal", f"rl:{args.model}", "--vs", "lqr",
        "--param", f"lqr_q={args.gain:g}", "--seed", str(args.seed), "--trial", str(trial),
        "--stride", str(args.stride), "--out", args.out,
    ]
    print(f"trial {trial}: time gain {gains[trial]:.2f} s (median over {len(gains)} trials "
          f"{median:.2f} s); cbf-marl {' '.join(argv)}")
    return cli(argv)


if __name__ == "__main__":
    sys.exit(main())
