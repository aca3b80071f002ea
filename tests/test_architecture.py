"""The package's floors (docs/architecture.md): imports flow one way, and no module imports itself
back through others. Every `import` in every module counts, also those inside functions."""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "neuv_slam"

# Lowest first; a module may import from its own floor or the ones below it.
FLOORS = [
    {"typed_yaml", "config", "config_schema", "config_checks", "geometry"},
    {"datasets"},
    {"map"},
    {"field"},
    {"render"},
    {"mesh"},
    {"metrics"},
    {"slam"},
    {"runs"},
    {"experiments"},
    {"run", "convert"},
]


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _type_checking_only(tree: ast.AST) -> set[ast.AST]:
    """The nodes under `if TYPE_CHECKING:` (imports for annotations only, never executed)."""
    skip: set[ast.AST] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and getattr(node.test, "id", None) == "TYPE_CHECKING":
            for child in node.body:
                skip |= set(ast.walk(child))
    return skip


def _imports(path: Path) -> set[str]:
    """The neuv_slam modules (and names in them) a file imports at run time; relative imports are
    refused."""
    tree = ast.parse(path.read_text(), filename=str(path))
    skip = _type_checking_only(tree)
    found = set()
    for node in ast.walk(tree):
        if node in skip:
            continue
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            assert not node.level, f"{path}:{node.lineno}: relative import (write it absolute)"
            found.add(node.module)
            found |= {f"{node.module}.{a.name}" for a in node.names}
    return {m for m in found if m.split(".")[0] == "neuv_slam"}


def _graph() -> dict[str, set[str]]:
    files = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph = {}
    for name, path in files.items():
        graph[name] = {m for m in _imports(path) if m in files and m != name}
    return graph


def _floor(module: str) -> int:
    top = module.split(".")[1] if "." in module else ""
    for i, floor in enumerate(FLOORS):
        if top in floor:
            return i
    raise AssertionError(f"{module}: in no floor of FLOORS; add its package to one")


def test_every_package_has_a_floor():
    for module in _graph():
        if module != "neuv_slam":
            _floor(module)


def test_no_upward_import():
    upward = [
        f"{a} (floor {_floor(a)}) imports {b} (floor {_floor(b)})"
        for a, deps in _graph().items()
        if a != "neuv_slam"
        for b in deps
        if b != "neuv_slam" and _floor(b) > _floor(a)
    ]
    assert not upward, "\n".join(upward)


def _packages(module: str) -> list[str]:
    parts = module.split(".")
    return [".".join(parts[:k]) for k in range(2, len(parts))]


def test_no_import_cycle():
    """Module-level cycles, where a package's __init__ importing its own modules does not count
    (they form the package, they do not use it)."""
    graph = _graph()
    edges = {
        a: {b for b in deps if b not in _packages(a) and a not in _packages(b)}
        for a, deps in graph.items()
    }
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(edges[node]):
            if state.get(nxt) == 1:
                cycle = [*stack[stack.index(nxt) :], nxt]
                pytest.fail("import cycle: " + " -> ".join(cycle))
            if nxt not in state:
                visit(nxt)
        stack.pop()
        state[node] = 2

    for node in sorted(edges):
        if node not in state:
            visit(node)


def test_the_walk_sees_imports_inside_functions(tmp_path):
    """The checker itself: a lazy import inside a function is an import too."""
    f = tmp_path / "m.py"
    f.write_text("def g():\n    from neuv_slam.runs.folder import CHECKPOINT\n")
    assert "neuv_slam.runs.folder" in _imports(f)


def test_every_listed_name_imports():
    for module in sorted(_graph()):
        mod = importlib.import_module(module)
        for name in getattr(mod, "__all__", []):
            assert hasattr(mod, name), f"{module}.__all__ lists {name}, which it lacks"


def test_size_limits():
    """No module over 400 lines; no function over 60 lines (docs/architecture.md)."""
    long_modules, long_functions = [], []
    for path in PACKAGE.rglob("*.py"):
        text = path.read_text()
        if text.count("\n") > 400:
            long_modules.append(f"{path.relative_to(PACKAGE)}: {text.count(chr(10))} lines")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                n = node.end_lineno - node.lineno + 1
                if n > 60:
                    long_functions.append(
                        f"{path.relative_to(PACKAGE)}:{node.lineno} {node.name} {n}"
                    )
    assert not long_modules, long_modules
    assert not long_functions, long_functions
