"""Trial outcomes beyond the paper's tables: gridlock, per-agent liveness, h_min by pair type.

Per trial (from a recorded :class:`~cbf_marl.montecarlo.trial.TrialResult`,
:func:`trajectory_extras`):

* ``pair_h_min``: per pair i < j (``barriers.pair_index`` order), min over time of
  |xi_ij|^2 - (2 r0)^2, shape (P,);
* ``final_speed``, ``final_dist``: per agent, |v| and |p - goal| at the last sample.

From these and the scenario (:func:`trial_outcome`):

* ``outcome``: ``"converged"``; ``"gridlock"`` (not converged and at the end every agent slower
  than ``GRIDLOCK_SPEED``: since a converged agent is within ``goal_pos_tol`` and slower than
  ``goal_vel_tol`` > ``GRIDLOCK_SPEED``, at least one of the still agents is away from its goal);
  or ``"moving"`` (not converged, some agent still moving at the end);
* ``n_reached``: agents that reached their goal (within the convergence tolerances) at some
  instant; ``mean_time_to_goal``, ``max_time_to_goal``: mean and max of the first such instant
  over those agents (empty when none did; compare ``n_reached`` with N);
* ``mean_path_ratio``, ``max_path_ratio``: path length / straight-line start-goal distance,
  over the agents whose goal is at least ``MIN_STRAIGHT`` away (1 = a straight line);
* ``h_min_coop``, ``h_min_noncoop``, ``h_min_none_none``: min of ``pair_h_min`` over the pairs
  of two cooperating agents, of a cooperating and a non-cooperating agent (policy ``"none"``),
  and of two non-cooperating agents (None when the row has no such pair).

The aggregates over a row's trials are :func:`liveness_row` and :func:`safety_row`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cbf_marl.barriers import pair_index
from cbf_marl.metrics import GRIDLOCK_SPEED
from cbf_marl.params import ArenaParams
from cbf_marl.policies.spec import assignment_of
from cbf_marl.scenarios import Scenario

FloatArray = NDArray[np.float64]

#: a "serious" collision: h_min below this (h = -1 is a centre distance of sqrt(15) = 3.87,
#: 0.13 inside 2 r0 = 4, the size of the paper's DF/DR Table I violations)
SERIOUS_H_MIN = -1.0
#: path ratios only for agents whose goal is at least this far from their start
MIN_STRAIGHT = 1.0
#: the policy of a non-cooperating agent (follows its nominal, ignores everyone)
NONCOOP = "none"

#: per-trial columns added by :func:`trial_outcome` (trials.csv)
OUTCOME_COLUMNS: tuple[str, ...] = (
    "outcome",
    "n_reached",
    "mean_time_to_goal",
    "max_time_to_goal",
    "mean_path_ratio",
    "max_path_ratio",
    "h_min_coop",
    "h_min_noncoop",
    "h_min_none_none",
)

#: columns of liveness.csv (after ``table, policy``)
LIVENESS_COLUMNS: tuple[str, ...] = (
    "trials",
    "n_converged",
    "n_gridlock",
    "n_moving",
    "t_mean",
    "agent_t_mean",
    "agent_t_max",
    "n_agents_unreached",
    "path_ratio_mean",
    "path_ratio_max",
)

#: columns of safety.csv (after ``table, policy``)
SAFETY_COLUMNS: tuple[str, ...] = (
    "h_min",
    "n_collided",
    "n_serious",
    "h_min_coop",
    "n_collided_coop",
    "h_min_noncoop",
    "n_collided_noncoop",
    "n_serious_noncoop",
    "h_min_none_none",
)


#: samples x pairs per chunk of the per-pair minimum (about 32 MB of pair differences)
_CHUNK_ELEMENTS = 2_000_000


def trajectory_extras(
    p: FloatArray, v: FloatArray, goals: FloatArray, true_r_sq: float
) -> dict[str, list[float]]:
    """Per-pair minimum barrier and final speeds/distances of a recorded trial.

    Args:
        p, v: positions and velocities, shape (steps + 1, n_agents, 2).
        goals: shape (n_agents, 2).
        true_r_sq: (2 r0)^2.
    """
    p = np.asarray(p, dtype=float)
    v = np.asarray(v, dtype=float)
    n = p.shape[1]
    if n > 1:
        pair_min = np.full(n * (n - 1) // 2, np.inf)
        # pair_index order: agent i's pairs (i, i+1..n-1) are one contiguous run, so
        # p_i - p_j is a broadcast of slices (the same subtraction as gathering by pair_index,
        # without the gathers: 2.1x at N = 1000), in chunks of samples (the whole (T, P, 2)
        # array is 8 GB at N = 1000 over 2000 steps)
        s = 0
        for i in range(n - 1):
            m = n - 1 - i
            run = pair_min[s : s + m]
            chunk = max(1, _CHUNK_ELEMENTS // m)
            for t0 in range(0, p.shape[0], chunk):
                pt = p[t0 : t0 + chunk]
                xi = pt[:, i : i + 1, :] - pt[:, i + 1 :, :]  # (chunk, m, 2)
                np.minimum(run, (np.einsum("tpk,tpk->tp", xi, xi) - true_r_sq).min(axis=0),
                           out=run)
            s += m
    else:
        pair_min = np.zeros(0)
    return {
        "pair_h_min": [float(x) for x in pair_min],
        "final_speed": [float(x) for x in np.linalg.norm(v[-1], axis=1)],
        "final_dist": [float(x) for x in np.linalg.norm(p[-1] - goals, axis=1)],
    }


def classify(
    converged: bool, final_speed: Sequence[float], speed_tol: float = GRIDLOCK_SPEED
) -> str:
    """``"converged"``, ``"gridlock"`` (every agent nearly still) or ``"moving"``."""
    if converged:
        return "converged"
    return "gridlock" if max(final_speed, default=0.0) < speed_tol else "moving"


def _min_or_none(xs: Sequence[float]) -> float | None:
    return min(xs) if len(xs) else None


def pair_split(pair_h_min: Sequence[float], assignment: Sequence[str]) -> dict[str, float | None]:
    """min h over cooperating pairs, cooperating/non-cooperating pairs and non-cooperating pairs."""
    n = len(assignment)
    iu, ju = pair_index(n)
    if len(pair_h_min) != len(iu):
        raise ValueError(f"pair_h_min has {len(pair_h_min)} entries, {n} agents have {len(iu)}")
    coop = np.array([a != NONCOOP for a in assignment])
    groups: dict[str, list[float]] = {"coop": [], "noncoop": [], "none_none": []}
    for k, h in enumerate(pair_h_min):
        c = int(coop[iu[k]]) + int(coop[ju[k]])
        groups[("none_none", "noncoop", "coop")[c]].append(float(h))
    return {f"h_min_{g}": _min_or_none(xs) for g, xs in groups.items()}


def trial_outcome(
    result: Mapping[str, Any], scenario: Scenario, policy: str, params: ArenaParams
) -> dict[str, Any]:
    """The :data:`OUTCOME_COLUMNS` of one trial from its cached result (module docstring)."""
    n = scenario.n_agents
    t_goal = [t for t in result["time_to_goal"] if t is not None]
    straight = np.linalg.norm(np.asarray(scenario.goals) - np.asarray(scenario.starts), axis=1)
    ratios = [
        float(L / d)
        for L, d in zip(result["path_length"], straight, strict=True)
        if d >= MIN_STRAIGHT
    ]
    out: dict[str, Any] = {
        "outcome": classify(result["converge_time"] is not None, result["final_speed"]),
        "n_reached": len(t_goal),
        "mean_time_to_goal": float(np.mean(t_goal)) if t_goal else None,
        "max_time_to_goal": max(t_goal) if t_goal else None,
        "mean_path_ratio": float(np.mean(ratios)) if ratios else None,
        "max_path_ratio": max(ratios) if ratios else None,
    }
    out.update(pair_split(result["pair_h_min"], assignment_of(policy, n)))
    return out


def _mean(xs: Sequence[float | None]) -> float | None:
    ys = [x for x in xs if x is not None]
    return float(np.mean(ys)) if ys else None


def _max(xs: Sequence[float | None]) -> float | None:
    ys = [x for x in xs if x is not None]
    return max(ys) if ys else None


def liveness_row(records: Sequence[Mapping[str, Any]], n_agents: int) -> dict[str, Any]:
    """A liveness.csv row over a row's per-trial records (trials.csv dicts).

    ``agent_t_mean``: mean over trials of ``mean_time_to_goal``; ``agent_t_max``: the largest
    time any agent needed to reach its goal (over the agents that reached it);
    ``n_agents_unreached``: agent-trials that never reached their goal.
    """
    outcomes = [r["outcome"] for r in records]
    times = [r["converge_time"] for r in records if r["converge_time"] is not None]
    return {
        "trials": len(records),
        "n_converged": outcomes.count("converged"),
        "n_gridlock": outcomes.count("gridlock"),
        "n_moving": outcomes.count("moving"),
        "t_mean": float(np.mean(times)) if times else None,
        "agent_t_mean": _mean([r["mean_time_to_goal"] for r in records]),
        "agent_t_max": _max([r["max_time_to_goal"] for r in records]),
        "n_agents_unreached": sum(n_agents - int(r["n_reached"]) for r in records),
        "path_ratio_mean": _mean([r["mean_path_ratio"] for r in records]),
        "path_ratio_max": _max([r["max_path_ratio"] for r in records]),
    }


def safety_row(records: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """A safety.csv row: collisions (h_min < 0), serious ones (< ``SERIOUS_H_MIN``), per pair
    type."""

    def col(name: str) -> list[float]:
        return [r[name] for r in records if r.get(name) is not None]

    h, hc, hn = col("h_min"), col("h_min_coop"), col("h_min_noncoop")
    return {
        "h_min": _min_or_none(h),
        "n_collided": sum(x < 0 for x in h),
        "n_serious": sum(x < SERIOUS_H_MIN for x in h),
        "h_min_coop": _min_or_none(hc),
        "n_collided_coop": sum(x < 0 for x in hc),
        "h_min_noncoop": _min_or_none(hn),
        "n_collided_noncoop": sum(x < 0 for x in hn),
        "n_serious_noncoop": sum(x < SERIOUS_H_MIN for x in hn),
        "h_min_none_none": _min_or_none(col("h_min_none_none")),
    }


def worst_pair(
    p: FloatArray, assignment: Sequence[str], true_r_sq: float, kind: str = "noncoop"
) -> tuple[float, int, int, int]:
    """(h, sample k, agent i, agent j) of the smallest barrier value over the pairs of ``kind``
    (``"coop"``, ``"noncoop"``, ``"none_none"``, ``"all"``) of a trajectory p (T, N, 2); for
    ``"noncoop"``, i is the cooperating agent. (inf, -1, -1, -1) when the kind has no pair."""
    p = np.asarray(p, dtype=float)
    iu, ju = pair_index(p.shape[1])
    coop = np.array([a != NONCOOP for a in assignment])
    n_coop = coop[iu].astype(int) + coop[ju].astype(int)
    want = {"none_none": n_coop == 0, "noncoop": n_coop == 1, "coop": n_coop == 2}
    mask = np.ones(len(iu), bool) if kind == "all" else want[kind]
    if not mask.any():
        return float("inf"), -1, -1, -1
    xi = p[:, iu[mask], :] - p[:, ju[mask], :]
    h = np.einsum("tpk,tpk->tp", xi, xi) - true_r_sq
    k, m = np.unravel_index(int(np.argmin(h)), h.shape)
    i, j = int(iu[mask][m]), int(ju[mask][m])
    if kind == "noncoop" and not coop[i]:
        i, j = j, i
    return float(h[k, m]), int(k), i, j
