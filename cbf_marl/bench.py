"""Step benchmark: wall time of one whole control step (every agent's QP) per policy and N.

For N > 5 the arena is scaled so that the agent density stays the paper's
(:func:`cbf_marl.params.scaled_params`: (R0 - r0)^2 / N held at its N = 5 value), and
trials are drawn with the sequential sampler. Steps are timed inside real closed-loop trials
(LQR nominal), so the mix of "nominal passes" and "QP solved" steps is the one a Monte Carlo
run sees; trials are chained until ``steps`` filter calls have been timed. A step's time is the
LQR nominal's call plus the filter's call (every agent's QP), as a real-time controller pays.
``sensing_radius`` (default inf, the paper's all-pairs semantics) is the filters' option.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import replace
from typing import Any

import numpy as np

from cbf_marl.montecarlo.trial import StepInfo, run_trial
from cbf_marl.params import ArenaParams, scaled_params
from cbf_marl.policies import make_policy
from cbf_marl.policies.nominal import LQR
from cbf_marl.scenarios import sample_trials


class _TimedLQR(LQR):
    """The paper's LQR nominal, recording the wall time of its last call."""

    last = 0.0

    def __call__(self, p, v, a_prev=None):  # type: ignore[no-untyped-def]  # noqa: ANN001
        t0 = time.perf_counter()
        u0 = super().__call__(p, v, a_prev)
        self.last = time.perf_counter() - t0
        return u0


def bench_step(
    policy: str,
    n_agents: int,
    steps: int = 200,
    solver: str = "daqp",
    seed: int = 0,
    sensing_radius: float = math.inf,
    overrides: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Median and 99th percentile wall time (seconds) of a whole control step
    (LQR nominal + every agent's filter). ``overrides``: ArenaParams fields (e.g.
    ``lqr_max_speed``) applied before the arena is scaled to ``n_agents``."""
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps!r}")
    params = scaled_params(n_agents, replace(ArenaParams(), **(overrides or {})))
    opts = {} if math.isinf(sensing_radius) else {"sensing_radius": sensing_radius}
    filt = make_policy(policy, params, solver=solver, **opts)
    nominal = _TimedLQR(params)
    times: list[float] = []

    def record(info: StepInfo) -> None:
        times.append(info.seconds + nominal.last)

    trial = 0
    while len(times) < steps:
        (sc,) = sample_trials(1, seed=seed + 1000 * trial, params=params, n_agents=n_agents)
        run_trial(
            filt,
            sc,
            params,
            nominal=nominal,
            record=False,
            max_steps=steps - len(times),
            on_step=record,
        )
        trial += 1
    t = np.array(times[:steps])
    return {
        "policy": policy,
        "n_agents": n_agents,
        "sensing_radius": None if math.isinf(sensing_radius) else sensing_radius,  # None: all
        "solver": solver,
        "median_s": float(np.median(t)),
        "p99_s": float(np.percentile(t, 99)),
        "mean_s": float(t.mean()),
        "steps": int(t.size),
        "arena_radius": params.arena_radius,
        "overrides": dict(overrides or {}),
    }
