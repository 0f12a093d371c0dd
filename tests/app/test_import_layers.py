"""The app's packages import each other in one direction only, and the core never imports the app.

Every module under ``app/`` is parsed (``ast``); every import, at module level or inside a function, is an
edge between the packages it joins. Lazy imports count: they are how a cycle hides.
"""

from __future__ import annotations

import ast
import itertools
from collections.abc import Iterable
from pathlib import Path

from tests._paths import ROOT

PACKAGES = (
    "app.studio",
    "app.viewer",
    "app.commands",
    "app.daemon",
    "app.body_model",
    "app.master",
    "app.protocol",
    "app.batch",
    "app.cli",
)

Edges = dict[tuple[str, str], list[str]]


def _package(module: str) -> str | None:
    for p in PACKAGES:
        if module == p or module.startswith(p + "."):
            return p
    return None


def _module_name(path: Path) -> tuple[str, str]:
    """(module, the package its relative imports start from)."""
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
        return ".".join(parts), ".".join(parts)
    return ".".join(parts), ".".join(parts[:-1])


def _imports(path: Path) -> Iterable[tuple[str, int]]:
    _, pkg = _module_name(path)
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, node.lineno
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")[: len(pkg.split(".")) - (node.level - 1)]
                mod = ".".join([*base, *([node.module] if node.module else [])])
            else:
                mod = node.module or ""
            yield mod, node.lineno
            for a in node.names:  # ``from app import viewer`` imports the package app.viewer
                yield f"{mod}.{a.name}", node.lineno


def app_import_graph() -> Edges:
    """(importer package, imported package) -> where (``path:line module``)."""
    edges: Edges = {}
    for path in sorted((ROOT / "app").rglob("*.py")):
        src = _package(_module_name(path)[0])
        if src is None:
            continue
        for mod, line in _imports(path):
            dst = _package(mod)
            if dst is not None and dst != src:
                edges.setdefault((src, dst), []).append(f"{path.relative_to(ROOT)}:{line} {mod}")
    return edges


def find_cycle(edges: Iterable[tuple[str, str]]) -> list[str] | None:
    """One cycle of the directed graph as [a, b, ..., a], or None when it is a DAG."""
    succ: dict[str, list[str]] = {}
    for a, b in edges:
        succ.setdefault(a, []).append(b)
    state: dict[str, int] = {}  # 1 on the stack, 2 done
    stack: list[str] = []

    def visit(n: str) -> list[str] | None:
        state[n] = 1
        stack.append(n)
        for m in sorted(succ.get(n, ())):
            if state.get(m) == 1:
                return [*stack[stack.index(m) :], m]
            if m not in state and (c := visit(m)) is not None:
                return c
        stack.pop()
        state[n] = 2
        return None

    for n in sorted(succ):
        if n not in state and (c := visit(n)) is not None:
            return c
    return None


def _describe(cycle: list[str], edges: Edges) -> str:
    steps = [f"  {a} -> {b}: {', '.join(edges[(a, b)][:3])}" for a, b in itertools.pairwise(cycle)]
    return "import cycle " + " -> ".join(cycle) + "\n" + "\n".join(steps)


def test_the_cycle_finder_finds_cycles() -> None:
    assert find_cycle([("a", "b"), ("b", "c")]) is None
    assert find_cycle([("a", "b"), ("b", "c"), ("c", "a")]) == ["a", "b", "c", "a"]
    assert find_cycle([("x", "a"), ("a", "b"), ("b", "a")]) == ["a", "b", "a"]


def test_the_graph_sees_lazy_and_relative_imports() -> None:
    edges = app_import_graph()
    assert ("app.studio", "app.viewer") in edges, "the studio starts the viewer (a lazy import in create_app)"
    assert ("app.commands", "app.daemon") in edges, "kinemesh daemon runs app.daemon"
    assert ("app.commands", "app.studio") in edges, "kinemesh studio runs app.studio"
    assert ("app.studio", "app.commands") not in edges, "the studio calls the core, never the command line"


def test_app_packages_form_a_dag() -> None:
    edges = app_import_graph()
    cycle = find_cycle(edges)
    assert cycle is None, _describe(cycle, edges)


def test_the_core_never_imports_the_app() -> None:
    found = []
    for path in sorted((ROOT / "kinemesh_core").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
            names = (
                [a.name for a in node.names]
                if isinstance(node, ast.Import)
                else [node.module or ""]
                if isinstance(node, ast.ImportFrom) and node.level == 0
                else []
            )
            found += [
                f"{path.relative_to(ROOT)}:{node.lineno} {n}" for n in names if n == "app" or n.startswith("app.")
            ]
    assert not found, "kinemesh_core imports the app:\n" + "\n".join(found)
