"""Running many trials: :class:`TrialSpec` (everything a trial's result depends on),
:func:`run_trials` / :func:`iter_trials` (in parallel, cost-balanced, in lock step where exact).

Trials are shipped to joblib workers in batches (cost-balanced, longest first) by
:mod:`cbf_marl.montecarlo.parallel`; trials of one :func:`lockstep_key` are simulated together
(:func:`cbf_marl.montecarlo.batch.simulate_batch`, the same floats). Each trial is a pure
function of its spec, so the numbers do not depend on ``n_jobs``, the backend or the completion
order. The tables (:mod:`cbf_marl.montecarlo.tables`), the nominal comparison, the studies and
the scripts all run trials through here.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from cbf_marl.montecarlo import parallel
from cbf_marl.montecarlo.batch import batchable, simulate_batch
from cbf_marl.montecarlo.cache import loaded_code_version
from cbf_marl.montecarlo.trial import result_dict, run_trial
from cbf_marl.params import ArenaParams
from cbf_marl.scenarios import Scenario

#: estimated cost (control steps) of a trial whose length is not known yet
_DEFAULT_TRIAL_STEPS = 300


class CodeVersionMismatchError(RuntimeError):
    """A worker computed with other code than the source the cache keys were made from."""


@dataclass(frozen=True)
class TrialSpec:
    """One trial to run: everything its result depends on (a pure function of these fields).

    ``options`` are the filter's keyword options as sorted (key, value) pairs.
    """

    policy: str
    scenario: Scenario
    params: ArenaParams
    nominal: str = "lqr"
    options: tuple[tuple[str, Any], ...] = ()
    max_steps: int | None = None

    @classmethod
    def make(cls, policy: str, scenario: Scenario, params: ArenaParams, nominal: str = "lqr",
             options: Mapping[str, Any] | None = None, max_steps: int | None = None) -> TrialSpec:
        return cls(policy, scenario, params, nominal, tuple(sorted((options or {}).items())),
                   max_steps)


def run_spec(spec: TrialSpec) -> dict[str, Any]:
    """The result dict (:func:`~cbf_marl.montecarlo.trial.result_dict`) of one trial."""
    res = run_trial(spec.policy, spec.scenario, spec.params, nominal=spec.nominal, record=True,
                    max_steps=spec.max_steps, **dict(spec.options))
    return result_dict(res, spec.params.true_r_sq)


#: per (policy, params, nominal, options, n_agents): whether the trials run in lock step
_LOCKSTEP: dict[tuple[Any, ...], bool] = {}


def lockstep_key(spec: TrialSpec) -> tuple[Any, ...] | None:
    """The group of trials ``spec`` can run in lock step with
    (:func:`cbf_marl.montecarlo.batch.simulate_batch`), or None (the per-trial loop)."""
    if spec.scenario.n_obstacles:
        return None
    key = (spec.policy, spec.params, spec.nominal, spec.options, spec.max_steps,
           spec.scenario.n_agents)
    try:
        ok = _LOCKSTEP.get(key)
    except TypeError:  # an unhashable option value
        return None
    if ok is None:
        ok = _LOCKSTEP[key] = batchable(spec.policy, spec.scenario, spec.params, spec.nominal,
                                        dict(spec.options))
    return key if ok else None


def _run_batch(
    batch: list[tuple[int, TrialSpec]], lockstep: bool = True
) -> tuple[str, list[tuple[int, dict, float]]]:
    """Run a batch of trials (in a worker); returns the worker's code version and (index,
    result, compute seconds) per trial. With ``lockstep``, trials of one :func:`lockstep_key`
    are simulated together (each trial's seconds: its share of the group's, by steps)."""
    out = []
    groups: dict[tuple[Any, ...], list[tuple[int, TrialSpec]]] = {}
    for idx, spec in batch:
        key = lockstep_key(spec) if lockstep else None
        if key is None:
            t0 = time.perf_counter()
            rd = run_spec(spec)
            out.append((idx, rd, time.perf_counter() - t0))
        else:
            groups.setdefault(key, []).append((idx, spec))
    for members in groups.values():
        s0 = members[0][1]
        t0 = time.perf_counter()
        rds = simulate_batch(s0.policy, [s.scenario for _, s in members], s0.params,
                             s0.nominal, dict(s0.options), s0.max_steps)
        elapsed = time.perf_counter() - t0
        weight = [rd["steps"] + 1.0 for rd in rds]
        total = sum(weight)
        out += [
            (idx, rd, elapsed * w / total)
            for (idx, _), rd, w in zip(members, rds, weight, strict=True)
        ]
    return loaded_code_version(), out


def iter_trials(
    specs: Sequence[TrialSpec],
    n_jobs: int = 1,
    costs: Sequence[float] | None = None,
    version: str | None = None,
    max_cost: float = parallel.BATCH_STEPS,
    lockstep: bool = True,
) -> Iterator[tuple[int, dict[str, Any], float]]:
    """(index into ``specs``, result dict, compute seconds) of every trial, as they finish.

    Trials go to the workers of the current backend (:mod:`~cbf_marl.montecarlo.parallel`) in
    cost-balanced batches (``costs``: estimated control steps, default 300 each). With
    ``lockstep`` (default), trials of one :func:`lockstep_key` are batched together and run in
    lock step (the same numbers, faster); ``lockstep=False`` runs every trial by itself. With
    ``version``, a worker whose loaded code differs raises :class:`CodeVersionMismatchError`.
    """
    costs = [float(_DEFAULT_TRIAL_STEPS)] * len(specs) if costs is None else list(costs)
    tasks = list(enumerate(specs))
    groups = [lockstep_key(s) for s in specs] if lockstep else None
    batches = parallel.make_batches(tasks, costs, parallel.effective_n_jobs(n_jobs), max_cost,
                                    groups)
    run = _run_batch if lockstep else functools.partial(_run_batch, lockstep=False)
    for worker_version, out in parallel.parallel_map(run, batches, n_jobs):
        if version is not None and worker_version != version:
            raise CodeVersionMismatchError(
                f"a worker computed with cbf_marl {worker_version}, but the source on disk "
                f"is {version}: install the same code on every worker, restart a Python "
                "session that imported cbf_marl before the source changed, or rerun if the "
                "source changed during the run (finished trials are kept)"
            )
        yield from out


def run_trials(
    specs: Sequence[TrialSpec],
    n_jobs: int = 1,
    costs: Sequence[float] | None = None,
    seconds: bool = False,
    max_cost: float = parallel.BATCH_STEPS,
    lockstep: bool = True,
) -> list[Any]:
    """The result dicts of ``specs``, in order (computed by ``n_jobs`` workers); with
    ``seconds``, (result dict, compute seconds) pairs; ``lockstep`` as :func:`iter_trials`."""
    results: list[Any] = [None] * len(specs)
    for idx, res, dt in iter_trials(specs, n_jobs, costs, max_cost=max_cost, lockstep=lockstep):
        results[idx] = (res, dt) if seconds else res
    return results
