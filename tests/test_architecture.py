"""The package's layering (docs/architecture.md), checked on the source with ``ast``.

Every import counts, function-local ones included: no cycle; nothing under
``cbf_marl/policies`` reaches the env, the shield, RL training or Monte Carlo code; the QP layer
knows no policy; no library module imports the CLI; a function-local import only defers an
optional heavy dependency (directly, or a cbf_marl module that imports one at module level),
with a one-line reason comment.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

import cbf_marl

ROOT = Path(cbf_marl.__file__).resolve().parent

#: third-party packages that may only be imported lazily (optional or slow to import)
HEAVY = (
    "torch", "stable_baselines3", "supersuit", "matplotlib", "ray", "dask", "rich", "tqdm.rich",
    "scipy.spatial",  # 0.3 s to import; only a finite sensing radius needs it (neighbors.py)
    "rvo2",  # the optional orca extra: imported where ORCA runs (policies/orca.py)
    "torchrl", "tensordict", "benchmarl",  # the integrations extra (cbf_marl/integrations)
    "numba",  # the optional fast extra: ~0.5 s to import, only the path nominal's kernels use it
)

#: (importer prefix, forbidden target prefixes)
FORBIDDEN: tuple[tuple[str, tuple[str, ...]], ...] = (
    (
        "cbf_marl.policies",
        (
            "cbf_marl.envs",
            "cbf_marl.shield",
            "cbf_marl.rl.env",
            "cbf_marl.rl.training",
            "cbf_marl.rl.callbacks",
            "cbf_marl.rl.vec_env",
            "cbf_marl.montecarlo",
        ),
    ),
    ("cbf_marl.qp", ("cbf_marl.policies",)),
    ("cbf_marl.qp_batch", ("cbf_marl.policies", "cbf_marl.envs")),
    ("cbf_marl.barriers", ("cbf_marl.policies",)),
    ("cbf_marl.dynamics", ("cbf_marl.policies",)),
    ("cbf_marl.params", ("cbf_marl.policies",)),
    ("cbf_marl.rl.features", ("cbf_marl.policies", "cbf_marl.envs", "cbf_marl.montecarlo")),
    ("cbf_marl.rl.algos", ("cbf_marl.",)),
)


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


MODULES: dict[str, Path] = {_module_name(p): p for p in sorted(ROOT.rglob("*.py"))}


def _is_module(name: str) -> bool:
    return name in MODULES


def _targets(node: ast.Import | ast.ImportFrom, module: str) -> list[str]:
    """The modules an import statement loads (``from pkg import sub`` counts as ``pkg.sub``)."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    base = node.module or ""
    if node.level:
        pkg = module.split(".")
        if not MODULES[module].name == "__init__.py":
            pkg = pkg[:-1]
        pkg = pkg[: len(pkg) - (node.level - 1)]
        base = ".".join([*pkg, base] if base else pkg)
    subs = [f"{base}.{a.name}" for a in node.names if _is_module(f"{base}.{a.name}")]
    if subs and len(subs) == len(node.names):
        return subs
    return [base, *subs]


class _Imports(ast.NodeVisitor):
    """(target, lineno, function-local) of every import in a module."""

    def __init__(self, module: str) -> None:
        self.module = module
        self.depth = 0
        self.found: list[tuple[str, int, bool]] = []

    def _func(self, node: ast.AST) -> None:
        self.depth += 1
        self.generic_visit(node)
        self.depth -= 1

    visit_FunctionDef = visit_AsyncFunctionDef = visit_Lambda = _func

    def _imp(self, node: ast.Import | ast.ImportFrom) -> None:
        for t in _targets(node, self.module):
            self.found.append((t, node.lineno, self.depth > 0))

    visit_Import = visit_ImportFrom = _imp


def _imports(module: str) -> list[tuple[str, int, bool]]:
    v = _Imports(module)
    v.visit(ast.parse(MODULES[module].read_text(encoding="utf-8")))
    return v.found


IMPORTS = {m: _imports(m) for m in MODULES}


def _internal(target: str) -> str | None:
    """The cbf_marl module an import target names (the longest existing prefix)."""
    parts = target.split(".")
    for k in range(len(parts), 0, -1):
        name = ".".join(parts[:k])
        if name in MODULES:
            return name
    return None


def _is_heavy_dep(target: str) -> bool:
    return any(target == h or target.startswith(h + ".") for h in HEAVY)


def _heavy_modules() -> set[str]:
    """cbf_marl modules that import a heavy dependency (or such a module) at module level."""
    heavy = {
        m for m, imps in IMPORTS.items() if any(_is_heavy_dep(t) for t, _, lz in imps if not lz)
    }
    changed = True
    while changed:
        changed = False
        for m, imps in IMPORTS.items():
            if m not in heavy and any(_internal(t) in heavy for t, _, lz in imps if not lz):
                heavy.add(m)
                changed = True
    return heavy


HEAVY_MODULES = _heavy_modules()


def _graph() -> dict[str, set[str]]:
    g: dict[str, set[str]] = {m: set() for m in MODULES}
    for m, imps in IMPORTS.items():
        for t, _, _ in imps:
            dep = _internal(t)
            if dep is not None and dep != m:
                g[m].add(dep)
    return g


def test_the_checker_sees_the_package():
    assert "cbf_marl.montecarlo.trial" in MODULES and "cbf_marl.policies.pcca" in MODULES
    g = _graph()
    assert "cbf_marl.qp" in g["cbf_marl.policies.base"]
    assert "cbf_marl.montecarlo.trial" in g["cbf_marl.montecarlo.runner"]
    assert "cbf_marl.rl.training" in HEAVY_MODULES and "cbf_marl.qp" not in HEAVY_MODULES


def _find_cycle(g: dict[str, set[str]]) -> list[str] | None:
    """One cycle of the directed graph ``g`` (depth-first search), or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for d in sorted(g.get(m, ())):
            if state.get(d) == 1:
                return stack[stack.index(d) :] + [d]
            if d not in state and (c := visit(d)) is not None:
                return c
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(g):
        if m not in state and (c := visit(m)) is not None:
            return c
    return None


def test_the_cycle_finder_finds_cycles():
    assert _find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _find_cycle({"a": {"b", "c"}, "b": {"c"}, "c": set()}) is None


def test_no_import_cycle():
    cycle = _find_cycle(_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


@pytest.mark.parametrize("importer, forbidden", FORBIDDEN)
def test_layering(importer, forbidden):
    bad = []
    for m, imps in IMPORTS.items():
        if m != importer and not m.startswith(importer + "."):
            continue
        for t, line, _ in imps:
            dep = _internal(t)
            if dep and any(dep == f or dep.startswith(f.rstrip(".") + ".") for f in forbidden):
                bad.append(f"{m}:{line} imports {dep}")
    assert not bad, "\n".join(bad)


def test_no_library_module_imports_the_cli():
    bad = [
        f"{m}:{line} imports {t}"
        for m, imps in IMPORTS.items()
        if not (m == "cbf_marl.cli" or m.startswith("cbf_marl.commands"))
        for t, line, _ in imps
        if (_internal(t) or "").startswith(("cbf_marl.cli", "cbf_marl.commands"))
    ]
    assert not bad, "\n".join(bad)


def test_nominal_adapter_needs_no_training_code():
    """policies/rl.py (the RL nominal) may use the interface and the algorithm registry only."""
    deps = {_internal(t) for t, _, _ in IMPORTS["cbf_marl.policies.rl"]} - {None}
    assert deps <= {"cbf_marl.params", "cbf_marl.rl", "cbf_marl.rl.algos", "cbf_marl.rl.features"}


def _comment(line: str) -> str:
    """The comment of a source line without ``noqa`` markers."""
    text = line.partition("#")[2]
    return re.sub(r"noqa(:\s*[A-Z]+[0-9]+(,\s*[A-Z]+[0-9]+)*)?", "", text).strip(" :")


def _has_reason(lines: list[str], line: int) -> bool:
    """A reason comment on the import, on another import of its group or on the line above."""
    k = line - 1
    while k > 0 and lines[k - 1].strip().startswith(("import ", "from ")):
        k -= 1
    group = lines[k : line]
    above = lines[k - 1] if k > 0 else ""
    return any(_comment(x) for x in [*group, above])


def test_function_local_imports_only_defer_heavy_dependencies():
    bad = []
    for m, imps in IMPORTS.items():
        lines = MODULES[m].read_text(encoding="utf-8").splitlines()
        for t, line, local in imps:
            if not local:
                continue
            ok = _is_heavy_dep(t) or _internal(t) in HEAVY_MODULES
            if not ok:
                bad.append(f"{m}:{line} imports {t} in a function (not a heavy dependency)")
            elif not _has_reason(lines, line):
                bad.append(f"{m}:{line} lazy import of {t} without a reason comment")
    assert not bad, "\n".join(bad)


def test_only_the_integrations_import_the_integrations():
    """cbf_marl.integrations (TorchRL, BenchMARL) is a leaf: the core never imports it."""
    bad = [
        f"{m}:{line} imports {t}"
        for m, imps in IMPORTS.items()
        if not m.startswith("cbf_marl.integrations")
        for t, line, _ in imps
        if (_internal(t) or "").startswith("cbf_marl.integrations")
    ]
    assert not bad, "\n".join(bad)
    assert "cbf_marl.integrations.torchrl_env" in HEAVY_MODULES
