"""Falsification of every policy with one budget (cbf_marl.falsify), and its table.

Runs ``cbf-marl falsify`` for each policy given (results/falsify/<policy>/), then rebuilds the
table between the ``falsify`` markers of docs/beyond.md from every falsify.json found there,
copies each policy's worst scenario to docs/results/falsify/<policy>_worst.json and draws
PCCA's worst at its worst instant (docs/figures/falsify_pcca.png)::

    python scripts/falsify_all.py --budget 600 --policies pcca,pcca_lpf   # run some policies
    python scripts/falsify_all.py --policies none                         # table/figure only
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from _docs import fmt, replace_section

from cbf_marl.params import scaled_params
from cbf_marl.policies import POLICIES, display_name


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policies", default="all", help="'all', 'none' or comma-separated keys")
    ap.add_argument("--budget", type=int, default=600)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--n-agents", type=int, default=5)
    ap.add_argument("--jobs", type=int, default=-1)
    ap.add_argument("--horizon", type=float, default=30.0)
    ap.add_argument("--patience", type=int, default=30, help="0: no stagnation restarts")
    ap.add_argument("--out", default="results/falsify")
    ap.add_argument("--doc", default="docs/beyond.md")
    ap.add_argument("--section", default="falsify", help="marker name in --doc")
    ap.add_argument("--scenarios", default="docs/results/falsify", help="'' for no copies")
    ap.add_argument("--figure", default="docs/figures/falsify_pcca.png", help="'' for none")
    args = ap.parse_args(argv)
    run = {"all": list(POLICIES), "none": []}.get(args.policies, args.policies.split(","))

    from cbf_marl.falsify import falsify, write_result

    for p in run:
        res = falsify(
            p,
            args.n_agents,
            args.budget,
            args.seed,
            n_jobs=args.jobs,
            horizon=args.horizon,
            patience=args.patience or None,
        )
        write_result(res, Path(args.out) / p)
        print(f"{p}: worst h_min {res.worst[0].h_min:.4f} ({res.wall_seconds:.0f} s)", flush=True)

    lines = [
        "| policy | budget (evaluations) | CMA-ES runs | worst h_min (30 s search) | same "
        "scenario over 100 s | converged (100 s) | 5th worst h_min | wall (s) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    scen_dir = Path(args.scenarios)
    seeds: set[int] = set()
    budgets: set[int] = set()
    for p in POLICIES:
        path = Path(args.out) / p / "falsify.json"
        if not path.is_file():
            continue
        s = json.loads(path.read_text())
        w = s["worst"]
        conv = w[0]["converge_time_full"]
        lines.append(
            f"| {display_name(p)} | {s['evaluations']} | {s['restarts']} | "
            f"{fmt(w[0]['h_min'])} | {fmt(w[0]['h_min_full'])} | "
            f"{'no' if conv is None else f'{conv:.2f} s'} | {fmt(w[-1]['h_min'])} | "
            f"{s['wall_seconds']:.0f} |"
        )
        if args.scenarios:
            scen_dir.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(Path(args.out) / p / w[0]["file"], scen_dir / f"{p}_worst.json")
        seeds.add(s["seed"])
        budgets.add(s["budget"])
    if len(lines) > 2:
        budget = ",".join(map(str, sorted(budgets)))
        seed = ",".join(map(str, sorted(seeds)))
        cmd = (
            f"python scripts/falsify_all.py --budget {budget} --seed {seed} --n-agents "
            f"{args.n_agents} --horizon {args.horizon:g} --patience {args.patience} --out "
            f"{args.out}"
        )
        replace_section(args.doc, args.section, f"Command: `{cmd}`\n\n" + "\n".join(lines))
    pcca = Path(args.scenarios) / "pcca_worst.json"
    if args.scenarios and pcca.is_file() and args.figure:
        from cbf_marl.montecarlo.report import load_scenario
        from cbf_marl.plotting import _save, worst_instant

        fig = worst_instant("pcca", load_scenario(pcca), scaled_params(args.n_agents))
        figure = Path(args.figure)
        _save(fig, figure.parent, figure.stem, ["png"])
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
