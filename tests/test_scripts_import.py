"""Every script and benchmark still imports: a moved library name breaks them at once.

Each file's top level runs in process (``runpy`` with a name other than ``__main__``, so no
``main()``); a file whose optional dependency (torch, cvxopt, ...) is not installed is skipped.
"""

from __future__ import annotations

import runpy
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FILES = sorted(
    p for d in ("scripts", "benchmarks") for p in (ROOT / d).glob("*.py") if p.name != "_docs.py"
)
#: optional dependencies a script may need beyond the default install
OPTIONAL = {"torch", "stable_baselines3", "supersuit", "cvxopt", "ray", "dask"}


@pytest.mark.parametrize("path", FILES, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_script_imports(path, monkeypatch):
    monkeypatch.syspath_prepend(str(path.parent))  # scripts import their _docs helper
    monkeypatch.setattr(sys, "argv", [str(path), "--help"])
    try:
        runpy.run_path(str(path), run_name="imported_by_test")
    except ModuleNotFoundError as exc:
        if (exc.name or "").split(".")[0] in OPTIONAL:
            pytest.skip(f"needs {exc.name}")
        raise
