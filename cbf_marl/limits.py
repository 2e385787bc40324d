"""Size limits checked before anything is allocated (issue 20 items 7, 9).

* :data:`FLOAT32_SAFE`: the largest magnitude of a finite parameter. Action bounds, positions,
  velocities and accelerations reach the env's float32 spaces and observations; float32 ends at
  3.4e38, so 1e15 keeps a value, its square (1e30) and sums of a thousand squares finite.
* :func:`available_memory` and :func:`check_memory`: a request whose estimated memory is beyond
  what the machine has available is a one-line ValueError naming the parameter, the estimate
  and the largest size that fits, instead of a MemoryError (or swapping) minutes later.
"""

from __future__ import annotations

import math
import os

#: largest |value| of a finite float parameter (ArenaParams fields, the env's max_accel)
FLOAT32_SAFE = 1e15


def available_memory() -> int:
    """Bytes of memory available now (Linux: MemAvailable of /proc/meminfo; else physical)."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):  # pragma: no cover - no sysconf
        return 1 << 62


def human_bytes(n: float) -> str:
    """``1.2 GB``-style size."""
    for unit in ("B", "kB", "MB", "GB", "TB", "PB"):
        if abs(n) < 1000 or unit == "PB":
            return f"{n:.3g} {unit}"
        n /= 1000.0
    return f"{n:.3g} PB"  # pragma: no cover


def check_memory(what: str, need: float, largest_fitting: int | None = None,
                 fraction: float = 0.8) -> None:
    """ValueError when ``need`` bytes exceed ``fraction`` of :func:`available_memory`.

    ``what`` names the parameter and its value (``"n_agents=100000"``, ``"--trials 10**9"``)
    and says what the memory is for; ``largest_fitting``: the largest value that fits."""
    have = available_memory() * fraction
    if need <= have:
        return
    hint = "" if largest_fitting is None else f"; at most about {largest_fitting} fit here"
    raise ValueError(
        f"{what} would need about {human_bytes(need)} of memory, more than the "
        f"{human_bytes(have)} available{hint}"
    )


def largest_fitting(need_of: object, lo: int = 1, hi: int = 1 << 40,
                    fraction: float = 0.8) -> int:
    """The largest integer x in [lo, hi] with need_of(x) within the available memory."""
    have = available_memory() * fraction
    f = need_of  # a callable int -> bytes, monotone
    if not callable(f) or f(lo) > have:
        return 0
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if f(mid) <= have:
            lo = mid
        else:
            hi = mid - 1
    return lo


def check_float32_safe(name: str, value: float) -> None:
    """ValueError naming ``name`` when a finite ``value`` is beyond :data:`FLOAT32_SAFE`."""
    if math.isfinite(value) and abs(value) > FLOAT32_SAFE:
        raise ValueError(
            f"{name} must be at most {FLOAT32_SAFE:g} in size (the env's spaces and "
            f"observations are float32), got {value!r}"
        )
