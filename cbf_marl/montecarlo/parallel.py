"""The one door to parallel execution: joblib over loky (local processes), Ray or Dask.

Everything that fans trials out (the tables, the falsifier, the studies, the nominal
comparison, the scripts) goes through :func:`backend_context` and :func:`parallel_map` /
:func:`parallel_ordered`; results never depend on the number of workers or the backend.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any

import joblib
from joblib import Parallel, delayed
from joblib.externals.loky import get_reusable_executor

#: joblib backends accepted by ``run_tables``; ray and dask come from the ``dist`` extra
BACKENDS: tuple[str, ...] = ("loky", "ray", "dask")


#: upper bound on the estimated steps shipped in one batch (keeps the straggler tail short)
BATCH_STEPS = 1200


class BackendUnavailableError(RuntimeError):
    """A parallel backend whose optional packages are not installed."""


def make_batches(
    tasks: Sequence[Any], costs: Sequence[float], n_workers: int, max_cost: float = BATCH_STEPS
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
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    if backend == "loky":
        with joblib.parallel_config(backend="loky", n_jobs=n_jobs):
            yield
        return
    if backend == "ray":
        try:  # the optional 'dist' extra
            import ray  # the optional 'dist' extra
            from ray.util.joblib import register_ray  # the optional 'dist' extra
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
    try:  # the optional 'dist' extra
        from dask.distributed import Client
    except ImportError as exc:
        raise _missing_extra(backend, exc) from None
    with Client(address) if address else Client() as _client:  # noqa: F841
        with joblib.parallel_config(backend="dask", n_jobs=n_jobs):
            yield


def parallel_map(fn: Callable[[Any], Any], items: Sequence[Any], n_jobs: int) -> Iterator[Any]:
    """Results of ``fn`` over ``items`` as they complete (any order), on the current backend."""
    try:
        par = Parallel(n_jobs=n_jobs, return_as="generator_unordered")
    except ValueError:  # a backend without result generators (e.g. Ray): rounds of batches
        par = None
    if par is not None:
        yield from par(delayed(fn)(b) for b in items)
        return
    par = Parallel(n_jobs=n_jobs)
    rnd = max(1, 4 * effective_n_jobs(n_jobs))
    for k in range(0, len(items), rnd):
        yield from par(delayed(fn)(b) for b in items[k : k + rnd])


def parallel_ordered(
    fn: Callable[..., Any], args: Iterable[tuple[Any, ...]], n_jobs: int, batch_size: Any = "auto"
) -> list[Any]:
    """``[fn(*a) for a in args]``, computed by ``n_jobs`` joblib workers, in order."""
    return list(Parallel(n_jobs=n_jobs, batch_size=batch_size)(delayed(fn)(*a) for a in args))


def effective_n_jobs(n_jobs: int) -> int:
    """Workers that ``n_jobs`` means on the current backend (-1: all cores / cluster CPUs)."""
    return max(1, int(joblib.effective_n_jobs(n_jobs)))


def restart_local_workers() -> None:
    """Shut loky's reusable workers down: the next run starts fresh ones (current code)."""
    get_reusable_executor().shutdown(wait=True)
