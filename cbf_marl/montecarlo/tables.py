"""Monte Carlo reproduction of the paper's Tables I and II (Sec. V), resumable and parallel.

The trial set is drawn once (``sample_trials(trials, seed, params, n_agents)``) and the very same
trials are run for every policy.

* Table I: no radius margin.
* Table II: each policy rerun with the barrier margin m = |h_min| of its own Table I row
  (m = 0 when h_min >= 0), r^2 = (2 r0)^2 + m; h_min is still reported against the agents' true
  size (``run_trial`` does that). A mix row's margin ignores pairs of two non-cooperating
  agents (:func:`row_margin`). Table II therefore needs Table I of the same policies, which is
  computed (or read from the cache) whenever Table II is asked for.

A table row (``TABLE_COLUMNS``): t_min, t_max, t_mean over the converged trials only, h_min over
all trials, n_no_converge, n_infeasible (trials with at least one infeasible QP).

Rows are registry keys or mixed populations (``"pcca:4,none:1"``: agents 0-3 run PCCA, agent 4
no filter; :func:`cbf_marl.policies.spec.canonical_row`). Beyond the paper's columns every
trial also gets the :mod:`cbf_marl.montecarlo.outcomes` columns in trials.csv (gridlock/moving,
per-agent times to goal and path ratios, h_min by pair type), aggregated per row in
liveness.csv and safety.csv; table1.csv and table2.csv keep exactly the paper's columns.

Execution: :mod:`cbf_marl.montecarlo.runner` runs the trials (joblib workers, cost-balanced
batches, lock step where exact); each returns only scalar summaries (the trajectory is reduced
in the worker to per-pair minima and final speeds,
:func:`cbf_marl.montecarlo.outcomes.trajectory_extras`), and the main process stores every
finished trial in the :class:`cbf_marl.montecarlo.cache.TrialCache` at once, so an interrupted
run loses at most the batches in flight. The numbers do not depend on ``n_jobs``, the backend or
the completion order.

:func:`summarize` (results -> a table row) is the one way to aggregate trials.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from cbf_marl.montecarlo import parallel
from cbf_marl.montecarlo.cache import (
    EntryBounds,
    TrialCache,
    code_version,
    nominal_fingerprint,
    trial_key,
)
from cbf_marl.montecarlo.config import TABLE_NAMES, PolicyStats, TableConfig, TablesRun
from cbf_marl.montecarlo.outcomes import (
    liveness_row,
    pair_split,
    safety_row,
    trial_outcome,
)
from cbf_marl.montecarlo.report import obstacle_summary, trial_csv_columns, write_outputs
from cbf_marl.montecarlo.runner import (
    _DEFAULT_TRIAL_STEPS,
    CodeVersionMismatchError,
    TrialSpec,
    iter_trials,
)
from cbf_marl.policies import make_policy
from cbf_marl.policies.nominal import make_nominal
from cbf_marl.policies.spec import assignment_of, is_mix, row_label
from cbf_marl.scenarios import Scenario


# ----- tables ---------------------------------------------------------------------------------
def margin_from_h_min(h_min: float) -> float:
    """Table II margin m of a policy from its Table I h_min: |h_min| if h_min < 0, else 0."""
    return float(-h_min) if h_min < 0 else 0.0


def row_margin(row: str, results: Sequence[Mapping[str, Any]], n_agents: int) -> float:
    """Table II margin of a row from its Table I results.

    A policy: :func:`margin_from_h_min` of its h_min. A mix: the same, over the pairs the
    cooperating agents can act on (at least one of the two cooperates): a collision of two
    non-cooperating agents is nobody's to avoid, and a margin from it would only inflate
    everyone's barrier.
    """
    if not is_mix(row):
        return margin_from_h_min(summarize(results)["h_min"])

    assignment = assignment_of(row, n_agents)
    hs = []
    for r in results:
        split = pair_split(r["pair_h_min"], assignment)
        hs += [h for k, h in split.items() if k != "h_min_none_none" and h is not None]
    return margin_from_h_min(min(hs)) if hs else 0.0


def summarize(results: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """A table row from per-trial results (times over converged trials only; None if none)."""
    times = [r["converge_time"] for r in results if r["converge_time"] is not None]
    return {
        "t_min": min(times) if times else None,
        "t_max": max(times) if times else None,
        "t_mean": float(np.mean(times)) if times else None,
        "h_min": min((float(r["h_min"]) for r in results), default=None),
        "n_no_converge": sum(r["converge_time"] is None for r in results),
        "n_infeasible": sum(bool(r["infeasible"]) for r in results),
        # static obstacles only (scenes): min over trials of TrialResult.h_obs_min
        **obstacle_summary(results),
    }


#: corrupt entries named one line each, per table row; the rest are counted in one line
MAX_NAMED_BAD_ENTRIES = 10


def _warn_bad_entries(table: int, policy: str, st: PolicyStats,
                      bad: Sequence[tuple[Path, str]] = ()) -> None:
    for path, why in bad[:MAX_NAMED_BAD_ENTRIES]:
        warnings.warn(f"bad cache entry {path}: {why}; recomputed", RuntimeWarning, stacklevel=3)
    if st.corrupt > min(len(bad), MAX_NAMED_BAD_ENTRIES):
        warnings.warn(
            f"{TABLE_NAMES[table]}, {policy}: {st.corrupt} corrupt cache entries in all "
            "(unreadable, incomplete or impossible values) are recomputed",
            RuntimeWarning,
            stacklevel=3,
        )
    if st.stale:
        warnings.warn(
            f"{TABLE_NAMES[table]}, {policy}: {st.stale} cache entries do not match this run "
            "(policy, options, parameters, margin, scenario, nominal or code changed) and are "
            "recomputed",
            RuntimeWarning,
            stacklevel=3,
        )


def _progress_bars(table: int, policies: Sequence[str], total: int, initial: Mapping[str, int],
                   enabled: bool):
    width = max(len(row_label(p)) for p in policies)
    return {
        p: tqdm(
            total=total,
            initial=initial[p],
            desc=f"{TABLE_NAMES[table]:<8} {row_label(p):<{width}}",
            unit="trial",
            position=k,
            leave=True,
            disable=None if enabled else True,
            dynamic_ncols=True,
        )
        for k, p in enumerate(policies)
    }


def _simulate_table(
    table: int,
    config: TableConfig,
    scenarios: Sequence[Scenario],
    margins: Mapping[str, float],
    nominal_fp: str,
    cache: TrialCache,
    n_jobs: int,
    n_workers: int,
    cost_hint: Mapping[str, Sequence[int]] | None,
    progress: bool,
    version: str,
) -> tuple[dict[str, list[dict]], dict[str, PolicyStats], float]:
    t_start = time.perf_counter()
    n = len(scenarios)
    results: dict[str, list[dict | None]] = {p: [None] * n for p in config.policies}
    stats = {p: PolicyStats() for p in config.policies}
    keys: dict[tuple[str, int], str] = {}
    tasks: list[tuple[str, int]] = []
    specs: list[TrialSpec] = []
    costs: list[float] = []
    for policy in config.policies:
        params = replace(config.run_params, barrier_margin=float(margins[policy]))
        opts = config.options(policy)
        st = stats[policy]
        bad: list[tuple[Path, str]] = []
        for k, sc in enumerate(scenarios):
            key = trial_key(policy, opts, params, sc, nominal_fp, config.max_steps, version)
            keys[policy, k] = key
            bounds = EntryBounds.of(params, sc, config.max_steps)
            status, res = cache.load(table, policy, k, key, bounds)
            if status == "hit":
                results[policy][k] = res
                st.cached += 1
                continue
            if status == "corrupt":
                st.corrupt += 1
                path = cache.path(table, policy, k)
                bad.append((path, cache.reasons.get(path, "unreadable")))
            elif status == "stale":
                st.stale += 1
            tasks.append((policy, k))
            specs.append(TrialSpec.make(policy, sc, params, config.nominal, opts, config.max_steps))
            hint = cost_hint[policy][k] if cost_hint else _DEFAULT_TRIAL_STEPS
            costs.append(float(max(hint, 1)))
        _warn_bad_entries(table, policy, st, bad)

    bars = _progress_bars(table, config.policies, n, {p: stats[p].cached for p in stats},
                          progress)
    n_unstored = 0
    try:
        for idx, res, elapsed in iter_trials(specs, n_jobs, costs, version):
            policy, k = tasks[idx]
            try:
                cache.store(table, policy, k, keys[policy, k], res, float(margins[policy]),
                            elapsed)
            except OSError as exc:  # e.g. a directory in the entry's place: kept in memory
                n_unstored += 1
                if n_unstored == 1:
                    warnings.warn(
                        f"cannot write cache entry {cache.path(table, policy, k)} "
                        f"({exc.strerror or type(exc).__name__}); the result is used but not "
                        "cached (further such entries are counted)",
                        RuntimeWarning,
                        stacklevel=2,
                    )
            results[policy][k] = res
            st = stats[policy]
            st.computed += 1
            st.compute_seconds += elapsed
            st.finished_at = time.perf_counter() - t_start
            bars[policy].update(1)
    finally:
        for bar in bars.values():
            bar.close()
    if n_unstored > 1:
        warnings.warn(f"{TABLE_NAMES[table]}: {n_unstored} results could not be cached",
                      RuntimeWarning, stacklevel=2)
    missing = [(p, k) for p in results for k, r in enumerate(results[p]) if r is None]
    if missing:  # pragma: no cover - a backend that dropped work
        raise RuntimeError(f"{len(missing)} trials of {TABLE_NAMES[table]} returned no result")
    return results, stats, time.perf_counter() - t_start  # type: ignore[return-value]


def run_tables(
    config: TableConfig,
    out_dir: str | Path = "results",
    n_jobs: int = -1,
    backend: str = "loky",
    address: str | None = None,
    progress: bool = True,
    write: bool = True,
) -> TablesRun:
    """Simulate (or resume) the tables of ``config`` and write the outputs into ``out_dir``.

    Args:
        config: what to compute.
        out_dir: output directory; per-trial results are cached under ``out_dir/cache``.
        n_jobs: joblib workers (-1: all cores, or all cluster CPUs with ray/dask).
        backend: ``"loky"``, ``"ray"`` or ``"dask"``.
        address: cluster address for ray/dask (None: environment or a local cluster).
        progress: show tqdm bars (on stderr; hidden when it is not a terminal).
        write: write the output files (table1.csv, table2.csv, tables.md, tables.json,
            trials.csv).

    Raises:
        ValueError: bad arguments. BackendUnavailableError: ray/dask not installed.
    """
    if isinstance(n_jobs, bool) or not isinstance(n_jobs, int) or n_jobs == 0:
        raise ValueError(f"jobs must be a non-zero integer (-1: all cores), got {n_jobs!r}")
    if backend not in parallel.BACKENDS:
        raise ValueError(
            f"unknown backend {backend!r}; choose one of {', '.join(parallel.BACKENDS)}"
        )
    out_dir = Path(out_dir)
    params = config.run_params
    nominal_fp = nominal_fingerprint(config.nominal)
    make_nominal(config.nominal, params)  # fail early (missing model, missing rl extra)
    for policy in config.policies:  # fail early on bad policy options
        if config.options(policy) or is_mix(policy):
            make_policy(policy, params, **config.options(policy))
    config.check_size("trials")
    scenarios = config.trial_set()
    cache = TrialCache(out_dir / "cache")

    all_results: dict[tuple[int, str], list[dict]] = {}
    all_stats: dict[tuple[int, str], PolicyStats] = {}
    wall: dict[int, float] = {}
    margins0 = {p: config.table1_margin for p in config.policies}  # 0: the paper's Table I
    margins = dict(margins0)
    version = code_version()

    def simulate(table, margins, hint):
        args = (table, config, scenarios, margins, nominal_fp, cache, n_jobs, n_workers, hint,
                progress, version)
        try:
            return _simulate_table(*args)
        except CodeVersionMismatchError:
            if backend != "loky" or parallel.effective_n_jobs(n_jobs) == 1:
                raise
            # loky reuses worker processes across runs: ones started before the source
            # changed still run the old code. Start fresh workers once and resume.
            parallel.restart_local_workers()
            return _simulate_table(*args)

    with parallel.backend_context(backend, n_jobs, address):
        n_workers = parallel.effective_n_jobs(n_jobs)
        res1, st1, wall[1] = simulate(1, margins0, None)
        for p in config.policies:
            all_results[1, p], all_stats[1, p] = res1[p], st1[p]
        if 2 in config.computed_tables:
            margins = {p: row_margin(p, res1[p], config.n_agents) for p in res1}
            hint = {p: [r["steps"] for r in res1[p]] for p in res1}
            res2, st2, wall[2] = simulate(2, margins, hint)
            for p in config.policies:
                all_results[2, p], all_stats[2, p] = res2[p], st2[p]

    rows = {
        t: {p: summarize(all_results[t, p]) for p in config.policies}
        for t in config.computed_tables
    }
    records = []
    columns = trial_csv_columns(config, scenarios)
    liveness: dict[int, dict[str, dict[str, Any]]] = {}
    safety: dict[int, dict[str, dict[str, Any]]] = {}
    for t in config.computed_tables:
        m = margins if t == 2 else margins0
        liveness[t], safety[t] = {}, {}
        for p in config.policies:
            recs = []
            for k, r in enumerate(all_results[t, p]):
                rec = {"table": t, "policy": p, "trial": k, "margin": m[p]}
                rec.update({c: r[c] for c in columns if c in r})
                rec.update(trial_outcome(r, scenarios[k], p, params))
                recs.append({c: rec[c] for c in columns})
            liveness[t][p] = liveness_row(recs, config.n_agents)
            safety[t][p] = safety_row(recs)
            records += recs
    run = TablesRun(config, rows, margins, records, all_results, all_stats, wall, n_workers,
                    version, liveness=liveness, safety=safety)
    if write:
        run.files = write_outputs(run, out_dir)
    return run

