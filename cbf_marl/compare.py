"""Nominal controllers compared on the same trials: unshielded and under every CBF policy.

:func:`compare_nominals` runs every (nominal, policy) pair of the grid on one trial set
(``sample_trials(trials, seed)``) and summarises each pair (:data:`SUMMARY_COLUMNS`):

* ``success``: trials in which every agent converged within the horizon (paper: 100 s);
* ``t_mean``: mean convergence time over the converged trials (s);
* ``h_min``: min over trials of min over pairs and samples of |xi_ij|^2 - (2 r0)^2;
* ``collisions``: trials with h_min < 0 (the agents' discs overlapped);
* ``infeasible``: trials with at least one infeasible QP.

:func:`comparison_markdown` renders them as a Markdown table with a plain-language verdict per
policy. ``scripts/rl_vs_lqr.py`` writes ``docs/results/rl_vs_lqr.md`` with them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cbf_marl.montecarlo.runner import TrialSpec, run_trials
from cbf_marl.montecarlo.tables import summarize as table_row
from cbf_marl.params import ArenaParams
from cbf_marl.policies import POLICIES, display_name
from cbf_marl.policies.nominal import make_nominal
from cbf_marl.scenarios import sample_trials

SUMMARY_COLUMNS = ("success", "t_mean", "h_min", "collisions", "infeasible")

#: the rows of the comparison: no filter, then every policy of the registry
DEFAULT_POLICIES: tuple[str, ...] = ("none", *POLICIES)


@dataclass
class PairSummary:
    """Outcome of one nominal under one policy over the trial set (module docstring)."""

    nominal: str
    policy: str
    trials: int
    success: int
    t_mean: float | None
    h_min: float
    collisions: int
    infeasible: int
    converge_times: list[float | None] = field(default_factory=list, repr=False)
    seconds: float = 0.0


def summarize(nominal: str, policy: str, results: Sequence[dict[str, Any]]) -> PairSummary:
    """The comparison's row of one (nominal, policy) from its per-trial result dicts."""
    row = table_row(results)
    return PairSummary(
        nominal=nominal,
        policy=policy,
        trials=len(results),
        success=len(results) - row["n_no_converge"],
        t_mean=row["t_mean"],
        h_min=float(row["h_min"]) if results else math.inf,
        collisions=sum(bool(r["collided"]) for r in results),
        infeasible=sum(bool(r["infeasible"]) for r in results),
        converge_times=[r["converge_time"] for r in results],
    )


def compare_nominals(
    nominals: Sequence[str],
    policies: Sequence[str] = DEFAULT_POLICIES,
    trials: int = 100,
    seed: int = 0,
    params: ArenaParams | None = None,
    n_jobs: int = 1,
) -> list[PairSummary]:
    """Run every nominal under every policy on ``sample_trials(trials, seed, params)``.

    Args:
        nominals: nominal specs (``"lqr"``, ``"rl:PATH"``, ``"rl:shipped"``).
        policies: filter keys; ``"none"`` is the unshielded nominal.
        trials, seed: the trial set (the same for every pair).
        params: arena parameters (paper defaults; full 100 s horizon).
        n_jobs: joblib workers (1: in process). RL models load once per worker.

    Returns:
        one :class:`PairSummary` per (nominal, policy), nominals outermost.
    """
    params = params or ArenaParams()
    for nom in nominals:
        make_nominal(nom, params)  # fail early: a missing model or the rl extra
    scenarios = sample_trials(trials, seed, params)
    grid = [(nom, pol) for nom in nominals for pol in policies]
    specs = [TrialSpec.make(pol, sc, params, nom) for nom, pol in grid for sc in scenarios]
    results = run_trials(specs, n_jobs, seconds=True)
    summaries = []
    for g, (nom, pol) in enumerate(grid):
        part = results[g * len(scenarios) : (g + 1) * len(scenarios)]
        s = summarize(nom, pol, [r for r, _ in part])
        s.seconds = float(sum(dt for _, dt in part))
        summaries.append(s)
    return summaries


def _label(policy: str) -> str:
    return "none (unshielded)" if policy == "none" else display_name(policy)


def _fmt_t(t: float | None) -> str:
    return "-" if t is None else f"{t:.2f}"


def comparison_markdown(
    summaries: Sequence[PairSummary], labels: dict[str, str] | None = None
) -> str:
    """The comparison as a Markdown table (rows: policy x nominal)."""
    labels = labels or {}
    lines = [
        "| policy | nominal | success | t_mean (s) | h_min | collisions | infeasible |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for s in sorted(summaries, key=lambda s: (_policy_order(s.policy), s.nominal)):
        lines.append(
            f"| {_label(s.policy)} | {labels.get(s.nominal, s.nominal)} | "
            f"{s.success}/{s.trials} | {_fmt_t(s.t_mean)} | {s.h_min:.3f} | "
            f"{s.collisions} | {s.infeasible} |"
        )
    return "\n".join(lines) + "\n"


def _policy_order(policy: str) -> int:
    return DEFAULT_POLICIES.index(policy) if policy in DEFAULT_POLICIES else len(DEFAULT_POLICIES)


def _cmp(x: float, y: float, la: str, lb: str, lower_better: bool, what: str) -> str:
    if x == y:
        return "equal"
    better = la if (x < y) == lower_better else lb
    return f"{better} {what}"


def verdicts(summaries: Sequence[PairSummary], a: str, b: str, labels: dict[str, str]) -> list[str]:
    """Plain sentences comparing nominal ``a`` with nominal ``b``: one per policy, then a
    tally over the policies (the unshielded row excluded)."""
    la, lb = labels.get(a, a), labels.get(b, b)
    by = {(s.nominal, s.policy): s for s in summaries}
    out = []
    tally = {"success": 0, "faster": 0, "collisions": 0, "h_min": 0, "n": 0}
    for pol in sorted({s.policy for s in summaries}, key=_policy_order):
        sa, sb = by.get((a, pol)), by.get((b, pol))
        if sa is None or sb is None:
            continue
        bits = [
            f"success {la} {sa.success} vs {lb} {sb.success} of {sa.trials} "
            f"({_cmp(sa.success, sb.success, la, lb, False, 'better')})"
        ]
        both = [
            (ta, tb)
            for ta, tb in zip(sa.converge_times, sb.converge_times, strict=True)
            if ta is not None and tb is not None
        ]
        da = db = math.nan
        if both:
            da = float(np.mean([t for t, _ in both]))
            db = float(np.mean([t for _, t in both]))
            bits.append(
                f"on the {len(both)} trials both converge, mean time {la} {da:.2f} s vs "
                f"{lb} {db:.2f} s ({_cmp(da, db, la, lb, True, 'faster')})"
            )
        bits.append(
            f"collision trials {la} {sa.collisions} vs {lb} {sb.collisions} "
            f"({_cmp(sa.collisions, sb.collisions, la, lb, True, 'fewer')})"
        )
        bits.append(
            f"h_min {la} {sa.h_min:.3f} vs {lb} {sb.h_min:.3f} "
            f"({_cmp(sa.h_min, sb.h_min, la, lb, False, 'shallower')})"
        )
        if sa.infeasible or sb.infeasible:
            bits.append(
                f"infeasible trials {la} {sa.infeasible} vs {lb} {sb.infeasible} "
                f"({_cmp(sa.infeasible, sb.infeasible, la, lb, True, 'fewer')})"
            )
        out.append(f"* **{_label(pol)}**: " + "; ".join(bits) + ".")
        if pol != "none":
            tally["n"] += 1
            tally["success"] += sa.success > sb.success
            tally["faster"] += bool(both) and da < db
            tally["collisions"] += sa.collisions < sb.collisions
            tally["h_min"] += sa.h_min > sb.h_min
    n = tally["n"]
    if n:
        out.append("")
        out.append(
            f"Over the {n} policies, {la} converges more often than {lb} under "
            f"{tally['success']}, is faster on the trials both converge under "
            f"{tally['faster']}, has fewer collision trials under {tally['collisions']} and a "
            f"shallower worst overlap (h_min) under {tally['h_min']}."
        )
    return out
