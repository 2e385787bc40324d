"""Sub-commands of the ``cbf-marl`` CLI (:mod:`cbf_marl.cli`), one module each."""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
from collections.abc import Iterator
from typing import Any


class CLIError(Exception):
    """A user error: printed as one line on stderr, exit code 2, no traceback."""


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP received: unwinds like Ctrl-C (joblib ends its workers, finished trials
    are already in the cache); ``signum`` gives the exit status 128 + signum."""

    def __init__(self, signum: int) -> None:
        super().__init__(f"terminated by {signal.Signals(signum).name}")
        self.signum = signum


def _raise_terminated(signum: int, frame: Any) -> None:
    raise Terminated(signum)


@contextlib.contextmanager
def terminate_as_interrupt() -> Iterator[None]:
    """Within: SIGTERM and SIGHUP raise :class:`Terminated` (a KeyboardInterrupt) in the main
    thread, so a killed run shuts down as cleanly as one stopped with Ctrl-C; on the way out
    the local worker processes are ended (:func:`end_local_workers`). A no-op outside the main
    thread."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    sigs = [s for s in (signal.SIGTERM, getattr(signal, "SIGHUP", None)) if s is not None]
    before = {s: signal.signal(s, _raise_terminated) for s in sigs}
    try:
        yield
    except KeyboardInterrupt:
        end_local_workers()
        raise
    finally:
        for s, h in before.items():
            signal.signal(s, h)


def end_local_workers() -> None:
    """Kill loky's reusable worker processes now, if any were started (after an interrupt:
    nothing of theirs is waited for)."""
    reusable_executor = sys.modules.get("joblib.externals.loky.reusable_executor")
    executor = getattr(reusable_executor, "_executor", None)
    if executor is not None:
        with contextlib.suppress(Exception):
            executor.shutdown(wait=False, kill_workers=True)
