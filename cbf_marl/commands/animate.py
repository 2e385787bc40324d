"""``cbf-marl animate``: a GIF of any Monte Carlo trial under any policy."""

from __future__ import annotations

import argparse


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "animate",
        help="animate one Monte Carlo trial of a policy (GIF)",
        description="Re-simulate trial TRIAL of the seeded trial set (the same trials as "
        "`cbf-marl table`) under POLICY and save it as an animation with past and future paths. "
        "--table 2 uses the policy's Table II margin, read from the tables.json in --from.",
    )
    p.add_argument("--policy", default="pcca", help="registry key (default pcca)")
    p.add_argument("--trial", type=int, default=0, help="trial index (default 0)")
    p.add_argument("--seed", type=int, default=0, help="seed of the trial set (default 0)")
    p.add_argument("--n-agents", type=int, default=5, help="agents per trial (default 5)")
    p.add_argument("--table", type=int, default=1, help="1: no margin; 2: Table II margin")
    p.add_argument("--from", dest="from_dir", default="results",
                   help="table run holding the Table II margins (default results)")
    p.add_argument("--nominal", default="lqr", help="nominal controller: lqr or rl:PATH")
    p.add_argument("--out", default=None, help="output .gif (default POLICY_trialK.gif)")
    p.add_argument("--stride", type=int, default=4, help="draw every k-th step (default 4)")
    p.add_argument("--fps", type=int, default=20, help="frames per second (default 20)")
    p.add_argument("--horizon", type=float, default=None, help=argparse.SUPPRESS)
    p.set_defaults(func=run)


def _table2_margin(from_dir: str, policy: str, seed: int, n_agents: int, nominal: str) -> float:
    from cbf_marl.experiment import load_tables_json

    meta = load_tables_json(from_dir)
    if 2 not in meta["tables"] or policy not in meta["margins"]:
        raise ValueError(f"{from_dir}/tables.json has no Table II margin for {policy!r}")
    for name, ours in (("seed", seed), ("n_agents", n_agents), ("nominal", nominal)):
        if meta[name] != ours:
            raise ValueError(
                f"{from_dir}/tables.json was run with {name}={meta[name]!r}, not {ours!r}; "
                "its Table II margins belong to that run"
            )
    return float(meta["margins"][policy])


def run(args: argparse.Namespace) -> int:
    from dataclasses import replace

    import matplotlib

    matplotlib.use("Agg")
    from cbf_marl.envs.rendering import save_animation
    from cbf_marl.montecarlo import run_trial
    from cbf_marl.params import ArenaParams
    from cbf_marl.policies import get_policy_class
    from cbf_marl.scenarios import sample_trials

    get_policy_class(args.policy)
    if args.trial < 0:
        raise ValueError(f"--trial must be >= 0, got {args.trial}")
    if args.seed < 0:
        raise ValueError(f"--seed must be >= 0, got {args.seed}")
    if args.n_agents < 1:
        raise ValueError(f"--n-agents must be >= 1, got {args.n_agents}")
    if args.table not in (1, 2):
        raise ValueError(f"--table must be 1 or 2, got {args.table}")
    if args.stride < 1:
        raise ValueError(f"--stride must be >= 1, got {args.stride}")
    params = replace(ArenaParams(), n_agents=args.n_agents)
    if args.horizon is not None:
        if not args.horizon > 0:
            raise ValueError(f"--horizon must be > 0, got {args.horizon}")
        params = replace(params, horizon=args.horizon)
    margin = 0.0
    if args.table == 2:
        margin = _table2_margin(args.from_dir, args.policy, args.seed, args.n_agents,
                                args.nominal)
    sc = sample_trials(args.trial + 1, args.seed, params, args.n_agents)[args.trial]
    res = run_trial(args.policy, sc, replace(params, barrier_margin=margin),
                    nominal=args.nominal, record=True)
    out = args.out or f"{args.policy}_trial{args.trial}.gif"
    path = save_animation(res.p, sc.goals, sc.starts, params, out, fps=args.fps,
                          stride=args.stride)
    conv = (f"converged at t = {res.converge_time:.2f} s" if res.converged
            else f"not converged within {params.horizon:g} s")
    print(f"wrote {path}: {args.policy}, trial {args.trial} (seed {args.seed}, table "
          f"{args.table}, margin {margin:.4g}); {conv}; h_min = {res.h_min:.3f}, "
          f"infeasible = {res.infeasible}")
    return 0
