"""The LQR gain front under PCCA and Centralized, and a learned nominal against it (issue 11).

    python scripts/rl_front.py --model shipped --trials 100 --seed 1

For every gain lqr_q in 0.2 ... 20 and every filter this is the Table I row of
``cbf-marl table --policies pcca,centralized --tables 1 --trials N --seed S --param lqr_q=Q``
(the same cached Monte Carlo); the model's row is the same with ``--nominal rl:MODEL``. The bar
(per filter): the model converges in >= 99 % of the trials and its mean convergence time is at
least 1 s below that of the fastest gain whose h_min is at least as good as the model's (when
the model is safer than every gain: 1 s below the safest gain, see ``verdict``).
Writes docs/results/rl_front.md and docs/results/rl_front.json (``--out``); caches under
``--cache``/seedS.

``--gated-front``: the front is the LQR(q) *with the model's contact gate* instead (the model's
interface with its residual switched off: ``scripts/rl_respec.py --set accel_scale=1e-9 --set
residual_q=Q``, so u_0 = u_LQR(q) + 1e-9 pi(o), then gated), the stronger baseline for a model
that carries a gate; writes rl_front_gated_seedS.md/.json and leaves rl_front.md alone.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

from rl_respec import respec

from cbf_marl.montecarlo import TableConfig, run_tables
from cbf_marl.params import scaled_params

#: the page's hand-written notes start here; regenerating the page keeps them
KEEP_MARKER = "<!-- hand-written below: kept when scripts/rl_front.py regenerates this page -->"
GAINS = (0.2, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0)
FILTERS = ("pcca", "centralized")
LABEL = {"pcca": "PCCA", "centralized": "Centralized"}


def table_row(trials: int, seed: int, nominal: str, q: float, cache: Path, jobs: int) -> dict:
    params = replace(scaled_params(5), lqr_q=q)
    cfg = TableConfig(
        trials=trials, seed=seed, policies=FILTERS, nominal=nominal, tables=(1,), params=params
    )
    run = run_tables(cfg, cache, n_jobs=jobs, progress=False, write=False)
    out = {}
    for f in FILTERS:
        row = run.rows[1][f]
        out[f] = {
            "success": trials - row["n_no_converge"],
            "t_mean": row["t_mean"],
            "h_min": row["h_min"],
            "command": cfg.command(),
        }
    return out


def gated_front_nominals(model: str, cache: Path) -> dict[float, tuple[str, Path]]:
    """Per gain q, the gated front's nominal (``rl:DIR``: the model's interface with its
    residual switched off, u_0 = u_LQR(q) + 1e-9 pi(o), then the model's contact gate) and its
    cache directory; the respecified models are written under ``cache``."""
    name = model.strip("/").replace("/", "_")
    out = {}
    for q in GAINS:
        row_cache = cache / f"gated_{name}_q{q:g}"
        respec(model, {"accel_scale": 1e-9, "residual_q": q}, row_cache / "model")
        out[q] = (f"rl:{row_cache / 'model'}", row_cache)
    return out


def verdict(model: dict, front: dict[float, dict], trials: int) -> dict:
    """The bar against the front: the reference is the fastest gain whose h_min is at least as
    good as the model's; when the model is safer than every gain (``safer_than_front``), the
    safest gain, which the model must then beat by 1 s as well (a strict Pareto improvement on
    the front's safe end; before this the case counted as not met, with no reference)."""
    ok_h = [q for q in GAINS if front[q]["h_min"] >= model["h_min"]]
    pool = ok_h or [max(GAINS, key=lambda q: front[q]["h_min"])]
    best = min(pool, key=lambda q: front[q]["t_mean"])
    t_best = front[best]["t_mean"]
    t = model["t_mean"]  # None: no trial converged
    return {
        "reference_gain": best,
        "reference_t_mean": t_best,
        "safer_than_front": not ok_h,
        "margin_s": None if t_best is None or t is None else t_best - t,
        "meets_bar": bool(
            model["success"] >= 0.99 * trials
            and t is not None
            and t <= t_best - 1.0
        ),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="shipped", help="rl:MODEL (default shipped); '' for none")
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--cache", default="results/rl_front")
    ap.add_argument("--out", default="docs/results")
    ap.add_argument("--gated-front", action="store_true",
                    help="the front is LQR(q) with the model's contact gate (module docstring)")
    args = ap.parse_args()
    if args.gated_front and not args.model:
        raise SystemExit("--gated-front needs --model (the gate and interface come from it)")
    # one cache directory per (seed, row): a table cache holds one entry per (policy, trial)
    cache = Path(args.cache) / f"seed{args.seed}"
    if args.gated_front:
        front = {
            q: table_row(args.trials, args.seed, nominal, 0.2, row_cache, args.jobs)
            for q, (nominal, row_cache) in gated_front_nominals(args.model, cache).items()
        }
    else:
        front = {
            q: table_row(args.trials, args.seed, "lqr", q, cache / f"lqr_q{q:g}", args.jobs)
            for q in GAINS
        }
    model = None
    if args.model:
        name = args.model.strip("/").replace("/", "_")  # one cache directory per model
        model = table_row(
            args.trials, args.seed, f"rl:{args.model}", 0.2, cache / f"model_{name}", args.jobs
        )
    lines = [
        f"<!-- generated by: python scripts/rl_front.py --model {args.model or repr('')} "
        f"--trials {args.trials} --seed {args.seed}{' --gated-front' * args.gated_front} -->",
        f"{args.trials} trials, `--seed {args.seed}`, 5 agents, 100 s; each cell "
        "t_mean (s) / h_min, and the trials converged when not all."
        + (" The front is the LQR(q) **with the model's contact gate** (`--gated-front`)."
           if args.gated_front else ""),
        "",
        "| lqr_q | " + " | ".join(f"{q:g}" for q in GAINS) + " |",
        "|---|" + "---|" * len(GAINS),
    ]
    for f in FILTERS:
        cells = []
        for q in GAINS:
            r = front[q][f]
            extra = "" if r["success"] == args.trials else f" ({r['success']}/{args.trials})"
            cells.append(f"{r['t_mean']:.2f} / {r['h_min']:.3f}{extra}")
        lines.append(f"| {LABEL[f]} | " + " | ".join(cells) + " |")
    record: dict = {
        "trials": args.trials,
        "seed": args.seed,
        "front": {f"{q:g}": front[q] for q in GAINS},
    }
    if model is not None:
        record["model"] = {"spec": args.model, **model}
        lines += [
            "",
            f"Model `rl:{args.model}`:",
            "",
            "| filter | converged | t_mean (s) | h_min | fastest LQR gain with h_min at "
            "least as good (else the safest) | its t_mean | margin (s) | bar met |",
            "|---|---:|---:|---:|---:|---:|---:|---|",
        ]
        record["verdict"] = {}
        for f in FILTERS:
            v = verdict(model[f], {q: front[q][f] for q in GAINS}, args.trials)
            record["verdict"][f] = v
            m = model[f]
            ref = f"{v['reference_gain']:g}" + (" (safer than every gain)" * v["safer_than_front"])
            t_ref = f"{v['reference_t_mean']:.2f}"
            margin = "–" if v["margin_s"] is None else f"{v['margin_s']:.2f}"
            lines.append(
                f"| {LABEL[f]} | {m['success']}/{args.trials} | "
                f"{'–' if m['t_mean'] is None else format(m['t_mean'], '.2f')} | "
                f"{m['h_min']:.3f} | {ref} | {t_ref} | {margin} | "
                f"{'yes' if v['meets_bar'] else 'no'} |"
            )
    text = "\n".join(lines) + "\n"
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = f"rl_front_gated_seed{args.seed}" if args.gated_front else "rl_front"
    page = out / f"{stem}.md"
    old = page.read_text() if page.exists() else ""
    if KEEP_MARKER in old and not args.gated_front:
        text += "\n" + old[old.index(KEEP_MARKER) :]
    page.write_text(text)
    (out / f"{stem}.json").write_text(json.dumps(record, indent=1) + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
