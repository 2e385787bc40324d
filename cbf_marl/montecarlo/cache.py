"""Per-trial result cache of the Monte Carlo tables: keys, atomic files, validation.

One small JSON file per (table, policy, trial) under ``DIR/cache/table<t>/<policy>/`` (a mixed
population ``pcca:4,none:1`` is stored under ``pcca-4+none-1``), written
atomically (temporary file in the same directory, then :func:`os.replace`), so a crash leaves
either the previous file or the new one, never half of one.

An entry is reused only when its stored key equals the key of the trial about to run:

    key = sha256(policy, policy options, ArenaParams (barrier margin included),
                 the scenario arrays, the nominal spec (an RL model by its file hash),
                 max_steps, code version)

with code version = ``cbf_marl.__version__`` + a hash of the code (docstrings and comments
stripped) of the modules that affect a trial's result, an explicit list (:data:`RESULT_MODULES`).
An entry that cannot be read (not UTF-8, not JSON, a directory in its place), lacks a field or
holds a value the run's own parameters rule out (:func:`check_result`: converge_time beyond
the horizon, h_min NaN or below -(2 r0)^2, a pair_h_min of the wrong length, ...) is "corrupt":
named with its path in one warning line and recomputed. One whose key or identity does not
match this run is "stale" and recomputed. Neither ever reaches a table.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import hashlib
import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

import cbf_marl
from cbf_marl.montecarlo.report import atomic_write_text
from cbf_marl.montecarlo.trial import RESULT_FIELDS
from cbf_marl.params import ArenaParams
from cbf_marl.policies.rl import resolve_model_path
from cbf_marl.scenarios import Scenario

#: bump when the layout of a cache entry changes (2: per-pair minima and final speeds;
#: 3: h_min_after_start)
CACHE_FORMAT = 4

#: the modules a trial's result depends on (paths relative to the package directory, globs
#: allowed): the trial loop and its reduction to the cached fields, the core (parameters,
#: dynamics, barriers, convergence, scenarios), the QP layer, every policy and nominal, and
#: the RL nominal's features and algorithm registry. Nothing else (the CLI, the env, plotting,
#: training, the table bookkeeping and output files) changes a trial's numbers, so editing it
#: never invalidates the cache. Add a module here when trial results start to depend on it.
RESULT_MODULES: tuple[str, ...] = (
    "__init__.py",  # __version__
    "params.py",
    "dynamics.py",
    "barriers.py",
    "metrics.py",
    "scenarios.py",
    "qp.py",
    "policies/*.py",
    "montecarlo/trial.py",
    "montecarlo/batch.py",
    "montecarlo/outcomes.py",
    "rl/features.py",
    "rl/algos.py",
)

_ROOT = Path(cbf_marl.__file__).resolve().parent


# ----- code version and keys ------------------------------------------------------------------
def result_sources(root: Path | None = None) -> list[Path]:
    """The source files of :data:`RESULT_MODULES` under ``root`` (this package), sorted."""
    root = _ROOT if root is None else Path(root)
    files = {f.resolve() for pattern in RESULT_MODULES for f in root.glob(pattern)}
    return sorted(files)


def _normalized_source(path: Path) -> str:
    """The module's code without docstrings and comments (``ast.unparse``), so that editing
    documentation never changes the code version."""
    tree = ast.parse(path.read_bytes(), filename=str(path))
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (
            isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef))
            and isinstance(body, list)
            and body
            and isinstance(body[0], ast.Expr)
            and isinstance(body[0].value, ast.Constant)
            and isinstance(body[0].value.value, str)
        ):
            node.body = body[1:] or [ast.Pass()]
    return ast.unparse(tree)


def _source_stats() -> tuple[tuple[str, int, int], ...]:
    """(path, mtime, size) of every result source: a cheap fingerprint (no reading)."""
    out = []
    for f in result_sources():
        st = f.stat()
        out.append((str(f), st.st_mtime_ns, st.st_size))
    return tuple(out)


#: the result sources as this process imported them (stat only: nothing is hashed at import)
_IMPORTED_STATS = _source_stats()
_LOADED: list[str] = []
#: code versions by the sha256 of the raw bytes of the sources they were hashed from
_VERSIONS: dict[str, str] = {}


def code_version(root: Path | None = None) -> str:
    """``__version__`` + sha256 (first 16 hex digits) of the code of :func:`result_sources`
    (docstrings and comments stripped), as on disk now (``root``: another copy of the package).

    Memoized by the sources' raw bytes (parsing them is what costs). A long-lived process (a
    notebook, a reused worker) may have loaded older code than what is on disk;
    :func:`loaded_code_version` is the version of the loaded code and
    :mod:`cbf_marl.montecarlo.tables` compares the two.
    """
    root = (_ROOT if root is None else Path(root)).resolve()
    files = result_sources(root)
    raw = hashlib.sha256()  # the files' bytes: cheap; the normalized hash below is not
    for f in files:
        raw.update(str(f).encode() + b"\0" + f.read_bytes() + b"\0")
    stats = raw.hexdigest()
    known = _VERSIONS.get(stats)  # the very same bytes on disk: the same version
    if known is not None:
        return known
    h = hashlib.sha256()
    for f in files:
        h.update(f.relative_to(root).as_posix().encode())
        h.update(b"\0")
        h.update(_normalized_source(f).encode())
        h.update(b"\0")
    version = _VERSIONS[stats] = f"{cbf_marl.__version__}+{h.hexdigest()[:16]}"
    return version


def loaded_code_version() -> str:
    """The code version of the modules this process has loaded, computed on first use.

    When a result source changed on disk since this process imported cbf_marl (its size or
    modification time differ), the loaded code is not what :func:`code_version` hashes: the
    version is then marked ``+stale`` and never equals a fresh one.
    """
    if not _LOADED:
        fresh = code_version()
        _LOADED.append(fresh if _source_stats() == _IMPORTED_STATS else f"{fresh}+stale")
    return _LOADED[0]


def nominal_fingerprint(nominal: str) -> str:
    """The nominal spec as it enters the key: ``"lqr"`` (any non-RL spec as is), or
    ``"rl:sha256=<hash>"`` of the model file (and of its sibling ``train_config.json``).

    A model is identified by its content, so retraining into the same path is never reused.
    Raises FileNotFoundError when an ``rl:...`` model does not exist.
    """
    if not isinstance(nominal, str):
        raise ValueError(f"nominal must be a spec string ('lqr' or 'rl:PATH'), got {nominal!r}")
    if not nominal.startswith("rl:"):
        return nominal
    path = resolve_model_path(nominal[3:])
    h = hashlib.sha256(path.read_bytes())
    config = path.with_name("train_config.json")
    if config.is_file():
        h.update(b"\0")
        h.update(config.read_bytes())
    return "rl:sha256=" + h.hexdigest()


def _array_digest(a: np.ndarray) -> str:
    a = np.ascontiguousarray(a, dtype="<f8")
    return f"{a.shape}:" + hashlib.sha256(a.tobytes()).hexdigest()


@functools.lru_cache(maxsize=256)
def _params_dict(params: ArenaParams) -> dict[str, Any]:
    """``dataclasses.asdict(params)`` (memoized: the tables key 1200 trials with a few params;
    callers only read it)."""
    return dataclasses.asdict(params)


def trial_key(
    policy: str,
    options: Mapping[str, Any],
    params: ArenaParams,
    scenario: Scenario,
    nominal_fp: str,
    max_steps: int | None = None,
    version: str | None = None,
) -> str:
    """The cache key of one trial (hex sha256); see the module docstring."""
    payload = {
        "format": CACHE_FORMAT,
        "policy": policy,
        "options": {k: options[k] for k in sorted(options)},
        "params": _params_dict(params),
        "starts": _array_digest(scenario.starts),
        "goals": _array_digest(scenario.goals),
        "velocities": _array_digest(scenario.velocities),
        **({"obstacles": _array_digest(scenario.obstacles)} if scenario.n_obstacles else {}),
        "nominal": nominal_fp,
        "max_steps": max_steps,
        "code": code_version() if version is None else version,
    }
    blob = json.dumps(payload, sort_keys=True, default=repr).encode()
    return hashlib.sha256(blob).hexdigest()


# ----- the cache ------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class EntryBounds:
    """What the run's own parameters allow in a cached result (:func:`check_result`).

    Attributes:
        n_agents: agents of the trial (the length of every per-agent list).
        n_obstacles: static obstacles of the trial (h_obs_min is None without).
        max_steps: the most control steps a trial can take (the horizon, or ``max_steps``).
        dt: sample time (converge_time = steps dt).
        true_r_sq: (2 r0)^2, so h = |xi|^2 - (2 r0)^2 >= -(2 r0)^2.
        arena_radius: R0; no two centres start farther apart than 2 R0, so h_min <= (2 R0)^2.
    """

    n_agents: int
    n_obstacles: int
    max_steps: int
    dt: float
    true_r_sq: float
    arena_radius: float

    @classmethod
    def of(cls, params: ArenaParams, scenario: Scenario, max_steps: int | None) -> EntryBounds:
        steps = params.max_cycles if max_steps is None else int(max_steps)
        return cls(scenario.n_agents, scenario.n_obstacles, steps, params.dt, params.true_r_sq,
                   params.arena_radius)


def _is_int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _is_num(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _finite(x: Any) -> bool:
    return _is_num(x) and math.isfinite(x)


def check_result(r: Any, bounds: EntryBounds | None = None) -> str | None:
    """Why a cached result cannot be a trial of this run, or None when it can.

    Without ``bounds`` only the schema and the types are checked; with them also the ranges
    and the cross-field identities of :func:`cbf_marl.montecarlo.trial.run_trial` (list
    lengths, converge_time = steps dt within the horizon, collided = h_min < 0, -(2 r0)^2 <=
    h <= (2 R0)^2, h_min = min of pair_h_min, infeasible = n_infeasible_steps > 0, ...).
    """
    if not isinstance(r, dict):
        return "the result is not an object"
    missing = [f for f in RESULT_FIELDS if f not in r]
    if missing:
        return f"missing fields {', '.join(missing)}"
    ct, h, steps = r["converge_time"], r["h_min"], r["steps"]
    if ct is not None and not _finite(ct):
        return f"converge_time {ct!r} is not a finite number or null"
    if not _is_num(h) or math.isnan(h):
        return f"h_min {h!r} is not a number"
    for f in ("infeasible", "collided"):
        if not isinstance(r[f], bool):
            return f"{f} {r[f]!r} is not a boolean"
    for f in ("steps", "n_infeasible_steps", "n_least_infeasible", "n_clipped",
              "n_deadlock_active"):
        if not _is_int(r[f]) or r[f] < 0:
            return f"{f} {r[f]!r} is not a non-negative integer"
    for f in ("max_accel_used", "max_wall_slack"):
        if not _finite(r[f]) or r[f] < 0:
            return f"{f} {r[f]!r} is not a finite number >= 0"
    hs = r["h_min_after_start"]
    if not _is_num(hs) or math.isnan(hs):
        return f"h_min_after_start {hs!r} is not a number"
    if r["h_obs_min"] is not None and not _finite(r["h_obs_min"]):
        return f"h_obs_min {r['h_obs_min']!r} is not a finite number or null"
    lists = ("infeasible_per_agent", "time_to_goal", "path_length", "pair_h_min", "final_speed",
             "final_dist")
    for f in lists:
        if not isinstance(r[f], list):
            return f"{f} is not a list"
    if not all(_is_int(x) and x >= 0 for x in r["infeasible_per_agent"]):
        return "infeasible_per_agent holds a value that is not a non-negative integer"
    if not all(x is None or (_finite(x) and x >= 0) for x in r["time_to_goal"]):
        return "time_to_goal holds a value that is not null or a finite number >= 0"
    for f in ("path_length", "final_speed", "final_dist"):
        if not all(_finite(x) and x >= 0 for x in r[f]):
            return f"{f} holds a value that is not a finite number >= 0"
    if not all(_finite(x) for x in r["pair_h_min"]):
        return "pair_h_min holds a value that is not a finite number"
    if bounds is None:
        return None
    # ----- ranges against the run's own parameters
    n, b = bounds.n_agents, bounds
    for f in lists:
        want = n * (n - 1) // 2 if f == "pair_h_min" else n
        if len(r[f]) != want:
            return f"{f} has {len(r[f])} entries, the trial has {want}"
    if steps > b.max_steps:
        return f"steps {steps} is beyond the horizon ({b.max_steps} steps)"
    horizon = b.max_steps * b.dt
    tol = 1e-9 * (1.0 + horizon)
    if ct is not None and (ct < 0 or ct > horizon + tol or abs(ct - steps * b.dt) > tol):
        return (f"converge_time {ct!r} is not steps * dt = {steps * b.dt:g} within the horizon "
                f"{horizon:g} s")
    if any(t is not None and t > steps * b.dt + tol for t in r["time_to_goal"]):
        return "time_to_goal holds a time after the trial's end"
    if ct is not None and any(t is None for t in r["time_to_goal"]):
        return "converged, but an agent has no time_to_goal"
    lo, hi = -b.true_r_sq, (2.0 * b.arena_radius) ** 2
    if n > 1:
        if not (math.isfinite(h) and lo - 1e-9 <= h <= hi):
            return f"h_min {h!r} is outside [-(2 r0)^2, (2 R0)^2] = [{lo:g}, {hi:g}]"
        if not all(lo - 1e-9 <= x <= hi for x in r["pair_h_min"]):
            return f"pair_h_min holds a value outside [{lo:g}, {hi:g}]"
        if abs(min(r["pair_h_min"]) - h) > 1e-6 * (1.0 + abs(h)):
            return f"h_min {h!r} is not the smallest pair_h_min {min(r['pair_h_min'])!r}"
        if math.isfinite(hs) and hs < h - 1e-6 * (1.0 + abs(h)):
            return f"h_min_after_start {hs!r} is below h_min {h!r}"
    elif h != math.inf:
        return f"h_min {h!r} of a one-agent trial must be inf"
    if r["collided"] != (h < 0.0):
        return f"collided {r['collided']!r} disagrees with h_min {h!r}"
    if r["n_infeasible_steps"] > steps or any(x > steps for x in r["infeasible_per_agent"]):
        return "more infeasible samples than steps"
    if r["infeasible"] != (r["n_infeasible_steps"] > 0):
        return "infeasible disagrees with n_infeasible_steps"
    if (r["h_obs_min"] is None) != (b.n_obstacles == 0):
        return "h_obs_min is null with obstacles, or set without"
    return None


def _valid_result(r: Any) -> bool:
    return check_result(r) is None


def policy_dirname(policy: str) -> str:
    """The cache directory of a table row: a registry key as is, a mix spec portable
    (``"pcca:4,none:1"`` -> ``"pcca-4+none-1"``; registry keys have no ``-`` or ``+``)."""
    return policy.replace(":", "-").replace(",", "+")


class TrialCache:
    """The per-trial entries of one output directory (``DIR/cache``)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        #: why the last load of an entry found it corrupt, by path
        self.reasons: dict[Path, str] = {}

    def path(self, table: int, policy: str, trial: int) -> Path:
        return self.root / f"table{table}" / policy_dirname(policy) / f"trial_{trial:05d}.json"

    def load(
        self, table: int, policy: str, trial: int, key: str, bounds: EntryBounds | None = None
    ) -> tuple[str, dict | None]:
        """Look an entry up: ``("hit", result)``, ``("missing"|"corrupt"|"stale", None)``.

        The reason a "corrupt" entry was refused is in :attr:`reasons` (by path) until the
        next load of that entry; ``bounds``: the ranges of :func:`check_result`.
        """
        path = self.path(table, policy, trial)
        self.reasons.pop(path, None)

        def corrupt(why: str) -> tuple[str, None]:
            self.reasons[path] = why
            return "corrupt", None

        try:
            raw = path.read_bytes()
        except FileNotFoundError:
            return "missing", None
        except IsADirectoryError:
            return corrupt("a directory where the entry file should be")
        except OSError as exc:
            return corrupt(f"unreadable ({exc.strerror or type(exc).__name__})")
        try:
            entry = json.loads(raw.decode("utf-8"))
        except UnicodeDecodeError as exc:
            return corrupt(f"not UTF-8 (byte {exc.object[exc.start]:#04x} at {exc.start})")
        except ValueError as exc:
            return corrupt(f"not JSON ({str(exc).splitlines()[0]})")
        if isinstance(entry, dict) and entry.get("format") != CACHE_FORMAT:
            return "stale", None  # another layout (e.g. written by an older cbf_marl)
        if not isinstance(entry, dict):
            return corrupt("not a JSON object")
        if (
            entry.get("key") != key
            or entry.get("table") != table
            or entry.get("policy") != policy
            or entry.get("trial") != trial
        ):
            # another trial's entry (parameters, code...) or a tampered identity: recomputed
            why = check_result(entry.get("result"))
            return ("stale", None) if why is None else corrupt(why)
        why = check_result(entry.get("result"), bounds)
        if why is not None:
            return corrupt(why)
        return "hit", entry["result"]

    def store(
        self,
        table: int,
        policy: str,
        trial: int,
        key: str,
        result: Mapping[str, Any],
        margin: float,
        elapsed: float,
    ) -> Path:
        """Store one finished trial atomically (no fsync: a torn entry is caught as corrupt)."""
        entry = {
            "format": CACHE_FORMAT,
            "key": key,
            "table": table,
            "policy": policy,
            "trial": trial,
            "margin": margin,
            "elapsed": elapsed,
            "result": dict(result),
        }
        return atomic_write_text(self.path(table, policy, trial), json.dumps(entry), fsync=False)

    def elapsed(self, table: int, policy: str, trial: int) -> float | None:
        """Compute seconds recorded with an entry (None when absent or unreadable)."""
        try:
            return float(json.loads(self.path(table, policy, trial).read_text())["elapsed"])
        except (OSError, ValueError, KeyError, TypeError):
            return None
