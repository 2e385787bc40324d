"""``cbf-marl figures``: the paper's Figs. 1-5 from a table run (logic in cbf_marl.plotting)."""

from __future__ import annotations

import argparse
from pathlib import Path

from cbf_marl.commands.paths import check_output_dir


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "figures",
        help="Figs. 1-5 of the paper from the output of `cbf-marl table`",
        description="Draw Fig. 1 (snapshot of trial 0 under PCCA), Fig. 2 (convergence time per "
        "trial), Fig. 3 (h_min per trial), Fig. 4 (two-agent DF collision) and Fig. 5 "
        "(three-agent DR scenario) as PNG and PDF. Reads tables.json and trials.csv of a table "
        "run; Figs. 1, 4 and 5 are re-simulated with its parameters.",
    )
    p.add_argument("--from", dest="from_dir", default="results",
                   help="output directory of `cbf-marl table` (default results)")
    p.add_argument("--out", default=None, help="figure directory (default FROM/figures)")
    p.add_argument("--table", type=int, default=1, choices=(1, 2),
                   help="table whose trials Figs. 2 and 3 show (default 1, as in the paper)")
    p.add_argument("--formats", default="png,pdf", help="comma-separated: png, pdf, svg")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import matplotlib  # optional heavy dependency, only for drawing

    matplotlib.use("Agg")
    from cbf_marl.plotting import make_figures  # matplotlib, after choosing Agg

    if args.out is not None:
        check_output_dir(args.out, "--out")
    else:
        check_output_dir(Path(args.from_dir) / "figures", "--out (default FROM/figures)")
    formats = [f.strip() for f in args.formats.split(",") if f.strip()]
    if not formats:
        raise ValueError("--formats needs at least one of png, pdf, svg")
    paths = make_figures(args.from_dir, args.out, table=args.table, formats=formats)
    print("wrote " + ", ".join(str(p) for p in paths))
    return 0
