"""The one door to parallel execution: joblib over loky (local processes), Ray or Dask.

Everything that fans trials out (the tables, the falsifier, the studies, the nominal
comparison, the scripts) goes through :func:`backend_context` and :func:`parallel_map` /
:func:`parallel_ordered`; results never depend on the number of workers or the backend.
"""

from __future__ import annotations

import contextlib
import functools
import math
import os
import socket
import struct
import threading
import time
from collections.abc import Callable, Hashable, Iterable, Iterator, Sequence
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
    tasks: Sequence[Any],
    costs: Sequence[float],
    n_workers: int,
    max_cost: float = BATCH_STEPS,
    groups: Sequence[Hashable | None] | None = None,
) -> list[list[Any]]:
    """Group tasks into batches, longest first (LPT), each of estimated cost <= a budget.

    The budget is ``min(max_cost, total / (4 n_workers))`` so every worker gets several batches
    and the tail (the last batch still running while others idle) stays short.

    ``groups`` (optional, one key per task, None: no group): tasks of one group are run in lock
    step by the worker (:mod:`cbf_marl.montecarlo.batch`), where a bigger batch is cheaper per
    task, so a group is split only into chunks of estimated cost about ``total / (2 n_workers)``
    (similar costs together: sorted longest first), and never mixed with other tasks.
    """
    if len(tasks) != len(costs):
        raise ValueError("tasks and costs must have the same length")
    if groups is not None and len(groups) != len(tasks):
        raise ValueError("groups and tasks must have the same length")
    if not tasks:
        return []
    total = float(sum(costs))
    if groups is not None and any(g is not None for g in groups):
        by_group: dict[Hashable, list[int]] = {}
        for i, g in enumerate(groups):
            if g is not None:
                by_group.setdefault(g, []).append(i)
        rest = [i for i, g in enumerate(groups) if g is None]
        chunk_budget = max(total / (2.0 * max(1, n_workers)), 1e-12)
        out: list[tuple[float, list[Any]]] = []
        for members in by_group.values():
            members.sort(key=lambda i: -costs[i])
            cost = sum(costs[i] for i in members)
            n_chunks = max(1, min(len(members), math.ceil(cost / chunk_budget - 1e-9)))
            for c in range(n_chunks):
                part = members[c * len(members) // n_chunks : (c + 1) * len(members) // n_chunks]
                out.append((sum(costs[i] for i in part), [tasks[i] for i in part]))
        if rest:
            sub = make_batches(rest, [costs[i] for i in rest], n_workers, max_cost)
            out += [(sum(costs[i] for i in b), [tasks[i] for i in b]) for b in sub]
        out.sort(key=lambda cb: -cb[0])
        return [b for _, b in out]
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


#: seconds to wait for a TCP connection to a cluster address before giving up
CONNECT_TIMEOUT = 3.0
#: default ports: Dask's scheduler, Ray's GCS and its client server (``ray://``)
_DEFAULT_PORTS = {"dask": 8786, "ray": 6379, "ray://": 10001}


def _host_port(backend: str, address: str) -> tuple[str, int] | None:
    """(host, port) of a cluster address, or None for a non-network one (Ray's ``auto``)."""
    text = address.strip()
    scheme, sep, rest = text.partition("://")
    if not sep:
        scheme, rest = "", text
    if backend == "ray" and not scheme and rest in ("auto", "local"):
        return None
    if scheme not in ("", "tcp", "tls", "ray"):
        raise ValueError(
            f"--address {address!r}: unsupported scheme {scheme!r} for backend {backend!r}"
        )
    host, colon, port = rest.rstrip("/").rpartition(":")
    if not colon:
        host, port = rest.rstrip("/"), ""
    default = _DEFAULT_PORTS["ray://" if scheme == "ray" else backend]
    try:
        port_no = int(port) if port else default
    except ValueError:
        raise ValueError(f"--address {address!r}: the port must be a number") from None
    return host.strip("[]") or "127.0.0.1", port_no


#: environment variables the clients read when no address is given
ADDRESS_ENV = {"ray": "RAY_ADDRESS", "dask": "DASK_SCHEDULER_ADDRESS"}

#: HTTP/2 client connection preface and an empty SETTINGS frame (RFC 9113, Sec. 3.4): Ray's
#: GCS and client server speak gRPC, i.e. HTTP/2, and answer with a SETTINGS frame
_H2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + b"\x00\x00\x00\x04\x00\x00\x00\x00\x00"


def _recv_exactly(sock: socket.socket, n: int) -> bytes:
    out = b""
    while len(out) < n:
        chunk = sock.recv(n - len(out))
        if not chunk:
            break
        out += chunk
    return out


def _speaks_dask(sock: socket.socket) -> str | None:
    """None when the peer opens with a Dask comm handshake (a scheduler writes its handshake
    first: 8-byte message length, 8-byte frame count, the frame lengths), else why not."""
    head = _recv_exactly(sock, 16)
    if len(head) < 16:
        return "it closed the connection without a Dask handshake"
    total, n_frames = struct.unpack("<QQ", head)
    if not (1 <= n_frames <= 64 and 8 * (n_frames + 1) <= total <= 1 << 24):
        return f"its first bytes {head[:8]!r} are no Dask handshake"
    return None


def _speaks_grpc(sock: socket.socket) -> str | None:
    """None when the peer answers the HTTP/2 preface with a SETTINGS frame (gRPC), else why."""
    sock.sendall(_H2_PREFACE)
    head = _recv_exactly(sock, 9)
    if len(head) < 9:
        return "it closed the connection without an HTTP/2 (gRPC) answer"
    if head[3] != 0x04 or head[5:9] != b"\0\0\0\0":
        return f"its first bytes {head!r} are no HTTP/2 (gRPC) SETTINGS frame"
    return None


def check_reachable(
    backend: str, address: str, timeout: float = CONNECT_TIMEOUT, source: str = "--address"
) -> None:
    """Fail fast, with one line naming the address (and where it came from: ``--address`` or
    an environment variable), unless a Ray or Dask endpoint answers there.

    Two steps, each within ``timeout`` (so at most 2 ``timeout`` in all): a TCP connection,
    then the protocol: a Dask scheduler opens with its comm handshake, Ray's GCS and client
    server (gRPC) answer the HTTP/2 preface with a SETTINGS frame. Without this, Ray's and
    Dask's clients retry for 30 s or more, or hang at a listener that is something else (an
    HTTP server), and end in a traceback. ``tls://`` addresses get the TCP step only.
    Raises BackendUnavailableError.
    """
    target = _host_port(backend, address)
    if target is None:
        return
    where = f"{address} ({source})" if source != "--address" else address
    try:
        sock = socket.create_connection(target, timeout=timeout)
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise BackendUnavailableError(
            f"backend {backend!r}: cannot connect to the cluster at {where} "
            f"({reason}); start the scheduler there or "
            f"{'omit --address' if source == '--address' else 'unset ' + source} for a local "
            "cluster"
        ) from None
    with sock:
        if address.strip().startswith("tls://"):
            return
        sock.settimeout(timeout)
        try:
            why = _speaks_dask(sock) if backend == "dask" else _speaks_grpc(sock)
        except TimeoutError:
            why = f"it sent no {'Dask handshake' if backend == 'dask' else 'gRPC answer'} " \
                f"within {timeout:g} s"
        except OSError as exc:
            why = f"the connection failed ({exc.strerror or type(exc).__name__})"
    if why is not None:
        what = "a Dask scheduler" if backend == "dask" else "a Ray cluster (GCS or ray:// server)"
        raise BackendUnavailableError(
            f"backend {backend!r}: {where} is not {what}: {why}"
        )


def cluster_address(backend: str, address: str | None) -> tuple[str | None, str]:
    """The address the client will use and where it comes from: ``--address``, else the
    backend's environment variable (:data:`ADDRESS_ENV`), else (None, "") a local cluster."""
    if address:
        return address, "--address"
    env = ADDRESS_ENV.get(backend)
    value = os.environ.get(env, "").strip() if env else ""
    return (value, env) if value and env else (None, "")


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
    address, source = cluster_address(backend, address)
    if address:
        check_reachable(backend, address, source=source)
    if backend == "ray":
        try:  # the optional 'dist' extra
            import ray  # the optional 'dist' extra
            from ray.util.joblib import register_ray  # the optional 'dist' extra
        except ImportError as exc:
            raise _missing_extra(backend, exc) from None
        started = False
        if not ray.is_initialized():
            try:
                ray.init(address=address, log_to_driver=False)
            except ConnectionError as exc:
                raise BackendUnavailableError(
                    f"backend 'ray': cannot connect to the cluster at {address} ({exc})"
                ) from None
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
        from dask.distributed import Client  # the optional 'dist' extra
    except ImportError as exc:
        raise _missing_extra(backend, exc) from None
    try:
        client = Client(address, timeout=f"{CONNECT_TIMEOUT:g}s") if address else Client()
    except OSError as exc:  # TimeoutError / CommClosedError: a listener that is not Dask
        raise BackendUnavailableError(
            f"backend 'dask': cannot connect to a scheduler at {address} ({exc})"
        ) from None
    with client, joblib.parallel_config(backend="dask", n_jobs=n_jobs):
        yield


# ----- worker lifetime: die with the parent, end with a signal ------------------------------------
#: seconds between two checks of a local worker's parent
WATCHDOG_PERIOD = 0.5
_WATCHED: list[int] = []  # the parent pid this worker process watches (at most one)


def _parent_watchdog(parent: int) -> None:
    """Exit this worker process as soon as ``parent`` is no longer its parent (it died: SIGKILL
    cannot be trapped, so the parent cannot end its workers itself)."""
    while True:
        time.sleep(WATCHDOG_PERIOD)
        if os.getppid() != parent:
            os._exit(70)


def watch_parent(parent: int) -> bool:
    """In a local worker (a direct child of ``parent``, the process that fans the work out):
    start, once per process, a daemon thread that ends the worker when the parent dies.
    Returns whether this process watches ``parent``. Workers of a Ray or Dask cluster are no
    children of the caller and are left alone (their cluster owns them)."""
    if _WATCHED:
        return _WATCHED[0] == parent
    if os.getpid() == parent or os.getppid() != parent:
        return False
    _WATCHED.append(parent)
    threading.Thread(target=_parent_watchdog, args=(parent,), name="cbf-marl-parent-watchdog",
                     daemon=True).start()
    return True


def _guarded(fn: Callable[..., Any], parent: int, *args: Any) -> Any:
    watch_parent(parent)
    return fn(*args)


def _in_worker(fn: Callable[..., Any]) -> Callable[..., Any]:
    """``fn`` as a task that first makes its worker die with this process (:func:`watch_parent`)."""
    return functools.partial(_guarded, fn, os.getpid())


def parallel_map(fn: Callable[[Any], Any], items: Sequence[Any], n_jobs: int) -> Iterator[Any]:
    """Results of ``fn`` over ``items`` as they complete (any order), on the current backend."""
    fn = _in_worker(fn)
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
    fn = _in_worker(fn)
    return list(Parallel(n_jobs=n_jobs, batch_size=batch_size)(delayed(fn)(*a) for a in args))


def effective_n_jobs(n_jobs: int) -> int:
    """Workers that ``n_jobs`` means on the current backend (-1: all cores / cluster CPUs)."""
    return max(1, int(joblib.effective_n_jobs(n_jobs)))


def restart_local_workers() -> None:
    """Shut loky's reusable workers down: the next run starts fresh ones (current code)."""
    get_reusable_executor().shutdown(wait=True)
