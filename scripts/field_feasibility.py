"""How much turn-taking a scene's trials demand (issue 21): the one-at-a-time orders that work.

    python scripts/field_feasibility.py --scene obstacles_dense --n-agents 8 --trials 100 \\
        --seed 0 [--trials-csv results/scene_tables/n8/obstacles_dense/path_turns_m0.2/trials.csv]

A trial is solved *one agent at a time* by an order i_1, ..., i_N when each agent i_k has a
collision-free way from its start to its goal while the agents before it stand at their goals
(discs of radius r0 it must keep 2 r0 from, centre to centre), among the static obstacles
(r0 + rho_k) and inside the wall (|p| <= R0 - r0); the agents after it are assumed out of the
way (``--starts-block``: they stand at their starts too). This is the plan of *prioritized
planning* (Erdmann & Lozano-Perez 1987) with the finished agents frozen, and a turn-taking
protocol that never moves a parked agent off its goal can only succeed where some such order
exists (an agent parked in a one-lane passage closes it for everyone after it). For each trial
the script counts, by dynamic programming over the subsets of finished agents, how many of the
N! orders work, and prints per trial ``orders_ok`` (the fraction of the N! orders that work:
the chance that a random order does; 0: none works) and ``first`` (the agents that can go
first).

Connectivity is decided on a grid of ``--cell`` metres (default 0.1; free cells 8-connected,
:func:`scipy.ndimage.label`): a passage narrower than a cell may be missed. A start or goal is
tested against the parked discs exactly and joined to the nearest free cell within two cells
of it (a point on the wall limit may round to a cell just outside). With
``--trials-csv`` (the ``trials.csv`` that ``cbf-marl table`` wrote for the same scene, N, seed
and trials, e.g. through ``scripts/scene_tables.py --targets``) the table also counts, per
policy, the trials that converged in each class.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from pathlib import Path

import numpy as np
from scipy import ndimage

from cbf_marl.scenes import scene_trials

STRUCT = np.ones((3, 3), dtype=bool)  # 8-connected


def count_orders(starts, goals, obstacles, params, cell, starts_block=False):  # noqa: ANN001, ANN201
    """(fraction of the N! one-at-a-time orders that work, agents that can go first)."""
    r0, R0 = params.agent_radius, params.arena_radius
    n = len(starts)
    ax = np.arange(-R0, R0 + cell, cell)
    X, Y = np.meshgrid(ax, ax, indexing="ij")
    Q = np.stack([X, Y], axis=-1)
    free0 = np.hypot(X, Y) <= R0 - r0
    for c0, c1, rho in np.asarray(obstacles).reshape(-1, 3):
        free0 &= np.hypot(X - c0, Y - c1) >= r0 + rho
    # each agent's disc at its start and at its goal, as the cells it blocks (2 r0)
    def disc(pt):  # noqa: ANN001, ANN202
        return np.add.reduce((Q - pt) ** 2, axis=-1) < (2.0 * r0) ** 2

    at_start = [disc(s) for s in starts]
    at_goal = [disc(g) for g in goals]

    offsets = [(a, b) for a in range(-2, 3) for b in range(-2, 3)]
    offsets.sort(key=lambda o: o[0] ** 2 + o[1] ** 2)

    def cell_of(pt, free):  # noqa: ANN001, ANN202
        """The free cell nearest pt within two cells (its own first), or None."""
        k = np.floor((np.asarray(pt) + R0) / cell).astype(int)
        best, d2 = None, np.inf
        for a, b in offsets:
            c = (int(k[0] + a), int(k[1] + b))
            if 0 <= c[0] < len(ax) and 0 <= c[1] < len(ax) and free[c]:
                e = float(np.sum((Q[c] - pt) ** 2))
                if e < d2:
                    best, d2 = c, e
        return best

    def hit(pt, discs):  # noqa: ANN001, ANN202
        return any(float(np.sum((pt - c) ** 2)) < (2.0 * r0) ** 2 for c in discs)
    full = (1 << n) - 1
    ways = np.zeros(1 << n)
    ways[0] = 1.0
    first = []
    for done in range(1 << n):  # subsets in increasing order: every predecessor first
        if ways[done] == 0.0 or done == full:
            continue
        for i in range(n):
            if done >> i & 1:
                continue
            free = free0.copy()
            discs = []
            for j in range(n):
                if j != i and done >> j & 1:
                    free &= ~at_goal[j]
                    discs.append(goals[j])
                elif j != i and starts_block:
                    free &= ~at_start[j]
                    discs.append(starts[j])
            if hit(starts[i], discs) or hit(goals[i], discs):
                continue
            cs, cg = cell_of(starts[i], free), cell_of(goals[i], free)
            if cs is None or cg is None:
                continue
            lab, _ = ndimage.label(free, structure=STRUCT)
            if lab[cs] != lab[cg]:
                continue
            ways[done | 1 << i] += ways[done]
            if done == 0:
                first.append(i)
    return float(ways[full]) / math.factorial(n), first


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scene", default="obstacles_dense")
    ap.add_argument("--n-agents", type=int, default=8)
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cell", type=float, default=0.1)
    ap.add_argument("--starts-block", action="store_true",
                    help="the agents after i stand at their starts (default: they are out of "
                    "the way; only the parked agents before i block)")
    ap.add_argument("--trials-csv", type=Path, default=None,
                    help="cbf-marl table's trials.csv of the same trials (converged per policy)")
    ap.add_argument("--md", type=Path, default=None, help="write the table here too")
    args = ap.parse_args(argv)
    if not args.cell > 0:
        ap.error(f"--cell must be > 0, got {args.cell}")
    if args.trials < 1:
        ap.error(f"--trials must be >= 1, got {args.trials}")
    if not 1 <= args.n_agents <= 12:
        ap.error(f"--n-agents must be in 1..12 (2^N subsets are searched), got {args.n_agents}")
    scs = scene_trials(args.scene, args.trials, seed=args.seed, n_agents=args.n_agents)
    rows = []
    for k, sc in enumerate(scs):
        frac, first = count_orders(sc.starts, sc.goals, sc.obstacles, sc.default_params(),
                                   args.cell, args.starts_block)
        rows.append((k, frac, first))
        print(f"trial {k}: orders_ok {frac:.3f} first {first}", file=sys.stderr, flush=True)
    fr = np.array([r[1] for r in rows])
    classes = [
        ("none (infeasible one at a time)", fr == 0.0),
        ("(0, 0.25)", (fr > 0.0) & (fr < 0.25)),
        ("[0.25, 0.75)", (fr >= 0.25) & (fr < 0.75)),
        ("[0.75, 1)", (fr >= 0.75) & (fr < 1.0)),
        ("every order", fr >= 1.0),
    ]
    conv: dict[str, np.ndarray] = {}
    if args.trials_csv:
        with args.trials_csv.open() as fh:
            for row in csv.DictReader(fh):
                flags = conv.setdefault(row["policy"], np.zeros(len(rows), dtype=bool))
                k = int(row["trial"])
                if k >= len(rows):
                    ap.error(f"--trials-csv: trial {k} in {args.trials_csv}, but --trials is "
                             f"{args.trials}: it is not the table of these trials")
                flags[k] = row["converge_time"] != ""
        cmd = f" --trials-csv {args.trials_csv}"
    else:
        cmd = ""
    head = "| orders that work | trials |" + "".join(f" {p} converged |" for p in conv)
    lines = [
        f"{args.scene}, N = {args.n_agents}, {args.trials} trials of seed {args.seed} "
        f"(`python scripts/field_feasibility.py --scene {args.scene} --n-agents "
        f"{args.n_agents} --trials {args.trials} --seed {args.seed}{cmd}`): feasible one at a "
        f"time {int(np.count_nonzero(fr > 0))}/{len(fr)}, every order works in "
        f"{int(np.count_nonzero(fr >= 1.0))}/{len(fr)}, mean fraction of orders that work "
        f"{fr.mean():.2f}.",
        "",
        head,
        "|---|---|" + "---|" * len(conv),
    ]
    for name, sel in classes:
        cells = ""
        for f in conv.values():
            cells += f" {int(np.count_nonzero(f & sel))}/{int(np.count_nonzero(sel))} |"
        lines.append(f"| {name} | {int(np.count_nonzero(sel))} |{cells}")
    text = "\n".join(lines)
    print(text)
    if args.md:
        args.md.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
