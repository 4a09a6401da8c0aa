"""The package's layout: imports run one way, no class grows past 400 lines, and only the
backups' own module asks which backup a world has by its name.

Read from the source (no import), so a cycle is found whatever order a user imports in.
"""

from __future__ import annotations

import ast
from pathlib import Path

import mamps

SRC = Path(mamps.__file__).resolve().parent.parent


def _modules() -> dict[str, Path]:
    found = {}
    for path in sorted((SRC / "mamps").rglob("*.py")):
        parts = path.relative_to(SRC).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        found[name] = path
    return found


def _ancestors(name: str) -> set[str]:
    parts = name.split(".")
    return {".".join(parts[:i]) for i in range(1, len(parts))}


def import_graph() -> dict[str, set[str]]:
    """Module -> the modules its top-level imports run (a package's `__init__` included,
    except the importer's own parents, which Python has always run first)."""
    modules = _modules()
    graph: dict[str, set[str]] = {name: set() for name in modules}
    for name, path in modules.items():
        for node in ast.parse(path.read_text()).body:
            targets: list[str] = []
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                for alias in node.names:
                    sub = f"{node.module}.{alias.name}"
                    targets.append(sub if sub in modules else node.module)
            elif isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            for target in targets:
                if target not in modules:
                    continue
                for module in (*_ancestors(target), target):
                    if module in modules and module not in _ancestors(name) | {name}:
                        graph[name].add(module)
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The import cycles of `graph` (each as the path that closes it)."""
    found: list[list[str]] = []
    state: dict[str, int] = {}
    path: list[str] = []

    def visit(node: str) -> None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                found.append([*path[path.index(nxt) :], nxt])
            elif nxt not in state:
                visit(nxt)
        path.pop()
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node)
    return found


def test_no_import_cycle() -> None:
    graph = import_graph()
    assert "mamps.run_folder" in graph["mamps.maddpg.run"]  # the graph sees the imports
    assert cycles(graph) == []


def test_the_cycle_finder_finds_a_cycle_through_a_package_init() -> None:
    graph = {"a": {"b"}, "b": {"b.c"}, "b.c": {"a"}}
    assert cycles(graph) == [["a", "b", "b.c", "a"]]


def test_no_class_over_400_lines() -> None:
    long = [
        (path.name, node.name, node.end_lineno - node.lineno + 1)
        for path in _modules().values()
        for node in ast.walk(ast.parse(path.read_text()))
        if isinstance(node, ast.ClassDef) and (node.end_lineno or 0) - node.lineno >= 400
    ]
    assert long == []


def test_only_the_backups_module_branches_on_the_backups_name() -> None:
    """No `world.backup_policy == "..."` outside cars/backups.py (the shield, the broad phase
    and the robust tube ask the backup object); checking a name is valid is not branching."""
    branching = [
        f"{path.relative_to(SRC)}:{node.lineno}"
        for path in _modules().values()
        if path.name != "backups.py"
        for node in ast.walk(ast.parse(path.read_text()))
        if isinstance(node, ast.Compare)
        and all(isinstance(op, ast.Eq | ast.NotEq) for op in node.ops)
        and any(
            isinstance(side, ast.Attribute) and side.attr == "backup_policy"
            for side in (node.left, *node.comparators)
        )
    ]
    assert branching == []
