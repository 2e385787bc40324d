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
An unparseable entry ("corrupt") or one whose key or fields do not match ("stale") is reported
and recomputed, never reused.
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
def _valid_result(r: Any) -> bool:
    if not isinstance(r, dict) or any(f not in r for f in RESULT_FIELDS):
        return False
    ct = r["converge_time"]
    if ct is not None and not (isinstance(ct, (int, float)) and math.isfinite(ct)):
        return False
    if not isinstance(r["h_min"], (int, float)) or isinstance(r["h_min"], bool):
        return False
    if not isinstance(r["infeasible"], bool) or not isinstance(r["collided"], bool):
        return False
    return isinstance(r["steps"], int) and r["steps"] >= 0


def policy_dirname(policy: str) -> str:
    """The cache directory of a table row: a registry key as is, a mix spec portable
    (``"pcca:4,none:1"`` -> ``"pcca-4+none-1"``; registry keys have no ``-`` or ``+``)."""
    return policy.replace(":", "-").replace(",", "+")


class TrialCache:
    """The per-trial entries of one output directory (``DIR/cache``)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    def path(self, table: int, policy: str, trial: int) -> Path:
        return self.root / f"table{table}" / policy_dirname(policy) / f"trial_{trial:05d}.json"

    def load(self, table: int, policy: str, trial: int, key: str) -> tuple[str, dict | None]:
        """Look an entry up: ``("hit", result)``, ``("missing"|"corrupt"|"stale", None)``."""
        path = self.path(table, policy, trial)
        try:
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError:
            return "missing", None
        except OSError:
            return "corrupt", None
        try:
            entry = json.loads(text)
        except ValueError:
            return "corrupt", None
        if isinstance(entry, dict) and entry.get("format") != CACHE_FORMAT:
            return "stale", None  # another layout (e.g. written by an older cbf_marl)
        if not isinstance(entry, dict) or not _valid_result(entry.get("result")):
            return "corrupt", None
        if (
            entry.get("key") != key
            or entry.get("format") != CACHE_FORMAT
            or entry.get("table") != table
            or entry.get("policy") != policy
            or entry.get("trial") != trial
        ):
            return "stale", None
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
