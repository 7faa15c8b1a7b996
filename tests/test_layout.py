"""The package's import graph: no cycles between oodd_logs modules, no private names across subpackages.

Every module under ``oodd_logs/`` (and ``cli/``, ``recorders/``, installed as ``oodd_logs.cli`` and
``oodd_logs.recorders``) is parsed with :mod:`ast`; nothing is imported.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
#: source folder -> the package it installs as
PACKAGES = {"oodd_logs": "oodd_logs", "cli": "oodd_logs.cli", "recorders": "oodd_logs.recorders"}
#: function-level imports that close a cycle and are owned elsewhere: (importer, imported). Each is
#: lazy on purpose and runs only after both modules are loaded; remove an entry once it is untangled.
#: lazy (function-level) imports allowed to close a cycle; none today, and any entry must still exist
LAZY_CYCLE_EDGES: set[tuple[str, str]] = set()


def _modules() -> dict[str, Path]:
    mods = {}
    for folder, package in PACKAGES.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            parts = list(path.relative_to(ROOT / folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join([package, *parts])] = path
    return mods


MODULES = _modules()


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING"
    )


def _imports(module: str, path: Path) -> list[tuple[ast.Import | ast.ImportFrom, bool]]:
    """Every import statement of a module that runs (not under ``TYPE_CHECKING``), with whether it
    sits inside a function."""
    found: list[tuple[ast.Import | ast.ImportFrom, bool]] = []

    def walk(body: list[ast.stmt], in_function: bool) -> None:
        for node in body:
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                found.append((node, in_function))
            elif isinstance(node, ast.If) and _is_type_checking(node):
                walk(node.orelse, in_function)
            elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                walk(node.body, True)
            else:
                for name in ("body", "orelse", "finalbody", "handlers"):
                    walk(getattr(node, name, None) or [], in_function)

    walk(ast.parse(path.read_text(), str(path)).body, False)
    return found


def _base(module: str, path: Path, node: ast.ImportFrom) -> str:
    if not node.level:
        return node.module or ""
    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    package = package[: len(package) - (node.level - 1)]
    return ".".join(package + ([node.module] if node.module else []))


def _targets(module: str, path: Path, node: ast.Import | ast.ImportFrom) -> list[tuple[str, str | None]]:
    """(imported project module, imported name or None) for one statement."""
    if isinstance(node, ast.Import):
        return [(a.name, None) for a in node.names if a.name in MODULES]
    base = _base(module, path, node)
    out = []
    for a in node.names:
        sub = f"{base}.{a.name}"
        if sub in MODULES:
            out.append((sub, None))
        elif base in MODULES:
            out.append((base, a.name))
    return out


def _graph(function_level: bool) -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {m: set() for m in MODULES}
    for module, path in MODULES.items():
        for node, in_function in _imports(module, path):
            if in_function and not function_level:
                continue
            for target, _name in _targets(module, path, node):
                if target != module and not (in_function and (module, target) in LAZY_CYCLE_EDGES):
                    graph[module].add(target)
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def _subpackage(module: str) -> str:
    return ".".join(module.split(".")[:2])


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def test_the_modules_are_found():
    assert {"oodd_logs.scan.job", "oodd_logs.cli.main", "oodd_logs.recorders.recorder"} <= set(MODULES)


def test_module_level_imports_have_no_cycle():
    assert _cycles(_graph(function_level=False)) == []


def test_function_level_imports_add_no_cycle():
    assert _cycles(_graph(function_level=True)) == []


def test_the_lazy_cycle_edges_still_exist():
    """An entry of the allow-list whose import is gone must be removed, so the list cannot grow stale."""
    edges = {
        (module, target)
        for module, path in MODULES.items()
        for node, in_function in _imports(module, path)
        if in_function
        for target, _ in _targets(module, path, node)
    }
    assert LAZY_CYCLE_EDGES <= edges


def test_no_private_name_is_imported_across_subpackages():
    crossing = []
    for module, path in MODULES.items():
        for node, _ in _imports(module, path):
            for target, name in _targets(module, path, node):
                if _subpackage(target) == _subpackage(module):
                    continue
                if any(_private(p) for p in target.split(".")) or (name is not None and _private(name)):
                    crossing.append(f"{module}: {target}{'' if name is None else ' ' + name}")
    assert crossing == []


def test_the_cycle_finder_reports_a_cycle():
    """The graph code itself: a two-module cycle is reported, an acyclic chain is not."""
    assert _cycles({"a": {"b"}, "b": {"a"}, "c": set()}) == [["a", "b"]]
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": set()}) == []
