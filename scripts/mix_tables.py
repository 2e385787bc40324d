"""The mixed-population table of docs/beyond.md from a ``cbf-marl table --mix ...`` run.

Reads OUT/safety.csv and OUT/liveness.csv (``--from``) and writes the table between the ``mix``
markers of docs/beyond.md: per row and table, collisions split by pair type and liveness::

    cbf-marl table --trials 100 --policies pcca,ccs2,dr,df,none \\
        --mix "pcca:4,none:1;pcca:3,none:2" --mix "ccs2:4,none:1;ccs2:3,none:2" \\
        --mix "dr:4,none:1;dr:3,none:2" --mix "df:4,none:1;df:3,none:2" \\
        --out results/beyond/mix
    python scripts/mix_tables.py --from results/beyond/mix
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

from _docs import fmt, replace_section

from cbf_marl.montecarlo.report import load_tables_json, load_trials_csv
from cbf_marl.policies.spec import row_label


def _read(path: Path) -> dict[tuple[str, str], dict[str, str]]:
    with path.open(newline="") as f:
        return {(r["table"], r["policy"]): r for r in csv.DictReader(f)}


def _num(x: str) -> float | int | None:
    if x == "":
        return None
    return int(x) if x.lstrip("-").isdigit() else float(x)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--from", dest="src", default="results/beyond/mix")
    ap.add_argument("--doc", default="docs/beyond.md")
    ap.add_argument("--figure", default="docs/figures/mix_hmin_vs_none.png", help="'' for none")
    args = ap.parse_args(argv)
    src = Path(args.src)
    meta = load_tables_json(src)
    safety, live = _read(src / "safety.csv"), _read(src / "liveness.csv")
    lines = [
        f"Command: `{meta['command']} --out {src}`, then "
        f"`python scripts/mix_tables.py --from {src}`."
    ]
    for t in meta["tables"]:
        title = {1: "Table I (no margin)", 2: "Table II (margin per row, see text)"}[t]
        lines += [
            "",
            f"**{title}**, {meta['trials']} trials per row:",
            "",
            "| row | h_min coop-coop | # trials coop-coop h<0 | h_min vs none | # trials vs "
            "none h<0 | # vs none h<-1 | h_min none-none | # trials h<0 (any pair) | "
            "# h<-1 (any) | converged | gridlock | t_mean (s) |" + (" margin |" if t == 2 else ""),
            "|---" * (12 + (t == 2)) + "|",
        ]
        for p in meta["policies"]:
            s = {k: _num(v) for k, v in safety[str(t), p].items() if k not in ("table", "policy")}
            lv = {k: _num(v) for k, v in live[str(t), p].items() if k not in ("table", "policy")}
            cells = [
                row_label(p),
                fmt(s["h_min_coop"]),
                fmt(s["n_collided_coop"]),
                fmt(s["h_min_noncoop"]),
                fmt(s["n_collided_noncoop"]),
                fmt(s["n_serious_noncoop"]),
                fmt(s["h_min_none_none"]),
                fmt(s["n_collided"]),
                fmt(s["n_serious"]),
                fmt(lv["n_converged"]),
                fmt(lv["n_gridlock"]),
                fmt(lv["t_mean"], 2),
            ]
            if t == 2:
                cells.append(f"{meta['margins'][p]:.3g}")
            lines.append("| " + " | ".join(cells) + " |")
    if args.figure:
        from cbf_marl.plotting import _save, sorted_per_trial

        mixes = [p for p in meta["policies"] if ":" in p]
        panels = [
            (
                f"{k} non-cooperating agent{'s' * (k > 1)}, Table I",
                [p for p in mixes if p.endswith(f"none:{k}")],
            )
            for k in (1, 2)
        ]
        fig = sorted_per_trial(
            load_trials_csv(src), panels, "h_min_noncoop", ylabel="h_min vs none (symlog)"
        )
        figure = Path(args.figure)
        _save(fig, figure.parent, figure.stem, ["png"])
        lines += [
            "",
            f"![h_min against the non-cooperating agents]({figure.relative_to('docs')})"
            if figure.parts[0] == "docs"
            else "",
        ]
    replace_section(args.doc, "mix", "\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
