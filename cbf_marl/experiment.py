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
no filter; :func:`canonical_row`). Beyond the paper's columns every trial also gets the
:mod:`cbf_marl.outcomes` columns in trials.csv (gridlock/moving, per-agent times to goal and path
ratios, h_min by pair type), aggregated per row in liveness.csv and safety.csv; table1.csv and
table2.csv keep exactly the paper's columns.

Execution: trials are shipped to joblib workers in batches (cost-balanced, longest first), each
returns only scalar summaries (the trajectory is reduced in the worker to per-pair minima and
final speeds, :func:`cbf_marl.outcomes.trajectory_extras`), and the main process stores every
finished trial in the :class:`cbf_marl.cache.TrialCache` at once, so an interrupted run loses at
most the batches in flight. Each trial is a pure function of (scenario, policy, options, params,
nominal), so the numbers do not depend on ``n_jobs``, the backend or the completion order.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import json
import math
import time
import warnings
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from cbf_marl.cache import (
    RESULT_FIELDS,
    TrialCache,
    atomic_write_text,
    code_version,
    nominal_fingerprint,
    trial_key,
)
from cbf_marl.montecarlo import run_trial
from cbf_marl.outcomes import (
    LIVENESS_COLUMNS,
    OUTCOME_COLUMNS,
    SAFETY_COLUMNS,
    SERIOUS_H_MIN,
    liveness_row,
    safety_row,
    trajectory_extras,
    trial_outcome,
)
from cbf_marl.paper import PAPER_TABLES, PAPER_TRIALS, TABLE_COLUMNS
from cbf_marl.params import ArenaParams
from cbf_marl.policies import POLICIES, display_name, get_policy_class, make_policy
from cbf_marl.policies.base import DecentralizedFilter
from cbf_marl.scenarios import Scenario, sample_trials

#: joblib backends accepted by ``run_tables``; ray and dask come from the ``dist`` extra
BACKENDS: tuple[str, ...] = ("loky", "ray", "dask")

#: the CSV header of table1.csv / table2.csv
TABLE_CSV_COLUMNS: tuple[str, ...] = ("policy", *TABLE_COLUMNS)

#: the CSV header of trials.csv (one row per table, policy and trial)
TRIAL_CSV_COLUMNS: tuple[str, ...] = (
    "table",
    "policy",
    "trial",
    "converge_time",
    "h_min",
    "infeasible",
    "steps",
    "collided",
    "margin",
    "n_infeasible_steps",
    "n_least_infeasible",
    "n_clipped",
    "max_accel_used",
    "max_wall_slack",
    *OUTCOME_COLUMNS,
)

#: the CSV headers of liveness.csv and safety.csv (one row per table and policy)
LIVENESS_CSV_COLUMNS: tuple[str, ...] = ("table", "policy", *LIVENESS_COLUMNS)
SAFETY_CSV_COLUMNS: tuple[str, ...] = ("table", "policy", *SAFETY_COLUMNS)

#: options that make_policy takes for every decentralized filter (measurement noise)
SENSING_OPTIONS: tuple[str, ...] = ("pos_noise", "vel_noise", "noise_seed")

#: format of tables.json
TABLES_JSON_FORMAT = 1

_TABLE_NAMES = {1: "Table I", 2: "Table II"}
#: estimated cost (control steps) of a trial whose length is not known yet
_DEFAULT_TRIAL_STEPS = 300
#: upper bound on the estimated steps shipped in one batch (keeps the straggler tail short)
_BATCH_STEPS = 1200


class BackendUnavailableError(RuntimeError):
    """A parallel backend whose optional packages are not installed."""


class CodeVersionMismatchError(RuntimeError):
    """A worker computed with other code than the source the cache keys were made from."""


def is_mix(row: str) -> bool:
    """A mixed-population row (``"pcca:4,none:1"``) rather than a registry key."""
    return ":" in row or "," in row


def canonical_row(row: str) -> str:
    """A registry key as is; a mix spec with counts, runs merged: ``"pcca,pcca:3,none"`` ->
    ``"pcca:4,none:1"`` (order kept: agent i runs the i-th listed policy)."""
    from cbf_marl.policies.mixed import parse_mix

    row = row.strip()
    if not is_mix(row):
        return row
    runs: list[list[Any]] = []
    for name in parse_mix(row):
        if runs and runs[-1][0] == name:
            runs[-1][1] += 1
        else:
            runs.append([name, 1])
    return ",".join(f"{name}:{k}" for name, k in runs)


def row_label(row: str) -> str:
    """Table label: the registry's display name, or per run of a mix (``"PCCA:4,none:1"``)."""
    if not is_mix(row):
        return display_name(row)
    runs = (r.partition(":") for r in canonical_row(row).split(","))
    return ",".join(f"{display_name(name)}:{k}" for name, _, k in runs)


def option_accepted(row: str, key: str) -> bool:
    """Whether the filter of ``row`` takes option ``key`` (``--policy-option`` goes only there).

    Measurement noise (``pos_noise``, ``vel_noise``, ``noise_seed``) applies to every
    decentralized filter and every mix; other options to a policy whose constructor has that
    parameter, or to a mix with at least one such policy (the mix passes it to those only).
    """
    import inspect

    from cbf_marl.policies.mixed import parse_mix

    names = parse_mix(row) if is_mix(row) else [row]
    classes = [get_policy_class(name) for name in dict.fromkeys(names)]
    if key in SENSING_OPTIONS:
        return is_mix(row) or issubclass(classes[0], DecentralizedFilter)
    if key in ("self", "params"):
        return False
    return any(key in inspect.signature(cls.__init__).parameters for cls in classes)


#: the code version of the modules this process has loaded (``code_version()`` reads the disk)
LOADED_CODE_VERSION = code_version()


@dataclass(frozen=True)
class TableConfig:
    """What a table run computes; everything here (and only this) determines the numbers.

    Attributes:
        trials: number of Monte Carlo trials (paper: 100).
        seed: seed of :func:`cbf_marl.scenarios.sample_trials`.
        policies: the rows, run in this order: registry keys (default: every registered policy)
            and mixed populations (``"pcca:4,none:1"``, counts summing to ``n_agents``).
        nominal: nominal controller spec, ``"lqr"`` or ``"rl:PATH"``.
        n_agents: agents per trial (paper: 5).
        tables: which tables to report, a subset of (1, 2); Table II implies Table I.
        params: arena and controller parameters (``n_agents`` and ``barrier_margin`` are set
            by the run).
        policy_options: per policy, keyword options of its filter (e.g.
            ``{"pcca_lpf": {"lowpass_tau": 0.1}}``).
        max_steps: optional cap on the control steps per trial (default: the horizon).
    """

    trials: int = 100
    seed: int = 0
    policies: tuple[str, ...] = tuple(POLICIES)
    nominal: str = "lqr"
    n_agents: int = 5
    tables: tuple[int, ...] = (1, 2)
    params: ArenaParams = field(default_factory=ArenaParams)
    policy_options: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    max_steps: int | None = None

    def __post_init__(self) -> None:
        if isinstance(self.trials, bool) or not isinstance(self.trials, int) or self.trials < 1:
            raise ValueError(f"trials must be a positive integer, got {self.trials!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
        if isinstance(self.n_agents, bool) or not isinstance(self.n_agents, int):
            raise ValueError(f"n_agents must be an integer, got {self.n_agents!r}")
        if self.n_agents < 1:
            raise ValueError(f"n_agents must be >= 1, got {self.n_agents!r}")
        policies = tuple(canonical_row(p) for p in self.policies)
        if not policies:
            raise ValueError("policies must name at least one policy")
        for p in policies:
            if is_mix(p):
                from cbf_marl.policies.mixed import Mixed, parse_mix

                Mixed(assignment=p)  # unknown or centralized policies: ValueError
                if len(parse_mix(p)) != self.n_agents:
                    raise ValueError(
                        f"mix {p!r} assigns {len(parse_mix(p))} agents, but n_agents is "
                        f"{self.n_agents}"
                    )
            else:
                get_policy_class(p)  # ValueError listing the known policies
        if len(set(policies)) != len(policies):
            raise ValueError(f"policies must not repeat, got {', '.join(policies)}")
        object.__setattr__(self, "policies", policies)
        tables = tuple(sorted(set(self.tables)))
        if not tables or any(t not in (1, 2) for t in tables):
            raise ValueError(f"tables must be a non-empty subset of 1, 2; got {self.tables!r}")
        object.__setattr__(self, "tables", tables)
        opts = {canonical_row(p): dict(o) for p, o in self.policy_options.items()}
        for p in opts:
            if p not in policies:
                raise ValueError(f"policy_options given for {p!r}, which is not run")
        object.__setattr__(self, "policy_options", opts)
        if self.max_steps is not None and self.max_steps < 0:
            raise ValueError(f"max_steps must be >= 0, got {self.max_steps!r}")
        if not isinstance(self.nominal, str):
            raise ValueError(f"nominal must be a spec string, got {self.nominal!r}")

    @property
    def run_params(self) -> ArenaParams:
        """``params`` with this run's number of agents and no margin."""
        return replace(self.params, n_agents=self.n_agents, barrier_margin=0.0)

    @property
    def computed_tables(self) -> tuple[int, ...]:
        """Tables that must be simulated: Table II needs Table I's h_min for its margins."""
        return (1, 2) if 2 in self.tables else (1,)

    def options(self, policy: str) -> dict[str, Any]:
        return dict(self.policy_options.get(policy, {}))

    def command(self) -> str:
        """A ``cbf-marl table`` command line that reproduces these numbers."""
        from cbf_marl.bench import bench_params

        parts = ["cbf-marl table", f"--trials {self.trials}", f"--seed {self.seed}"]
        plain = tuple(p for p in self.policies if not is_mix(p))
        if plain:
            parts.append("--policies " + ("all" if plain == tuple(POLICIES) else ",".join(plain)))
        parts += [f"--mix {p}" for p in self.policies if is_mix(p)]
        if self.nominal != "lqr":
            parts.append(f"--nominal {self.nominal}")
        parts.append(f"--n-agents {self.n_agents}")
        parts.append("--tables " + ",".join(str(t) for t in self.tables))
        # the CLI scales the arena with n_agents (bench_params): name it only when it differs
        base = bench_params(self.n_agents)
        prm = replace(self.params, n_agents=self.n_agents, barrier_margin=0.0)
        if prm.arena_radius != base.arena_radius:
            parts.append(f"--arena-radius {prm.arena_radius:g}")
        if prm.horizon != base.horizon:
            parts.append(f"--horizon {prm.horizon:g}")
        extra = []
        for f in dataclasses.fields(prm):  # every other ArenaParams field is a --param flag
            if f.name not in ("horizon", "arena_radius", "n_agents", "barrier_margin"):
                value = getattr(prm, f.name)
                if value != getattr(base, f.name):
                    parts.append(f"--param {f.name}={value!r}")
        # options given alike to every row that takes them are --policy-option flags
        flat: dict[str, Any] = {}
        for o in self.policy_options.values():
            flat.update(o)
        uniform = all(
            self.options(p) == {k: v for k, v in flat.items() if option_accepted(p, k)}
            for p in self.policies
        )
        if flat and uniform:
            parts += [f"--policy-option {k}={v!r}" for k, v in sorted(flat.items())]
        elif flat:
            extra.append("policy options (see tables.json)")
        if self.max_steps is not None:
            extra.append(f"max_steps={self.max_steps}")
        cmd = " ".join(parts)
        return cmd if not extra else f"{cmd}  # plus {', '.join(extra)} via the Python API"


@dataclass
class PolicyStats:
    """Bookkeeping of one (table, policy): how many trials were reused or computed, and time."""

    cached: int = 0
    computed: int = 0
    corrupt: int = 0
    stale: int = 0
    compute_seconds: float = 0.0
    finished_at: float = 0.0


@dataclass
class TablesRun:
    """Everything a table run produced (also written to the output directory).

    Attributes:
        config: the configuration.
        rows: per table, per policy, the row (``TABLE_COLUMNS``).
        margins: per policy, the Table II barrier margin m (0 for Table I).
        records: one dict per (table, policy, trial) in ``TRIAL_CSV_COLUMNS`` order.
        results: per (table, policy), the full per-trial results (``RESULT_FIELDS``).
        stats: per (table, policy), cache and timing bookkeeping.
        wall_seconds: per table, the wall time of its simulation phase.
        n_workers: parallel workers used.
        code_version: the code version the trials' cache keys were made with.
        files: the output files written.
        liveness, safety: per table, per row, the liveness.csv / safety.csv row.
    """

    config: TableConfig
    rows: dict[int, dict[str, dict[str, Any]]]
    margins: dict[str, float]
    records: list[dict[str, Any]]
    results: dict[tuple[int, str], list[dict[str, Any]]]
    stats: dict[tuple[int, str], PolicyStats]
    wall_seconds: dict[int, float]
    n_workers: int
    code_version: str = ""
    files: list[Path] = field(default_factory=list)
    liveness: dict[int, dict[str, dict[str, Any]]] = field(default_factory=dict)
    safety: dict[int, dict[str, dict[str, Any]]] = field(default_factory=dict)


# ----- per-trial work (runs in the workers) ---------------------------------------------------
@dataclass(frozen=True)
class _Task:
    table: int
    policy: str
    trial: int
    options: tuple[tuple[str, Any], ...]
    params: ArenaParams
    starts: np.ndarray
    goals: np.ndarray
    velocities: np.ndarray
    nominal: str
    max_steps: int | None


def result_dict(res: Any, true_r_sq: float | None = None) -> dict[str, Any]:
    """The cached fields of a :class:`cbf_marl.montecarlo.TrialResult`, as plain Python.

    The trajectory (``record=True``) is reduced to per-pair minima of the barrier against
    ``true_r_sq`` = (2 r0)^2 (default: the paper's r0) and final speeds and distances.
    """
    s = res.summary()
    out = {
        "converge_time": None if s["converge_time"] is None else float(s["converge_time"]),
        "h_min": float(s["h_min"]),
        "infeasible": bool(s["infeasible"]),
        "steps": int(s["steps"]),
        "n_infeasible_steps": int(s["n_infeasible_steps"]),
        "n_least_infeasible": int(res.n_least_infeasible),
        "collided": bool(s["collided"]),
        "n_clipped": int(s["n_clipped"]),
        "max_accel_used": float(s["max_accel_used"]),
        "max_wall_slack": float(s["max_wall_slack"]),
        "infeasible_per_agent": [int(x) for x in res.infeasible_per_agent],
        "time_to_goal": [None if t is None else float(t) for t in res.time_to_goal],
        "path_length": [float(x) for x in res.path_length],
    }
    if res.p is None:
        raise ValueError("result_dict needs a recorded trial (run_trial(..., record=True))")
    r_sq = ArenaParams().true_r_sq if true_r_sq is None else true_r_sq
    out.update(trajectory_extras(res.p, res.v, res.scenario.goals, r_sq))
    assert tuple(out) == RESULT_FIELDS
    return out


def _run_batch(batch: list[_Task]) -> tuple[str, list[tuple[int, str, int, dict, float]]]:
    """Run a batch of trials; returns the worker's code version and (table, policy, trial,
    result, compute seconds) per trial."""
    out = []
    for t in batch:
        t0 = time.perf_counter()
        res = run_trial(
            t.policy,
            Scenario(t.starts, t.goals, t.velocities),
            t.params,
            nominal=t.nominal,
            record=True,
            max_steps=t.max_steps,
            **dict(t.options),
        )
        rd = result_dict(res, t.params.true_r_sq)
        out.append((t.table, t.policy, t.trial, rd, time.perf_counter() - t0))
    return LOADED_CODE_VERSION, out


def make_batches(
    tasks: Sequence[Any], costs: Sequence[float], n_workers: int, max_cost: float = _BATCH_STEPS
) -> list[list[Any]]:
    """Group tasks into batches, longest first (LPT), each of estimated cost <= a budget.

    The budget is ``min(max_cost, total / (4 n_workers))`` so every worker gets several batches
    and the tail (the last batch still running while others idle) stays short.
    """
    if len(tasks) != len(costs):
        raise ValueError("tasks and costs must have the same length")
    if not tasks:
        return []
    total = float(sum(costs))
    budget = max(min(max_cost, total / (4.0 * max(1, n_workers))), 1e-12)
    order = sorted(range(len(tasks)), key=lambda i: -costs[i])
    batches: list[list[Any]] = []
    cur: list[Any] = []
    acc = 0.0
    for i in order:
        if cur and acc + costs[i] > budget:
            batches.append(cur)
            cur, acc = [], 0.0
        cur.append(tasks[i])
        acc += costs[i]
    if cur:
        batches.append(cur)
    return batches


# ----- backends -------------------------------------------------------------------------------
def _missing_extra(backend: str, exc: ImportError) -> BackendUnavailableError:
    return BackendUnavailableError(
        f"backend {backend!r} needs the optional 'dist' extra: pip install -e .[dist] "
        f"({exc})"
    )


@contextlib.contextmanager
def backend_context(backend: str, n_jobs: int, address: str | None = None) -> Iterator[None]:
    """joblib's backend for the run: loky (local processes), or Ray / Dask for a cluster.

    ``address``: the cluster to join (Ray: ``ray.init(address=...)``; Dask: the scheduler
    address); None uses ``RAY_ADDRESS`` / ``DASK_SCHEDULER_ADDRESS`` or starts a local one.
    """
    import joblib

    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    if backend == "loky":
        with joblib.parallel_config(backend="loky", n_jobs=n_jobs):
            yield
        return
    if backend == "ray":
        try:
            import ray
            from ray.util.joblib import register_ray
        except ImportError as exc:
            raise _missing_extra(backend, exc) from None
        started = False
        if not ray.is_initialized():
            ray.init(address=address, log_to_driver=False)
            started = True
        register_ray()
        try:
            with joblib.parallel_config(backend="ray", n_jobs=n_jobs):
                yield
        finally:
            if started:
                ray.shutdown()
        return
    try:
        from dask.distributed import Client
    except ImportError as exc:
        raise _missing_extra(backend, exc) from None
    with Client(address) if address else Client() as _client:  # noqa: F841
        with joblib.parallel_config(backend="dask", n_jobs=n_jobs):
            yield


def _parallel_map(fn, batches: list, n_jobs: int) -> Iterator[Any]:
    """Results of ``fn`` over ``batches`` as they complete (any order)."""
    from joblib import Parallel, delayed

    try:
        par = Parallel(n_jobs=n_jobs, return_as="generator_unordered")
    except ValueError:  # a backend without result generators (e.g. Ray): rounds of batches
        par = None
    if par is not None:
        yield from par(delayed(fn)(b) for b in batches)
        return
    par = Parallel(n_jobs=n_jobs)
    rnd = max(1, 4 * _effective_n_jobs(n_jobs))
    for k in range(0, len(batches), rnd):
        yield from par(delayed(fn)(b) for b in batches[k : k + rnd])


def _effective_n_jobs(n_jobs: int) -> int:
    import joblib

    return max(1, int(joblib.effective_n_jobs(n_jobs)))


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
    from cbf_marl.outcomes import assignment_of, pair_split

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
    }


def _warn_bad_entries(table: int, policy: str, st: PolicyStats) -> None:
    if st.corrupt:
        warnings.warn(
            f"{_TABLE_NAMES[table]}, {policy}: {st.corrupt} corrupt cache entries "
            "(unparseable or incomplete) are recomputed",
            RuntimeWarning,
            stacklevel=3,
        )
    if st.stale:
        warnings.warn(
            f"{_TABLE_NAMES[table]}, {policy}: {st.stale} cache entries do not match this run "
            "(policy, options, parameters, margin, scenario, nominal or code changed) and are "
            "recomputed",
            RuntimeWarning,
            stacklevel=3,
        )


def _progress_bars(table: int, policies: Sequence[str], total: int, initial: Mapping[str, int],
                   enabled: bool):
    from tqdm.auto import tqdm

    width = max(len(row_label(p)) for p in policies)
    return {
        p: tqdm(
            total=total,
            initial=initial[p],
            desc=f"{_TABLE_NAMES[table]:<8} {row_label(p):<{width}}",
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
    tasks: list[_Task] = []
    costs: list[float] = []
    for policy in config.policies:
        params = replace(config.run_params, barrier_margin=float(margins[policy]))
        opts = config.options(policy)
        st = stats[policy]
        for k, sc in enumerate(scenarios):
            key = trial_key(policy, opts, params, sc, nominal_fp, config.max_steps, version)
            keys[policy, k] = key
            status, res = cache.load(table, policy, k, key)
            if status == "hit":
                results[policy][k] = res
                st.cached += 1
                continue
            if status == "corrupt":
                st.corrupt += 1
            elif status == "stale":
                st.stale += 1
            tasks.append(
                _Task(table, policy, k, tuple(sorted(opts.items())), params,
                      np.asarray(sc.starts), np.asarray(sc.goals), np.asarray(sc.velocities),
                      config.nominal, config.max_steps)
            )
            hint = cost_hint[policy][k] if cost_hint else _DEFAULT_TRIAL_STEPS
            costs.append(float(max(hint, 1)))
        _warn_bad_entries(table, policy, st)

    batches = make_batches(tasks, costs, n_workers)
    bars = _progress_bars(table, config.policies, n, {p: stats[p].cached for p in stats},
                          progress)
    try:
        for worker_version, out in _parallel_map(_run_batch, batches, n_jobs):
            if worker_version != version:
                raise CodeVersionMismatchError(
                    f"a worker computed with cbf_marl {worker_version}, but the source on disk "
                    f"is {version}: install the same code on every worker, restart a Python "
                    "session that imported cbf_marl before the source changed, or rerun if the "
                    "source changed during the run (finished trials are kept)"
                )
            for tbl, policy, k, res, elapsed in out:
                cache.store(tbl, policy, k, keys[policy, k], res, float(margins[policy]),
                            elapsed)
                results[policy][k] = res
                st = stats[policy]
                st.computed += 1
                st.compute_seconds += elapsed
                st.finished_at = time.perf_counter() - t_start
                bars[policy].update(1)
    finally:
        for bar in bars.values():
            bar.close()
    missing = [(p, k) for p in results for k, r in enumerate(results[p]) if r is None]
    if missing:  # pragma: no cover - a backend that dropped work
        raise RuntimeError(f"{len(missing)} trials of {_TABLE_NAMES[table]} returned no result")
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
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    out_dir = Path(out_dir)
    params = config.run_params
    nominal_fp = nominal_fingerprint(config.nominal)
    from cbf_marl.policies.nominal import make_nominal

    make_nominal(config.nominal, params)  # fail early (missing model, missing rl extra)
    for policy in config.policies:  # fail early on bad policy options
        if config.options(policy) or is_mix(policy):
            make_policy(policy, params, **config.options(policy))
    scenarios = sample_trials(config.trials, config.seed, params, config.n_agents)
    cache = TrialCache(out_dir / "cache")

    all_results: dict[tuple[int, str], list[dict]] = {}
    all_stats: dict[tuple[int, str], PolicyStats] = {}
    wall: dict[int, float] = {}
    margins0 = {p: 0.0 for p in config.policies}
    margins = dict(margins0)
    version = code_version()

    def simulate(table, margins, hint):
        args = (table, config, scenarios, margins, nominal_fp, cache, n_jobs, n_workers, hint,
                progress, version)
        try:
            return _simulate_table(*args)
        except CodeVersionMismatchError:
            if backend != "loky" or _effective_n_jobs(n_jobs) == 1:
                raise
            # loky reuses worker processes across runs: ones started before the source
            # changed still run the old code. Start fresh workers once and resume.
            from joblib.externals.loky import get_reusable_executor

            get_reusable_executor().shutdown(wait=True)
            return _simulate_table(*args)

    with backend_context(backend, n_jobs, address):
        n_workers = _effective_n_jobs(n_jobs)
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
    liveness: dict[int, dict[str, dict[str, Any]]] = {}
    safety: dict[int, dict[str, dict[str, Any]]] = {}
    for t in config.computed_tables:
        m = margins if t == 2 else margins0
        liveness[t], safety[t] = {}, {}
        for p in config.policies:
            recs = []
            for k, r in enumerate(all_results[t, p]):
                rec = {"table": t, "policy": p, "trial": k, "margin": m[p]}
                rec.update({c: r[c] for c in TRIAL_CSV_COLUMNS if c in r})
                rec.update(trial_outcome(r, scenarios[k], p, params))
                recs.append({c: rec[c] for c in TRIAL_CSV_COLUMNS})
            liveness[t][p] = liveness_row(recs, config.n_agents)
            safety[t][p] = safety_row(recs)
            records += recs
    run = TablesRun(config, rows, margins, records, all_results, all_stats, wall, n_workers,
                    version, liveness=liveness, safety=safety)
    if write:
        run.files = write_outputs(run, out_dir)
    return run


# ----- output files ---------------------------------------------------------------------------
def _fmt(x: Any) -> str:
    """CSV cell: empty for None, 0/1 for booleans, floats with 10 significant digits."""
    if x is None:
        return ""
    if isinstance(x, bool):
        return str(int(x))
    if isinstance(x, float):
        return f"{x:.10g}"
    return str(x)


def _csv(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for row in rows:
        w.writerow([_fmt(x) for x in row])
    return buf.getvalue()


def _json_safe(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return None if math.isnan(x) else ("inf" if x > 0 else "-inf")
    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    return x


def _md_cell(ours: Any, paper: Any, col: str) -> str:
    def f(x: Any) -> str:
        if x is None:
            return "–"
        if col.startswith("n_"):
            return str(int(x))
        if col == "h_min":
            return f"{x:.3f}" if abs(x) >= 5e-4 or x == 0 else f"{x:.1e}"
        return f"{x:.2f}"

    return f"{f(ours)} ({f(paper)})" if paper is not None else f(ours)


def tables_markdown(run: TablesRun) -> str:
    """tables.md: our numbers with the paper's in parentheses, display names from the registry."""
    cfg = run.config
    lines = [
        "# Monte Carlo tables (paper Sec. V)",
        "",
        f"Command: `{cfg.command()}`",
        "",
        f"{cfg.trials} trials, seed {cfg.seed}, {cfg.n_agents} agents, nominal `{cfg.nominal}`, "
        f"horizon {cfg.params.horizon:g} s. Each cell: ours (paper). Times are over converged "
        "trials only; h_min is min |xi_ij|^2 - (2 r0)^2 over trials and time.",
    ]
    if cfg.trials != PAPER_TRIALS:
        lines.append(
            f"The paper's counts are out of {PAPER_TRIALS} trials, ours out of {cfg.trials}."
        )
    head = "| Policy | t_min | t_max | t_mean | h_min | # no converge | # infeasible |"
    for t in cfg.computed_tables:
        title = {1: "Table I: no radius margin", 2: "Table II: margin m = |h_min| of Table I"}
        lines += ["", f"## {title[t]}", "", head, "|---" * 7 + "|"]
        paper = PAPER_TABLES[t]
        for p in cfg.policies:
            row = run.rows[t][p]
            cells = [_md_cell(row[c], paper.get(p, {}).get(c), c) for c in TABLE_COLUMNS]
            lines.append(f"| {row_label(p)} | " + " | ".join(cells) + " |")
        if t == 2:
            lines += ["", "Margins m (r^2 = (2 r0)^2 + m): " + ", ".join(
                f"{row_label(p)} {run.margins[p]:.4g}" for p in cfg.policies
            )]
    if run.liveness:
        lines += ["", "## Liveness (liveness.csv)", "", _LIVENESS_MD_NOTE, ""]
        lines += markdown_table(
            ["Table", "Policy", "converged", "gridlock", "moving", "t_mean", "agent t_mean",
             "agent t_max", "agents unreached", "path ratio mean", "path ratio max"],
            [[t, row_label(p), *(_md_num(run.liveness[t][p][c]) for c in LIVENESS_COLUMNS[1:])]
             for t in cfg.computed_tables for p in cfg.policies],
        )
    if run.safety:
        lines += ["", "## Collisions by pair type (safety.csv)", "", _SAFETY_MD_NOTE, ""]
        lines += markdown_table(
            ["Table", "Policy", "h_min", "# h<0", f"# h<{SERIOUS_H_MIN:g}", "h_min coop",
             "# coop h<0", "h_min vs none", "# vs none h<0", f"# vs none h<{SERIOUS_H_MIN:g}",
             "h_min none-none"],
            [[t, row_label(p), *(_md_num(run.safety[t][p][c]) for c in SAFETY_COLUMNS)]
             for t in cfg.computed_tables for p in cfg.policies],
        )
    return "\n".join(lines) + "\n"


_LIVENESS_MD_NOTE = (
    "Outcome of each trial: converged, gridlock (not converged and at the end every agent "
    "slower than 0.05) or moving. t_mean over converged trials; agent t_mean / t_max: time "
    "each agent first reached its goal (agents that did); path ratio: path length / "
    "straight-line distance, agents with a goal >= 1 away."
)
_SAFETY_MD_NOTE = (
    f"Trials with h_min < 0 and < {SERIOUS_H_MIN:g} (\"serious\"); h_min split by pair type: "
    "both agents cooperating (coop), a cooperating agent and a non-cooperating one (policy "
    "none, \"vs none\"), two non-cooperating agents."
)


def _md_num(x: Any) -> str:
    if x is None:
        return "–"
    if isinstance(x, (int, np.integer)) and not isinstance(x, bool):
        return str(int(x))
    return f"{x:.3f}" if abs(x) >= 5e-4 or x == 0 else f"{x:.1e}"


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> list[str]:
    """Lines of a Markdown table (cells formatted by the caller or with ``str``)."""
    out = ["| " + " | ".join(header) + " |", "|---" * len(header) + "|"]
    out += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return out


def tables_json(run: TablesRun) -> dict[str, Any]:
    """tables.json: configuration, parameters, margins, our rows and the paper's."""
    import cbf_marl

    cfg = run.config
    return _json_safe(
        {
            "format": TABLES_JSON_FORMAT,
            "package_version": cbf_marl.__version__,
            "code_version": run.code_version,
            "command": cfg.command(),
            "trials": cfg.trials,
            "seed": cfg.seed,
            "n_agents": cfg.n_agents,
            "nominal": cfg.nominal,
            "policies": list(cfg.policies),
            "tables": list(cfg.computed_tables),
            "policy_options": {p: dict(o) for p, o in cfg.policy_options.items()},
            "max_steps": cfg.max_steps,
            "params": dataclasses.asdict(cfg.run_params),
            "margins": run.margins,
            "results": {str(t): run.rows[t] for t in cfg.computed_tables},
            "paper": {str(t): PAPER_TABLES[t] for t in (1, 2)},
            "display_names": {p: row_label(p) for p in cfg.policies},
            "liveness": {str(t): run.liveness.get(t, {}) for t in cfg.computed_tables},
            "safety": {str(t): run.safety.get(t, {}) for t in cfg.computed_tables},
        }
    )


def write_outputs(run: TablesRun, out_dir: str | Path) -> list[Path]:
    """Write table<t>.csv, trials.csv, liveness.csv, safety.csv, tables.md and tables.json
    atomically (tables.json last)."""
    out_dir = Path(out_dir)
    files = []
    for t in run.config.computed_tables:
        rows = [[p, *(run.rows[t][p][c] for c in TABLE_COLUMNS)] for p in run.config.policies]
        files.append(atomic_write_text(out_dir / f"table{t}.csv", _csv(TABLE_CSV_COLUMNS, rows)))
    trows = [[r[c] for c in TRIAL_CSV_COLUMNS] for r in run.records]
    files.append(atomic_write_text(out_dir / "trials.csv", _csv(TRIAL_CSV_COLUMNS, trows)))
    for name, table, cols in (("liveness", run.liveness, LIVENESS_COLUMNS),
                              ("safety", run.safety, SAFETY_COLUMNS)):
        rows = [[t, p, *(table[t][p][c] for c in cols)]
                for t in run.config.computed_tables for p in run.config.policies]
        files.append(atomic_write_text(out_dir / f"{name}.csv", _csv(("table", "policy", *cols),
                                                                      rows)))
    files.append(atomic_write_text(out_dir / "tables.md", tables_markdown(run)))
    text = json.dumps(tables_json(run), indent=2, sort_keys=False) + "\n"
    files.append(atomic_write_text(out_dir / "tables.json", text))
    return files


# ----- reading a run back ---------------------------------------------------------------------
def load_tables_json(out_dir: str | Path) -> dict[str, Any]:
    """tables.json of a table run (FileNotFoundError / ValueError with a clear message)."""
    path = Path(out_dir) / "tables.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: run `cbf-marl table --out {out_dir}` first")
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except ValueError as exc:
        raise ValueError(f"{path} is not valid JSON: {exc}") from None
    if not isinstance(meta, dict) or meta.get("format") != TABLES_JSON_FORMAT:
        raise ValueError(f"{path} is not a tables.json of this version of cbf_marl")
    return meta


def params_from_json(meta: Mapping[str, Any]) -> ArenaParams:
    """The ArenaParams stored in tables.json (margin 0)."""
    known = {f.name for f in dataclasses.fields(ArenaParams)}
    return ArenaParams(**{k: v for k, v in meta["params"].items() if k in known})


def load_trials_csv(out_dir: str | Path) -> list[dict[str, Any]]:
    """trials.csv as typed dicts (converge_time None when the trial did not converge)."""
    path = Path(out_dir) / "trials.csv"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: run `cbf-marl table --out {out_dir}` first")
    ints = {"table", "trial", "steps", "n_infeasible_steps", "n_least_infeasible", "n_clipped",
            "n_reached"}
    bools = {"infeasible", "collided"}
    out = []
    with path.open(newline="", encoding="utf-8") as f:
        for row in csv.DictReader(f):
            rec: dict[str, Any] = {}
            for k, v in row.items():
                if k in ("policy", "outcome"):
                    rec[k] = v
                elif v == "":
                    rec[k] = None
                elif k in ints:
                    rec[k] = int(v)
                elif k in bools:
                    rec[k] = v == "1"
                else:
                    rec[k] = float(v)
            out.append(rec)
    return out
