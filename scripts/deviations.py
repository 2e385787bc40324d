"""Back each open choice of the paper with a run that changes that one choice (Table I).

The paper leaves open: the arena wall's soft-constraint form and weight, the least-infeasible
method, LQR continuous or discrete, the low-pass filter's start, the trial sampler, and whether
h_min counts the initial instant. For each, this script reruns Table I (100 trials, seed 0,
same trials for every variant unless the variant is the sampler) with only that choice changed
and writes ``docs/results/deviations.md`` plus ``docs/results/deviations.json``.

Usage: ``python scripts/deviations.py [--trials 100] [--seed 0] [--jobs -1] [--out docs]``
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

from cbf_marl.montecarlo import TrialSpec, run_trials, summarize
from cbf_marl.params import ArenaParams
from cbf_marl.policies import POLICIES, display_name
from cbf_marl.scenarios import sample_trials

COLS = ("t_mean", "t_max", "h_min", "n_no_converge", "n_infeasible")


def run_variant(policies, trials, params, nominal="lqr", options=None, jobs=-1):
    """Table I rows of ``policies`` on ``trials`` (plus h_min over t > 0 only)."""
    options = options or {}
    specs = [
        TrialSpec.make(p, sc, params, nominal, options.get(p, {}))
        for p in policies
        for sc in trials
    ]
    res = run_trials(specs, jobs)
    rows = {}
    for i, p in enumerate(policies):
        rs = res[i * len(trials) : (i + 1) * len(trials)]
        row = summarize(rs)
        row["h_min_after_start"] = min(r["h_min_after_start"] for r in rs)
        rows[p] = row
    return rows


def fmt(x, col):
    if x is None:
        return "-"
    if col.startswith("h_min"):
        return f"{x:.3f}"
    if col.startswith("t_"):
        return f"{x:.2f}"
    return str(x)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=-1)
    ap.add_argument("--out", default="docs/results")
    args = ap.parse_args()

    base = ArenaParams()
    trials = sample_trials(args.trials, args.seed, base)
    all_p = list(POLICIES)
    joint = ["ccs2", "pcca", "pcca_lpf"]
    variants = [
        (
            "baseline",
            "our defaults (rho = 1000, others' walls in CCS2/PCCA copies, least-"
            "infeasible by the sum of squared violations, continuous LQR, LPF seeded with "
            "first error, joint sampler)",
            dict(policies=all_p),
        ),
        (
            "wall_rho_10",
            "wall slack weight rho = 10 (softer wall)",
            dict(policies=all_p, params=dataclasses.replace(base, wall_weight=10.0)),
        ),
        (
            "wall_rho_1e5",
            "wall slack weight rho = 1e5 (stiffer wall)",
            dict(policies=all_p, params=dataclasses.replace(base, wall_weight=1e5)),
        ),
        (
            "own_wall_only",
            "CCS2/PCCA copies carry only the host's own wall row",
            dict(policies=joint, options={p: {"others_wall": False} for p in joint}),
        ),
        (
            "brake_fallback",
            "DF/DR brake (u_i = -lambda1 v_i) instead of least-infeasible",
            dict(
                policies=["df", "dr"],
                options={p: {"infeasible_fallback": "brake"} for p in ("df", "dr")},
            ),
        ),
        (
            "least_infeasible_linf",
            "DF/DR least-infeasible point by the largest violation first (L-infinity), then "
            "the cost (--policy-option least_infeasible=linf)",
            dict(
                policies=["df", "dr"],
                options={p: {"least_infeasible": "linf"} for p in ("df", "dr")},
            ),
        ),
        (
            "discrete_lqr",
            "discrete-time LQR (ZOH model, same Q, R) as nominal",
            dict(policies=all_p, nominal="lqr:discrete"),
        ),
        (
            "lpf_zero_start",
            "PCCA_0.2 low-pass filter started at w_hat = 0",
            dict(policies=["pcca_lpf"], options={"pcca_lpf": {"lowpass_init": "zero"}}),
        ),
    ]
    results: dict[str, dict] = {}
    timing: dict[str, float] = {}
    for name, _desc, kw in variants:
        t0 = time.perf_counter()
        results[name] = run_variant(
            kw["policies"],
            trials,
            kw.get("params", base),
            kw.get("nominal", "lqr"),
            kw.get("options"),
            args.jobs,
        )
        timing[name] = time.perf_counter() - t0
        print(f"{name}: {timing[name]:.1f} s", flush=True)
    # the sampler: sequential (one agent at a time) instead of joint rejection, other trials
    seq = [
        sample_trials(1, args.seed + 10_000 + k, base, method="sequential")[0]
        for k in range(args.trials)
    ]
    t0 = time.perf_counter()
    results["sequential_sampler"] = run_variant(all_p, seq, base, jobs=args.jobs)
    timing["sequential_sampler"] = time.perf_counter() - t0
    variants.append(
        (
            "sequential_sampler",
            "trials drawn one agent at a time (sequential) instead of jointly",
            {},
        )
    )

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "deviations.json").write_text(
        json.dumps(
            {"trials": args.trials, "seed": args.seed, "results": results, "seconds": timing},
            indent=1,
        )
    )
    lines = [
        "# The paper's open choices, one run each",
        "",
        f"Table I ({args.trials} trials, seed {args.seed}), changing one choice at a time. "
        "Command: `python scripts/deviations.py`. Each cell: t_mean / t_max / h_min / "
        "# no converge / # infeasible.",
        "",
        "| variant | " + " | ".join(display_name(p) for p in all_p) + " |",
        "|---|" + "---|" * len(all_p),
    ]
    for name, desc, _ in variants:
        row = results[name]
        cells = []
        for p in all_p:
            if p in row:
                cells.append(" / ".join(fmt(row[p][c], c) for c in COLS))
            else:
                cells.append("")
        lines.append(f"| **{name}**: {desc} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "h_min counting the initial instant (baseline) vs only t > 0:",
        "",
        "| policy | h_min (t >= 0) | h_min (t > 0) |",
        "|---|---|---|",
    ]
    for p in all_p:
        b = results["baseline"][p]
        lines.append(f"| {display_name(p)} | {b['h_min']:.4f} | {b['h_min_after_start']:.4f} |")
    (out / "deviations.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {out / 'deviations.md'}")


if __name__ == "__main__":
    main()
