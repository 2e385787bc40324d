"""Markdown table of ``benchmarks/step_scale.py``'s JSON (docs/scale.md uses it).

Usage: ``python benchmarks/scale_report.py docs/results/scale_steps.json``
"""

from __future__ import annotations

import json
import sys


def fmt(s: float) -> str:
    return f"{s * 1e3:.1f} ms" if s >= 1e-3 else f"{s * 1e6:.0f} us"


def table(rows: list[dict]) -> str:
    ns = sorted({r["n_agents"] for r in rows})
    keys = list(dict.fromkeys((r["policy"], r["sensing_radius"]) for r in rows))
    out = ["| policy | radius | " + " | ".join(f"N = {n}" for n in ns) + " |"]
    out.append("|---|---|" + "---|" * len(ns))
    for pol, rad in keys:
        cell = {r["n_agents"]: r for r in rows if (r["policy"], r["sensing_radius"]) == (pol, rad)}
        vals = [
            f"{fmt(cell[n]['cpu_median_s'])} / {fmt(cell[n]['cpu_p99_s'])}" if n in cell else "–"
            for n in ns
        ]
        out.append(
            f"| {pol} | {'all pairs' if rad is None else f'{rad:g} m'} | " + " | ".join(vals) + " |"
        )
    return "\n".join(out)


if __name__ == "__main__":
    with open(sys.argv[1] if len(sys.argv) > 1 else "docs/results/scale_steps.json") as fh:
        print(table(json.load(fh)))
