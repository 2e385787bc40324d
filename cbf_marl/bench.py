"""Step benchmark: wall time of one whole control step (every agent's QP) per policy and N.

For N > 5 the arena is scaled so that the agent density stays the paper's
(:func:`cbf_marl.params.scaled_arena_radius`: (R0 - r0)^2 / N held at its N = 5 value), and
trials are drawn with the sequential sampler. Steps are timed inside real closed-loop trials
(LQR nominal), so the mix of "nominal passes" and "QP solved" steps is the one a Monte Carlo
run sees; trials are chained until ``steps`` filter calls have been timed.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np

from cbf_marl.params import ArenaParams, scaled_arena_radius
from cbf_marl.policies import make_policy
from cbf_marl.policies.base import PublicState, SafetyFilter
from cbf_marl.scenarios import sample_trials


class _Timed(SafetyFilter):
    """Wraps a filter and records the wall time of every call."""

    def __init__(self, inner: SafetyFilter) -> None:
        self.inner = inner
        self.params = inner.params
        self.name = inner.name  # type: ignore[misc]
        self.times: list[float] = []

    def reset(self, n_agents: int) -> None:
        self.inner.reset(n_agents)

    def __call__(self, state: PublicState, u_nom: np.ndarray):  # type: ignore[override]
        t0 = time.perf_counter()
        res = self.inner(state, u_nom)
        self.times.append(time.perf_counter() - t0)
        return res


def bench_params(n_agents: int, base: ArenaParams | None = None) -> ArenaParams:
    """Paper parameters with the arena scaled for ``n_agents`` (density kept)."""
    base = base or ArenaParams()
    return dataclasses.replace(
        base, n_agents=n_agents, arena_radius=scaled_arena_radius(n_agents, base)
    )


def bench_step(
    policy: str, n_agents: int, steps: int = 200, solver: str = "daqp", seed: int = 0
) -> dict[str, Any]:
    """Median and 99th percentile wall time (seconds) of a whole control step."""
    from cbf_marl.montecarlo import run_trial

    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps!r}")
    params = bench_params(n_agents)
    timed = _Timed(make_policy(policy, params, solver=solver))
    trial = 0
    while len(timed.times) < steps:
        (sc,) = sample_trials(1, seed=seed + 1000 * trial, params=params, n_agents=n_agents)
        run_trial(timed, sc, params, record=False, max_steps=steps - len(timed.times))
        trial += 1
    t = np.array(timed.times[:steps])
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
