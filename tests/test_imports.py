"""The packages import downwards only: parts_env <- estimators <- baselines <- leaderboard.

The graph is built from every import statement of every production module, including the
imports inside functions (a deferred import is still a dependency), so a cycle cannot hide
behind a function-level import.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: The layers, lowest first: a module may import its own package and the ones before it.
LAYERS: tuple[str, ...] = ("parts_env", "estimators", "baselines", "leaderboard")


def _modules() -> dict[str, Path]:
    out: dict[str, Path] = {}
    for pkg in LAYERS:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            out[name] = path
    return out


def _targets(
    module: str, path: Path, node: ast.Import | ast.ImportFrom, mods: set[str]
) -> set[str]:
    names: list[str] = []
    if isinstance(node, ast.Import):
        names = [a.name for a in node.names]
    else:
        base = node.module or ""
        if node.level:
            package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
            package = package[: len(package) - node.level + 1]
            base = ".".join([*package, base] if base else package)
        names = [f"{base}.{a.name}" if f"{base}.{a.name}" in mods else base for a in node.names]
    found = set()
    for name in names:
        while name and name not in mods:
            name = name.rpartition(".")[0]
        if name and name != module:
            found.add(name)
    return found


def import_graph() -> dict[str, set[str]]:
    """Module -> the production modules it imports (anywhere in its body)."""
    mods = _modules()
    graph: dict[str, set[str]] = {}
    for name, path in mods.items():
        deps: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                deps |= _targets(name, path, node, set(mods))
        graph[name] = deps
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycle_between_modules() -> None:
    cycles = _cycles(import_graph())
    assert not cycles, f"import cycles between modules: {cycles}"


def test_packages_import_downwards_only() -> None:
    rank = {pkg: i for i, pkg in enumerate(LAYERS)}
    upward = sorted(
        (src, dst)
        for src, deps in import_graph().items()
        for dst in deps
        if rank[dst.split(".")[0]] > rank[src.split(".")[0]]
    )
    assert not upward, f"imports from a lower layer into a higher one ({LAYERS}): {upward}"


def test_the_graph_sees_function_level_imports() -> None:
    # a check of the checker: leaderboard.cli imports the RL trainer inside a function
    graph = import_graph()
    assert "parts_env.task" in graph["parts_env.env"]
    assert any(d.startswith("baselines") for d in graph["leaderboard.cli"])
