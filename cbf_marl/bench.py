"""Step benchmark: wall time of one whole control step (every agent's QP) per policy and N.

For N > 5 the arena is scaled so that the agent density stays the paper's
(:func:`cbf_marl.params.scaled_params`: (R0 - r0)^2 / N held at its N = 5 value), and
trials are drawn with the sequential sampler. Steps are timed inside real closed-loop trials
(LQR nominal), so the mix of "nominal passes" and "QP solved" steps is the one a Monte Carlo
run sees; trials are chained until ``steps`` filter calls have been timed.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cbf_marl.montecarlo.trial import StepInfo, run_trial
from cbf_marl.params import scaled_params
from cbf_marl.policies import make_policy
from cbf_marl.scenarios import sample_trials


def bench_step(
    policy: str, n_agents: int, steps: int = 200, solver: str = "daqp", seed: int = 0
) -> dict[str, Any]:
    """Median and 99th percentile wall time (seconds) of a whole control step."""
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps!r}")
    params = scaled_params(n_agents)
    filt = make_policy(policy, params, solver=solver)
    times: list[float] = []

    def record(info: StepInfo) -> None:
        times.append(info.seconds)

    trial = 0
    while len(times) < steps:
        (sc,) = sample_trials(1, seed=seed + 1000 * trial, params=params, n_agents=n_agents)
        run_trial(filt, sc, params, record=False, max_steps=steps - len(times), on_step=record)
        trial += 1
    t = np.array(times[:steps])
    return {
        "policy": policy,
        "n_agents": n_agents,
        "solver": solver,
        "median_s": float(np.median(t)),
        "p99_s": float(np.percentile(t, 99)),
        "mean_s": float(t.mean()),
        "steps": int(t.size),
        "arena_radius": params.arena_radius,
    }
