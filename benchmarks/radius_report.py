"""Markdown summaries of ``cbf-marl table`` runs for docs/scale.md (the sensing radius).

* ``python benchmarks/radius_report.py compare REF_DIR RUN_DIR``: Table I of a run (e.g. with
  ``--sensing-radius 10``) next to a reference run (e.g. the paper's infinite radius), per policy.
* ``python benchmarks/radius_report.py mc DIR [DIR ...]``: per run and policy, trials,
  converged, gridlock, still moving, h_min (worst, and per trial), trials with an infeasible
  QP, mean agents at their goal, mean steps (from ``trials.csv``).
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

COLS = ("t_mean", "h_min", "n_no_converge", "n_infeasible")


def _table1(d: str) -> dict[str, dict[str, str]]:
    with open(Path(d) / "table1.csv") as fh:
        return {r["policy"]: r for r in csv.DictReader(fh)}


def compare(ref: str, run: str) -> str:
    a, b = _table1(ref), _table1(run)
    out = ["| policy | " + " | ".join(f"{c} ref / radius" for c in COLS) + " |"]
    out.append("|---|" + "---|" * len(COLS))
    for pol in a:
        cells = []
        for c in COLS:
            x, y = float(a[pol][c]), float(b[pol][c])
            cells.append(f"{x:.3f} / {y:.3f}" if x != y else f"{x:.3f} (same)")
        out.append(f"| {pol} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def mc(dirs: list[str]) -> str:
    out = [
        "| N | policy | trials | converged | gridlock | still moving | h_min | "
        "trials with an infeasible QP | mean agents at goal | mean steps | h_min per trial |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for d in dirs:
        with open(Path(d) / "trials.csv") as fh:
            rows = [r for r in csv.DictReader(fh) if r["table"] == "1"]
        with open(Path(d) / "tables.json") as fh:
            n = json.load(fh).get("n_agents", "?")
        for pol in dict.fromkeys(r["policy"] for r in rows):
            rs = [r for r in rows if r["policy"] == pol]
            k = len(rs)
            conv = sum(r["outcome"] == "converged" for r in rs)
            grid = sum(r["outcome"] == "gridlock" for r in rs)
            mov = sum(r["outcome"] == "moving" for r in rs)
            per = [float(r["h_min"]) for r in rs]
            hmin = min(per)
            inf = sum(r["infeasible"] in ("1", "True") for r in rs)
            reach = sum(float(r["n_reached"]) for r in rs) / k
            steps = sum(float(r["steps"]) for r in rs) / k
            out.append(
                f"| {n} | {pol} | {k} | {conv} | {grid} | {mov} | {hmin:.3g} | {inf} | "
                f"{reach:.1f} | {steps:.0f} | {', '.join(f'{h:.3g}' for h in per)} |"
            )
    return "\n".join(out)


if __name__ == "__main__":
    if sys.argv[1] == "compare":
        print(compare(sys.argv[2], sys.argv[3]))
    else:
        print(mc(sys.argv[2:]))
