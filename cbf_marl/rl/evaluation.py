"""Evaluating a nominal controller (an LQR gain or a trained policy) behind a safety filter on
fixed trials: the columns of the safe-RL comparison (docs/rl.md).

Per (nominal, filter): the share of trials in which every agent converged within the paper's
100 s horizon, the mean convergence time over those, h_min (the minimum over trials and time of
|xi_ij|^2 - (2 r0)^2), the trials with a collision (h_min < 0), the trials with an infeasible
QP, and the mean episode cost (the env's safety cost, :func:`cbf_marl.metrics.safety_cost`,
summed over the trial's steps and agents: agent-steps in contact with another agent, counted
per contact, plus agent-steps outside the arena).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cbf_marl.metrics import safety_cost
from cbf_marl.montecarlo.trial import TrialResult, run_trial
from cbf_marl.params import ArenaParams
from cbf_marl.policies.nominal import NominalController, make_nominal
from cbf_marl.policies.rl import RLNominal
from cbf_marl.scenarios import Scenario, sample_trials

#: the keys of :func:`evaluate_nominal`'s result (plain Python numbers)
EVAL_KEYS = (
    "trials",
    "success_rate",
    "converge_time_mean",
    "h_min",
    "collisions",
    "infeasible",
    "episode_cost_mean",
)


def trial_cost(result: TrialResult, params: ArenaParams) -> float:
    """The episode cost of a recorded trial: the safety cost of every state after a step,
    summed over steps and agents (what the training env's ``infos[agent]["cost"]`` adds up)."""
    if result.p is None:
        raise ValueError("trial_cost needs a trial run with record=True")
    return float(sum(safety_cost(p, params).sum() for p in result.p[1:]))


def evaluate_nominal(
    nominal: str | NominalController,
    shield: str,
    scenarios: Sequence[Scenario],
    params: ArenaParams | None = None,
) -> dict[str, Any]:
    """Run ``nominal`` behind ``shield`` (``"none"``: unfiltered) on every scenario over the
    full horizon; the summary of :data:`EVAL_KEYS`.

    Args:
        nominal: ``"lqr"``, ``"rl:PATH"`` or a NominalController (reset per trial).
        shield: a policy registry key or ``"none"``.
        scenarios: the trials (e.g. ``sample_trials(100, 1)``).
        params: the arena (``params.lqr_q`` is the LQR's gain).
    """
    params = params or ArenaParams()
    nom = make_nominal(nominal, params)
    times, h_min, collisions, infeasible, costs = [], np.inf, 0, 0, []
    for sc in scenarios:
        r = run_trial(shield, sc, params, nominal=nom, record=True)
        if r.converge_time is not None:
            times.append(r.converge_time)
        h_min = min(h_min, r.h_min)
        collisions += int(r.collided)
        infeasible += int(r.infeasible)
        costs.append(trial_cost(r, params))
    n = len(scenarios)
    return {
        "trials": n,
        "success_rate": len(times) / max(n, 1),
        "converge_time_mean": float(np.mean(times)) if times else None,
        "h_min": float(h_min),
        "collisions": collisions,
        "infeasible": infeasible,
        "episode_cost_mean": float(np.mean(costs)) if costs else 0.0,
    }


def evaluate(
    model_path: str | Path,
    shields: Sequence[str],
    n_trials: int,
    seed: int = 10_000,
    n_agents: int = 5,
) -> dict[str, dict[str, dict[str, Any]]]:
    """Deterministic RL and LQR nominals under each of ``shields`` on
    ``sample_trials(n_trials, seed)``, over the paper's full horizon:
    ``{shield: {"rl": summary, "lqr": summary}}`` (see :func:`evaluate_nominal`)."""
    params = ArenaParams(n_agents=n_agents)
    trials = sample_trials(n_trials, seed, params)
    rl = RLNominal(model_path, params)
    return {
        shield: {
            "rl": {"seed": seed, **evaluate_nominal(rl, shield, trials, params)},
            "lqr": {"seed": seed, **evaluate_nominal("lqr", shield, trials, params)},
        }
        for shield in shields
    }
