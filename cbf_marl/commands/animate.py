"""``cbf-marl animate``: a GIF of any Monte Carlo trial (or scenario file) under any policy."""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from cbf_marl.commands.paths import check_output_file
from cbf_marl.commands.table import parse_key_values
from cbf_marl.montecarlo.report import load_scenario, load_tables_json
from cbf_marl.montecarlo.trial import run_trial
from cbf_marl.params import ArenaParams, apply_param_overrides, scaled_params
from cbf_marl.policies import make_policy
from cbf_marl.policies.spec import canonical_row, row_label
from cbf_marl.scenarios import sample_trials
from cbf_marl.scenes import SCENES, scene_trials


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "animate",
        help="animate one Monte Carlo trial of a policy (GIF)",
        description="Re-simulate trial TRIAL of the seeded trial set (the same trials as "
        "`cbf-marl table`) under POLICY and save it as an animation with past and future paths. "
        "--table 2 uses the policy's Table II margin, read from the tables.json in --from. "
        "--scenario FILE.json animates a saved scenario instead (e.g. one found by "
        "`cbf-marl falsify`). The arena is scaled with the number of agents as in "
        "`cbf-marl table`.",
    )
    p.add_argument("--policy", default="pcca",
                   help="registry key or mix spec, e.g. pcca:4,none:1 (default pcca)")
    p.add_argument("--scenario", default=None, metavar="FILE.json",
                   help="a scenario file (Scenario(**json)) instead of a trial of the seed")
    p.add_argument("--scene", default=None, choices=list(SCENES),
                   help="a named benchmark scene (docs/scenes.md) instead of the paper's random "
                   "trials: trial TRIAL of `cbf-marl table --scene NAME --seed SEED`")
    p.add_argument("--scene-jitter", type=float, default=None,
                   help="the scene's start/goal perturbation radius (default 0.1; 0: exact)")
    p.add_argument("--scene-option", action="append", default=[], metavar="KEY=VALUE",
                   help="a layout option of the scene as in `cbf-marl table --scene-option`")
    p.add_argument("--policy-option", action="append", default=[], metavar="KEY=VALUE",
                   help="a filter option as in `cbf-marl table --policy-option`, e.g. "
                   "deadlock_resolution=True; repeatable")
    p.add_argument("--trial", type=int, default=0, help="trial index (default 0)")
    p.add_argument("--seed", type=int, default=0, help="seed of the trial set (default 0)")
    p.add_argument("--n-agents", type=int, default=None,
                   help="agents per trial (default 5; 8 with --scene)")
    p.add_argument("--table", type=int, default=1, help="1: no margin; 2: Table II margin")
    p.add_argument("--from", dest="from_dir", default="results",
                   help="table run holding the Table II margins (default results)")
    p.add_argument("--nominal", default="lqr",
                   help="nominal controller: lqr, path (around the obstacles), lqr:discrete, "
                   "lqr:contact_gate=EPS, orca (the orca extra), orca:KEY=VALUE,... or rl:PATH "
                   "(policies.nominal.make_nominal)")
    p.add_argument("--vs", default=None, metavar="NOMINAL",
                   help="a second nominal (lqr or rl:PATH) on the same trial under the same "
                   "policy, drawn in a panel to the right (e.g. --nominal rl:shipped --vs lqr)")
    p.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                   help="override an ArenaParams field as in `cbf-marl table --param`, e.g. "
                   "lqr_q=2 (the LQR's gain) or barrier_margin=M (the radius margin, with "
                   "--table 1); repeatable")
    p.add_argument("--out", default=None, help="output .gif (default POLICY_trialK.gif)")
    p.add_argument("--stride", type=int, default=4, help="draw every k-th step (default 4)")
    p.add_argument("--fps", type=int, default=20, help="frames per second (default 20)")
    p.add_argument("--horizon", type=float, default=None, help=argparse.SUPPRESS)
    p.set_defaults(func=run)


def _table2_margin(from_dir: str, policy: str, seed: int | None, n_agents: int, nominal: str
                   ) -> float:
    meta = load_tables_json(from_dir)
    policy = canonical_row(policy)
    if 2 not in meta["tables"] or policy not in meta["margins"]:
        raise ValueError(f"{from_dir}/tables.json has no Table II margin for {policy!r}")
    checks = (("seed", seed), ("n_agents", n_agents), ("nominal", nominal))
    for name, ours in (c for c in checks if c[1] is not None):
        if meta[name] != ours:
            raise ValueError(
                f"{from_dir}/tables.json was run with {name}={meta[name]!r}, not {ours!r}; "
                "its Table II margins belong to that run"
            )
    return float(meta["margins"][policy])


def run(args: argparse.Namespace) -> int:
    import matplotlib  # optional heavy dependency, only for drawing

    matplotlib.use("Agg")
    from cbf_marl.envs.rendering import save_panels_animation  # matplotlib, after Agg

    options = parse_key_values(args.policy_option, "--policy-option")
    scene_options = parse_key_values(args.scene_option, "--scene-option")
    make_policy(args.policy, **options)  # unknown names or options: ValueError
    if args.scenario is not None and args.scene is not None:
        raise ValueError("--scenario and --scene exclude each other")
    if args.scene_jitter is not None and args.scene is None:
        raise ValueError("--scene-jitter needs --scene")
    if args.n_agents is None:
        args.n_agents = 8 if args.scene is not None else 5
    sc = None
    if args.scenario is not None:
        sc = load_scenario(args.scenario)
        args.n_agents = sc.n_agents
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
    params = scaled_params(args.n_agents)
    if args.horizon is not None:
        if not args.horizon > 0:
            raise ValueError(f"--horizon must be > 0, got {args.horizon}")
        params = replace(params, horizon=args.horizon)
    params = apply_param_overrides(params, args.param, forbidden=("n_agents",))
    margin, params = params.barrier_margin, replace(params, barrier_margin=0.0)
    if margin and args.table == 2:
        raise ValueError("--param barrier_margin: only with --table 1 (Table II's margin is "
                         "read from --from-dir)")
    if args.table == 2:
        seed = None if sc is not None or args.scene else args.seed  # not the paper's trials
        margin = _table2_margin(args.from_dir, args.policy, seed, args.n_agents, args.nominal)
    if args.scene is not None:
        sc = scene_trials(args.scene, args.trial + 1, args.seed, params, args.n_agents,
                          args.scene_jitter, **scene_options)[args.trial]
        what = f"{args.scene} trial {args.trial} (seed {args.seed}, table {args.table})"
        default_out = f"{args.scene}_{args.policy}_trial{args.trial}.gif"
    elif sc is None:
        sc = sample_trials(args.trial + 1, args.seed, params, args.n_agents)[args.trial]
        what = f"trial {args.trial} (seed {args.seed}, table {args.table}, margin {margin:.4g})"
        default_out = f"{args.policy}_trial{args.trial}.gif"
    else:
        what = f"scenario {args.scenario} (table {args.table}, margin {margin:.4g})"
        default_out = f"{args.policy}_{Path(args.scenario).stem}.gif"
    nominals = [args.nominal] + ([args.vs] if args.vs is not None else [])
    if args.out is None:
        args.out = default_out.replace(":", "-").replace(",", "+")
    out = check_output_file(args.out, "--out")
    runs = [run_trial(args.policy, sc, replace(params, barrier_margin=margin), nominal=nom,
                      record=True, **options) for nom in nominals]
    label = row_label(args.policy)
    if args.vs is None:
        panels = [(label, runs[0].trajectory()[0])]
    else:
        panels = [(f"{label}, {nominal_label(nom, params)}", res.trajectory()[0])
                  for nom, res in zip(nominals, runs, strict=True)]
    path = save_panels_animation(panels, sc.goals, sc.starts, params, out, fps=args.fps,
                                 stride=args.stride, obstacles=sc.obstacles)
    for nom, res in zip(nominals, runs, strict=True):
        conv = (f"converged at t = {res.converge_time:.2f} s" if res.converged
                else f"not converged within {params.horizon:g} s")
        print(f"wrote {path}: {args.policy} with nominal {nom}, {what}; {conv}; "
              f"h_min = {res.h_min:.3f}, infeasible = {res.infeasible}")
    return 0


def nominal_label(nominal: str, params: ArenaParams) -> str:
    """A panel's name for a nominal: ``LQR q=0.2`` (the gain of ``params``), ``RL NAME``."""
    if nominal == "lqr":
        return f"LQR q={params.lqr_q:g}"
    if nominal == "path":
        return f"path LQR q={params.lqr_q:g}"
    path = Path(nominal.removeprefix("rl:"))
    return "RL " + (path.parent.name if path.name == "model.zip" else path.name)
