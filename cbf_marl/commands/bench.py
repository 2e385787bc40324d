"""``cbf-marl bench``: time whole control steps of the filters (see :mod:`cbf_marl.bench`)."""

from __future__ import annotations

import argparse
import json
import math

from cbf_marl.bench import bench_step
from cbf_marl.commands.paths import check_output_file
from cbf_marl.montecarlo.report import atomic_write_text
from cbf_marl.params import parse_param_overrides
from cbf_marl.policies import POLICIES, get_policy_class


def _csv(kind):
    def parse(text: str):
        try:
            return [kind(x) for x in text.split(",") if x]
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected a comma-separated list, got {text!r}"
            ) from None

    return parse


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="time one control step (all agents' QPs) per policy and N")
    p.add_argument(
        "--policies",
        type=_csv(str),
        default=["pcca", "centralized"],
        help="comma-separated registry keys, or 'all' (default: pcca,centralized)",
    )
    p.add_argument(
        "--n-agents",
        type=_csv(int),
        default=[5, 20, 50],
        help="comma-separated agent counts (default: 5,20,50)",
    )
    p.add_argument("--steps", type=int, default=200, help="timed steps per case (default 200)")
    p.add_argument(
        "--sensing-radius",
        type=float,
        default=math.inf,
        help="each agent's QP holds only the agents within this centre distance (default inf: "
        "the paper's all pairs); needed for N in the hundreds",
    )
    p.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override an ArenaParams field, e.g. lqr_max_speed=6 (the saturated LQR); "
        "repeatable (n_agents: use --n-agents; the arena is scaled to the paper's density)",
    )
    p.add_argument("--solver", default="daqp", help="QP solver (default daqp)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None, help="write the results as a JSON list here")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.json is not None:
        check_output_file(args.json, "--json")  # before any timing
    policies = list(POLICIES) if args.policies == ["all"] else args.policies
    if not policies:
        raise ValueError("--policies needs 'all' or at least one policy name")
    for name in policies:
        get_policy_class(name)  # unknown names: ValueError listing the known ones
    for what, values in (("--policies", policies), ("--n-agents", args.n_agents)):
        dup = sorted({str(v) for v in values if values.count(v) > 1})
        if dup:
            raise ValueError(f"{what} names {', '.join(dup)} more than once")
    if args.steps < 1:
        raise ValueError(f"--steps must be >= 1, got {args.steps}")
    if any(n < 1 for n in args.n_agents):
        raise ValueError(f"--n-agents must be positive, got {args.n_agents}")
    if not args.sensing_radius > 0:  # NaN too
        raise ValueError(f"--sensing-radius must be > 0 (or inf), got {args.sensing_radius}")
    overrides = parse_param_overrides(args.param, forbidden=("n_agents", "arena_radius"))
    rows = []
    radius = args.sensing_radius
    print(
        f"{'policy':<12} {'N':>4} {'radius':>6} {'solver':<9} {'median':>10} {'p99':>10}  "
        "real-time margin"
    )
    for name in policies:
        for n in args.n_agents:
            r = bench_step(name, n, args.steps, args.solver, args.seed, radius, overrides)
            rows.append(r)
            margin = 0.05 / r["median_s"]
            print(
                f"{name:<12} {n:>4} {radius:>6g} {args.solver:<9} {r['median_s'] * 1e6:>8.0f}us "
                f"{r['p99_s'] * 1e6:>8.0f}us  {margin:8.1f}x (dt = 50 ms)",
                flush=True,
            )
    if args.json:
        atomic_write_text(args.json, json.dumps(rows, indent=1))
    return 0
