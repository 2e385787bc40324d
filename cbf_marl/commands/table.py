"""``cbf-marl table``: the paper's Monte Carlo Tables I and II (logic in cbf_marl.montecarlo)."""

from __future__ import annotations

import argparse
import ast
import math
import sys
import warnings
from dataclasses import replace
from typing import Any

from cbf_marl.commands import CLIError
from cbf_marl.commands.paths import check_output_dir
from cbf_marl.montecarlo.config import TableConfig
from cbf_marl.montecarlo.parallel import BACKENDS, BackendUnavailableError
from cbf_marl.montecarlo.report import tables_markdown
from cbf_marl.montecarlo.tables import CodeVersionMismatchError, run_tables
from cbf_marl.params import apply_param_overrides, scaled_params
from cbf_marl.policies.spec import option_accepted, parse_mixes, parse_policy_list
from cbf_marl.scenes import SCENES

_HELP_SUPPRESS = argparse.SUPPRESS
#: the largest --n-agents (the help's "up to 1000": the sampler and the cache are measured there)
MAX_TABLE_AGENTS = 1000


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "table",
        help="Monte Carlo Tables I and II of the paper (resumable, parallel)",
        description="Run every policy on the same random trials and write Table I (no radius "
        "margin) and Table II (margin m = |h_min| of Table I per policy) as CSV, Markdown and "
        "JSON, with per-trial records (trials.csv, with gridlock/moving outcomes and per-agent "
        "liveness) and per-row liveness.csv and safety.csv (collisions by pair type). Rows: "
        "--policies and --mix populations. Finished trials are cached in OUT/cache, so a rerun "
        "resumes and only recomputes what is missing or changed.",
    )
    p.add_argument("--trials", type=int, default=100, help="Monte Carlo trials (default 100)")
    p.add_argument("--seed", type=int, default=0, help="seed of the trial set (default 0)")
    p.add_argument(
        "--policies",
        default=None,
        help="'all' or comma-separated registry keys (default all; with --mix, none unless given)",
    )
    p.add_argument(
        "--mix",
        action="append",
        default=[],
        metavar="SPEC",
        help="a mixed population as a row, e.g. pcca:4,none:1 (agents 0-3 PCCA, agent 4 no "
        "filter; counts sum to --n-agents); repeat the flag or separate mixes with ';'",
    )
    p.add_argument(
        "--policy-option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a filter option for every row that accepts it, e.g. accel_source=velocity_diff, "
        "vel_noise=0.01, lowpass_tau=0.1 (VALUE: a Python literal, else a string; repeatable)",
    )
    p.add_argument("--nominal", default="lqr",
                   help="nominal controller: lqr, path (around the obstacles), lqr:discrete, "
                   "lqr:contact_gate=EPS, orca (the orca extra), orca:KEY=VALUE,... or rl:PATH "
                   "(policies.nominal.make_nominal)")
    p.add_argument(
        "--scene",
        default=None,
        choices=list(SCENES),
        help="a named benchmark scene instead of the paper's random trials (docs/scenes.md); "
        "trial k is the scene with the k-th seeded perturbation; --n-agents within the "
        "scene's range; with static obstacles, h_obs_min is a column of the tables and "
        "trials.csv. Deadlock resolution: --policy-option deadlock_resolution=True",
    )
    p.add_argument(
        "--scene-jitter",
        type=float,
        default=None,
        help="radius of the scene's seeded start/goal perturbation (default 0.1; 0: the exact "
        "symmetric scene)",
    )
    p.add_argument(
        "--scene-option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a layout option of the scene, e.g. angle=30, offset=2, width=1.5 (doorway), "
        "blocked=True, n_obstacles=6 (obstacles); repeatable",
    )
    p.add_argument(
        "--n-agents",
        type=int,
        default=5,
        help="agents per trial (default 5); the arena is scaled to keep the paper's density "
        "(cbf_marl.params.scaled_params: R0 = 11 for N <= 5, (R0 - r0) ~ sqrt(N) beyond); "
        "up to 1000 (fast exact sequential sampler; add --sensing-radius beyond ~50)",
    )
    p.add_argument(
        "--sensing-radius",
        type=float,
        default=None,
        help="every row's filter option sensing_radius: an agent's QP holds only the agents "
        "within this centre distance (default: inf, the paper's all pairs)",
    )
    p.add_argument(
        "--arena-radius",
        type=float,
        default=None,
        help="arena radius R0 instead of the density-preserving one (paper: 11)",
    )
    p.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override an ArenaParams field for every row, e.g. lqr_q=1 (the LQR gain front), "
        "max_accel=30; VALUE is converted to the field's type; repeatable; part of the cache "
        "key (n_agents: use --n-agents; barrier_margin=M, the radius margin r^2 = (2 r0)^2 + M "
        "of every row, only with --tables 1: Table II sets its own)",
    )
    p.add_argument("--tables", default="1,2", help="tables to report: 1, 2 or 1,2 (default)")
    p.add_argument("--jobs", type=int, default=-1, help="parallel workers (default -1: all)")
    p.add_argument(
        "--backend", default="loky", help=f"joblib backend: {', '.join(BACKENDS)} (default loky)"
    )
    p.add_argument(
        "--address",
        default=None,
        help="ray/dask cluster address (default: RAY_ADDRESS / DASK_SCHEDULER_ADDRESS, or a "
        "local cluster)",
    )
    p.add_argument("--out", default="results", help="output directory (default results)")
    # advanced: shorter trials for tests and quick looks (the paper's horizon is 100 s)
    p.add_argument("--horizon", type=float, default=None, help=_HELP_SUPPRESS)
    p.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    p.set_defaults(func=run)


def _one_line_warning(message, category, filename, lineno, line=None) -> str:
    """Format a warning as ``cbf-marl table: warning: ...`` (no source line)."""
    return f"cbf-marl table: warning: {message}\n"


def parse_option_value(text: str):  # noqa: ANN201
    """A Python literal (``0.1``, ``None``, ``True``, ``'x'``), else the text as a string."""
    low = text.strip()
    if low.lower() in ("none", "null"):
        return None
    if low.lower() in ("true", "false"):
        return low.lower() == "true"
    try:
        return ast.literal_eval(low)
    except (ValueError, SyntaxError):
        return low


def parse_policy_options(values: list[str], rows: tuple[str, ...]) -> dict[str, dict]:
    """``--policy-option KEY=VALUE`` flags -> per row the options it accepts.

    An option that no row accepts is an error (a typo would otherwise be silently ignored).
    """
    opts = parse_key_values(values, "--policy-option")
    per_row: dict[str, dict] = {}
    for name, value in opts.items():
        takers = [r for r in rows if option_accepted(r, name)]
        if not takers:
            raise ValueError(
                f"--policy-option {name}: no row of this run accepts it ({', '.join(rows)})"
            )
        for r in takers:
            per_row.setdefault(r, {})[name] = value
    return per_row


def parse_key_values(values: list[str], flag: str) -> dict[str, Any]:
    """``KEY=VALUE`` flags as a dict (VALUE: :func:`parse_option_value`)."""
    out: dict[str, Any] = {}
    for item in values:
        key, eq, val = item.partition("=")
        key = key.strip()
        if not eq or not key.isidentifier():
            raise ValueError(f"{flag} needs KEY=VALUE, got {item!r}")
        out[key] = parse_option_value(val)
    return out


def parse_tables(spec: str) -> tuple[int, ...]:
    try:
        tables = tuple(sorted({int(s) for s in spec.split(",") if s.strip()}))
    except ValueError:
        raise ValueError(f"--tables must be 1, 2 or 1,2; got {spec!r}") from None
    if not tables or any(t not in (1, 2) for t in tables):
        raise ValueError(f"--tables must be 1, 2 or 1,2; got {spec!r}")
    return tables


def sensing_option(radius: float | None) -> list[str]:
    """``--sensing-radius R`` as the filter option of every row (none: the paper's inf)."""
    if radius is None or radius == math.inf:
        return []
    if not radius > 0:  # NaN too
        raise ValueError(f"--sensing-radius must be > 0 (or inf), got {radius}")
    return [f"sensing_radius={radius!r}"]


def run(args: argparse.Namespace) -> int:
    check_output_dir(args.out, "--out")  # before any simulation
    if args.trials < 1:
        raise ValueError(f"--trials must be >= 1, got {args.trials}")
    if args.seed < 0:
        raise ValueError(f"--seed must be >= 0, got {args.seed}")
    if not 1 <= args.n_agents <= MAX_TABLE_AGENTS:
        raise ValueError(f"--n-agents must be in 1..{MAX_TABLE_AGENTS}, got {args.n_agents}")
    if args.jobs == 0:
        raise ValueError("--jobs must be a positive number of workers or -1 (all cores)")
    if args.backend not in BACKENDS:
        raise ValueError(f"--backend must be one of {', '.join(BACKENDS)}; got {args.backend!r}")
    params = scaled_params(args.n_agents, arena_radius=args.arena_radius)
    if args.horizon is not None:
        if not args.horizon > 0:
            raise ValueError(f"--horizon must be > 0, got {args.horizon}")
        params = replace(params, horizon=args.horizon)
    params = apply_param_overrides(params, args.param, forbidden=("n_agents",))
    if params.barrier_margin and 2 in parse_tables(args.tables):
        raise ValueError(
            "--param barrier_margin: only with --tables 1 (a Table I margin for every row; "
            "Table II sets each row's margin to |h_min| of its Table I row)"
        )
    mixes = parse_mixes(args.mix)
    if args.policies is None:
        policies = () if mixes else parse_policy_list("all")
    else:
        policies = parse_policy_list(args.policies)  # "" is an error, not "all"
    if args.sensing_radius is not None and any(
        o.partition("=")[0].strip() == "sensing_radius" for o in args.policy_option
    ):
        raise ValueError("give the sensing radius once: --sensing-radius or --policy-option "
                         "sensing_radius=..., not both")
    rows = (*policies, *mixes)
    config = TableConfig(
        trials=args.trials,
        seed=args.seed,
        policies=rows,
        policy_options=parse_policy_options(
            [*args.policy_option, *sensing_option(args.sensing_radius)], rows
        ),
        nominal=args.nominal,
        n_agents=args.n_agents,
        tables=parse_tables(args.tables),
        params=params,
        scene=args.scene,
        scene_jitter=args.scene_jitter,
        scene_options=parse_key_values(args.scene_option, "--scene-option"),
    )
    config.check_size("--trials")  # before the trial set is drawn
    format_before = warnings.formatwarning
    warnings.formatwarning = _one_line_warning
    try:
        result = run_tables(
            config,
            args.out,
            n_jobs=args.jobs,
            backend=args.backend,
            address=args.address,
            progress=not args.no_progress,
        )
    except (BackendUnavailableError, CodeVersionMismatchError) as exc:
        raise CLIError(str(exc)) from None
    finally:
        warnings.formatwarning = format_before
    sys.stdout.write(tables_markdown(result))
    n_cached = sum(s.cached for s in result.stats.values())
    n_new = sum(s.computed for s in result.stats.values())
    print(f"\n{n_new} trials simulated, {n_cached} reused from {args.out}/cache")
    print("wrote " + ", ".join(str(f) for f in result.files))
    return 0
