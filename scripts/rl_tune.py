"""Tuning a learned nominal against the LQR front on blocks of a tuning seed (issue 11).

    python scripts/rl_tune.py --model runs/RUN --trials 400 --block 100 --seed 2

The bar of ``scripts/rl_front.py`` (>= 99 % converged, t_mean at least 1 s below the fastest
gain whose h_min is at least as good) is a worst-case statistic of 100 trials, so one block of
100 says little about the next. This runs the front and the model on ``--trials`` trials of
``--seed`` once (cached, the same Monte Carlo as ``rl_front.py``) and applies the bar to every
consecutive block of ``--block`` trials (trial k depends only on (seed, k)), printing per filter
the margin of each block (``ref Q*``: the model is safer than every gain, so the reference is
the safest gain Q), the smallest, how many blocks meet the whole bar (convergence included),
and the model's 5 % quantile of per-trial h_min. Tune
on a seed the final evaluation does not use (issue 11: seed 2; seeds 1 and 3 are held out).

``--gated-front``: the front is the LQR(q) with the model's contact gate (``rl_front.py
--gated-front``); ``--front-of MODEL`` takes that gate from another model, so candidates that
carry the same gate share one cached front (the front's residual is 1e-9 pi(o), whichever
network it is).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
from rl_front import FILTERS, GAINS, gated_front_nominals, verdict

from cbf_marl.montecarlo import TableConfig, run_tables, summarize
from cbf_marl.params import scaled_params


def per_trial(trials: int, seed: int, nominal: str, q: float, cache: Path, jobs: int) -> dict:
    """Per filter, the per-trial result dicts of one row (the Monte Carlo of rl_front.py)."""
    params = replace(scaled_params(5), lqr_q=q)
    cfg = TableConfig(
        trials=trials, seed=seed, policies=FILTERS, nominal=nominal, tables=(1,), params=params
    )
    run = run_tables(cfg, cache, n_jobs=jobs, progress=False, write=False)
    return {f: run.results[(1, f)] for f in FILTERS}


def block_row(results: list[dict], block: int) -> dict:
    s = summarize(results)
    return {"success": block - s["n_no_converge"], "t_mean": s["t_mean"], "h_min": s["h_min"]}


def fmt(x: float | None) -> str:
    return "none" if x is None else f"{x:+.2f}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", required=True, help="rl:MODEL (a run directory or model.zip)")
    ap.add_argument("--trials", type=int, default=400)
    ap.add_argument("--block", type=int, default=100)
    ap.add_argument("--seed", type=int, default=2)
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--cache", default="results/rl_tune")
    ap.add_argument("--json", default=None, help="also write the numbers to this file")
    ap.add_argument("--gated-front", action="store_true",
                    help="the front is LQR(q) with the contact gate (rl_front.py --gated-front)")
    ap.add_argument("--front-of", default=None,
                    help="with --gated-front: take the gate from this model instead of --model "
                         "(one front shared by candidates with the same gate)")
    args = ap.parse_args()
    if args.front_of and not args.gated_front:
        raise SystemExit("--front-of needs --gated-front")
    if args.block < 1 or args.trials % args.block:
        raise SystemExit("--trials must be a positive multiple of --block")
    cache = Path(args.cache) / f"seed{args.seed}"
    if args.gated_front:
        front = {
            q: per_trial(args.trials, args.seed, nominal, 0.2, row_cache, args.jobs)
            for q, (nominal, row_cache) in gated_front_nominals(
                args.front_of or args.model, cache
            ).items()
        }
    else:
        front = {
            q: per_trial(args.trials, args.seed, "lqr", q, cache / f"lqr_q{q:g}", args.jobs)
            for q in GAINS
        }
    name = args.model.strip("/").replace("/", "_")  # one cache directory per model
    model = per_trial(
        args.trials, args.seed, f"rl:{args.model}", 0.2, cache / f"model_{name}", args.jobs
    )
    out: dict = {"model": args.model, "trials": args.trials, "seed": args.seed}
    for f in FILTERS:
        margins, rows = [], []
        for b in range(0, args.trials, args.block):
            sl = slice(b, b + args.block)
            m = block_row(model[f][sl], args.block)
            v = verdict(m, {q: block_row(front[q][f][sl], args.block) for q in GAINS}, args.block)
            margins.append(v["margin_s"] if v["margin_s"] is not None else float("-inf"))
            rows.append({**m, **v})
        h = np.array([r["h_min"] for r in model[f]])
        out[f] = {
            "blocks": rows,
            "min_margin": min(margins),
            "blocks_met": sum(r["meets_bar"] for r in rows),
            "h_min_q05": float(np.quantile(h, 0.05)),
            "all": block_row(model[f], args.trials),
        }
        cells = ", ".join(
            f"{r['success']}/{args.block} {fmt(r['t_mean'])}/{r['h_min']:.3f} "
            f"ref {r['reference_gain']}{'*' * r['safer_than_front']} {fmt(r['margin_s'])}"
            for r in rows
        )
        print(f"{f:12s} bar met in {out[f]['blocks_met']}/{len(rows)} blocks, "
              f"min margin {min(margins):+.2f}  h_min q05 {out[f]['h_min_q05']:.3f}  "
              f"[{cells}]")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
