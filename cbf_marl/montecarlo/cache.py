"""Per-trial result cache of the Monte Carlo tables: keys, atomic files, validation.

One small JSON file per (table, policy, trial) under ``DIR/cache/table<t>/<policy>/`` (a mixed
population ``pcca:4,none:1`` is stored under ``pcca-4+none-1``), written
atomically (temporary file in the same directory, then :func:`os.replace`), so a crash leaves
either the previous file or the new one, never half of one.

An entry is reused only when its stored key equals the key of the trial about to run:

    key = sha256(policy, policy options, ArenaParams (barrier margin included),
                 the scenario arrays, the nominal spec (an RL model by its file hash),
                 max_steps, code version)

with code version = ``cbf_marl.__version__`` + a hash of the source of the modules that affect
results: every ``cbf_marl/policies/*.py`` and the ``cbf_marl/*.py`` modules that the trial code
imports at module level (see :func:`result_sources`). An unparseable entry ("corrupt") or
one whose key or fields do not match ("stale") is reported and recomputed, never reused.
"""

from __future__ import annotations

import ast
import dataclasses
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
CACHE_FORMAT = 3

#: the candidate source files of the code version (relative to the package directory)
RESULT_MODULE_GLOBS: tuple[str, ...] = ("*.py", "policies/*.py", "montecarlo/*.py", "rl/*.py")

#: modules the trial results are computed by: their module-level imports are followed
RESULT_ROOTS: tuple[str, ...] = ("cbf_marl.montecarlo.tables",)

# ----- code version and keys ------------------------------------------------------------------
def _module_level_imports(tree: ast.Module) -> set[str]:
    """Names of the modules imported at module level (not inside functions or classes)."""
    names: set[str] = set()
    stack: list[ast.stmt] = list(tree.body)
    while stack:
        node = stack.pop()
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, (ast.If, ast.Try, ast.With)):
            for block in ("body", "orelse", "finalbody", "handlers"):
                for child in getattr(node, block, []):
                    stack.extend(child.body if isinstance(child, ast.ExceptHandler) else [child])
    return names


def result_sources() -> list[Path]:
    """The source files whose content makes up the code version.

    Every ``cbf_marl/policies/*.py``, plus the ``cbf_marl/*.py`` modules reachable from
    ``RESULT_ROOTS`` through module-level imports (montecarlo, params, barriers, dynamics, qp,
    scenarios, ...). Modules only imported lazily by other commands (training, plotting, the
    CLI) do not change the numbers and so do not invalidate the cache.
    """
    root = Path(cbf_marl.__file__).resolve().parent
    allowed = {f.resolve() for pattern in RESULT_MODULE_GLOBS for f in root.glob(pattern)}

    def path_of(module: str) -> Path | None:
        if module != "cbf_marl" and not module.startswith("cbf_marl."):
            return None
        parts = module.split(".")[1:]
        if not parts:
            cands = [root / "__init__.py"]
        else:
            cands = [root.joinpath(*parts[:-1], parts[-1] + ".py"),
                     root.joinpath(*parts, "__init__.py")]
        for cand in cands:
            if cand.resolve() in allowed:
                return cand.resolve()
        return None

    seen: set[Path] = {f.resolve() for f in root.glob("policies/*.py")}
    todo = [p for m in ("cbf_marl", *RESULT_ROOTS) if (p := path_of(m)) is not None]
    todo += sorted(seen)
    while todo:
        f = todo.pop()
        seen.add(f)
        for name in _module_level_imports(ast.parse(f.read_bytes(), filename=str(f))):
            p = path_of(name)
            if p is not None and p not in seen:
                todo.append(p)
    return sorted(seen)


def code_version() -> str:
    """``__version__`` + sha256 (first 16 hex digits) of :func:`result_sources`, as on disk now.

    Not cached: a long-lived process (a notebook, a reused worker) may have loaded older code
    than what is on disk; :mod:`cbf_marl.montecarlo.tables` compares the two.
    """
    root = Path(cbf_marl.__file__).resolve().parent
    h = hashlib.sha256()
    for f in result_sources():
        h.update(f.relative_to(root).as_posix().encode())
        h.update(b"\0")
        h.update(f.read_bytes())
        h.update(b"\0")
    return f"{cbf_marl.__version__}+{h.hexdigest()[:16]}"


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
        "params": dataclasses.asdict(params),
        "starts": _array_digest(scenario.starts),
        "goals": _array_digest(scenario.goals),
        "velocities": _array_digest(scenario.velocities),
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
