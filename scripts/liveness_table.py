"""The liveness table of docs/beyond.md from a ``cbf-marl table`` run (liveness.csv).

Writes the table between the ``liveness`` markers of docs/beyond.md::

    cbf-marl table --trials 100 --seed 0 --policies all --out results/beyond/paper
    python scripts/liveness_table.py --from results/beyond/paper
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

from _docs import fmt, replace_section

from cbf_marl.montecarlo.report import load_tables_json
from cbf_marl.policies.spec import row_label


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--from", dest="src", default="results/beyond/paper")
    ap.add_argument("--doc", default="docs/beyond.md")
    ap.add_argument("--section", default="liveness")
    args = ap.parse_args(argv)
    src = Path(args.src)
    meta = load_tables_json(src)
    with (src / "liveness.csv").open(newline="") as f:
        live = {(r["table"], r["policy"]): r for r in csv.DictReader(f)}
    lines = [
        f"Command: `{meta['command']} --out {src}`, then "
        f"`python scripts/liveness_table.py --from {src}`.",
        "",
        "| table | policy | converged | gridlock | moving | t_mean (s) | agent t_mean (s) | "
        "agent t_max (s) | agents never at goal | path ratio mean | path ratio max |",
        "|---" * 11 + "|",
    ]
    for t in meta["tables"]:
        for p in meta["policies"]:
            r = live[str(t), p]

            def num(k: str, d: int = 2, r: dict = r) -> str:
                return fmt(None if r[k] == "" else float(r[k]), d)

            lines.append(
                f"| {t} | {row_label(p)} | {r['n_converged']} | {r['n_gridlock']} | "
                f"{r['n_moving']} | {num('t_mean')} | {num('agent_t_mean')} | "
                f"{num('agent_t_max')} | {r['n_agents_unreached']} | "
                f"{num('path_ratio_mean', 3)} | {num('path_ratio_max', 1)} |"
            )
    replace_section(args.doc, args.section, "\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
