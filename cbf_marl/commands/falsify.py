"""``cbf-marl falsify``: CMA-ES search for collision scenarios (see :mod:`cbf_marl.falsify`)."""

from __future__ import annotations

import argparse
import sys

from cbf_marl.commands.paths import check_output_dir
from cbf_marl.falsify import DEFAULT_HORIZON, falsify, write_result


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "falsify",
        help="search starts and goals that minimise a policy's h_min (CMA-ES)",
        description="CMA-ES over the 4N coordinates of the starts and goals (squashed into the "
        "arena, overlaps pushed apart) minimising h_min of the real closed loop, with restarts, "
        "until BUDGET trial evaluations are spent; each generation is evaluated in parallel. "
        "Writes the worst scenarios as OUT/worst_01.json ... (Scenario(**json); replay with "
        "`cbf-marl animate --scenario FILE`), OUT/history.csv and OUT/falsify.json.",
    )
    p.add_argument("--policy", default="pcca", help="registry key or mix spec (default pcca)")
    p.add_argument(
        "--n-agents",
        type=int,
        default=5,
        help="agents (default 5; arena scaled for N > 5 as in `cbf-marl table`)",
    )
    p.add_argument("--budget", type=int, default=2000, help="trial evaluations (default 2000)")
    p.add_argument("--seed", type=int, default=0, help="seed of the search (default 0)")
    p.add_argument("--jobs", type=int, default=1, help="joblib workers (default 1; -1: all)")
    p.add_argument(
        "--horizon",
        type=float,
        default=None,
        help="simulated seconds per evaluation (default 30; the top-k are replayed "
        "over the paper's 100 s too)",
    )
    p.add_argument("--top-k", type=int, default=5, help="worst scenarios saved (default 5)")
    p.add_argument("--sigma", type=float, default=0.5, help="CMA-ES initial step (default 0.5)")
    p.add_argument(
        "--patience",
        type=int,
        default=30,
        help="restart after this many generations without improvement (default 30; "
        "0: only on CMA-ES's own stopping rules)",
    )
    p.add_argument("--out", default=None, help="output directory (default falsify/POLICY)")
    p.add_argument("--no-progress", action="store_true", help="no per-generation line")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    out = args.out
    if out is None:
        out = f"falsify/{args.policy.replace(':', '-').replace(',', '+')}"
    check_output_dir(out, "--out")  # before the search
    if args.budget < 1:
        raise ValueError(f"--budget must be >= 1, got {args.budget}")
    if args.seed < 0:
        raise ValueError(f"--seed must be >= 0, got {args.seed}")
    if args.n_agents < 2:
        raise ValueError(f"--n-agents must be >= 2, got {args.n_agents}")
    if args.jobs == 0:
        raise ValueError("--jobs must be a positive number of workers or -1 (all cores)")
    if args.top_k < 1:
        raise ValueError(f"--top-k must be >= 1, got {args.top_k}")
    if args.patience < 0:
        raise ValueError(f"--patience must be >= 0, got {args.patience}")
    if not args.sigma > 0:
        raise ValueError(f"--sigma must be > 0, got {args.sigma}")
    horizon = DEFAULT_HORIZON if args.horizon is None else args.horizon
    if not horizon > 0:
        raise ValueError(f"--horizon must be > 0, got {horizon}")

    def progress(evals: int, best: float) -> None:
        sys.stderr.write(
            f"\r{args.policy}: {evals}/{args.budget} evaluations, worst h_min {best:.4f}"
        )
        sys.stderr.flush()

    res = falsify(
        args.policy,
        args.n_agents,
        args.budget,
        args.seed,
        n_jobs=args.jobs,
        horizon=horizon,
        top_k=args.top_k,
        sigma0=args.sigma,
        patience=args.patience or None,
        progress=None if args.no_progress else progress,
    )
    if not args.no_progress:
        sys.stderr.write("\n")
    files = write_result(res, out)
    print(
        f"{args.policy}, N = {args.n_agents}: {res.evaluations} evaluations in "
        f"{res.restarts} CMA-ES runs ({res.n_penalised} penalised), {res.wall_seconds:.0f} s"
    )
    for rank, f in enumerate(res.worst, 1):
        full = ""
        if f.h_min_full is not None:
            full = f", over {res.params.horizon:g} s: {f.h_min_full:.4f}"
        print(
            f"  #{rank}: h_min = {f.h_min:.4f} over {res.horizon:g} s{full} "
            f"(evaluation {f.index}, restart {f.restart})"
        )
    print("wrote " + ", ".join(str(f) for f in files))
    return 0
