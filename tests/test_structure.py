"""No function of the production packages is longer than :data:`MAX_LINES` lines.

A function's length is every line from its ``def`` to its last line, docstring included
(``end_lineno - lineno + 1``), for every function and method, nested ones too.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES: tuple[str, ...] = ("parts_env", "estimators", "baselines", "leaderboard")
#: The longest a function may be.
MAX_LINES = 80


def long_functions(
    root: Path = ROOT, packages: tuple[str, ...] = PACKAGES, limit: int = MAX_LINES
) -> list[tuple[str, int, str, int]]:
    """``(path, line, name, length)`` of every function longer than ``limit`` lines."""
    out = []
    for pkg in packages:
        for path in sorted((root / pkg).rglob("*.py")):
            tree = ast.parse(path.read_text(encoding="utf-8"))
            for node in ast.walk(tree):
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    assert node.end_lineno is not None
                    n = node.end_lineno - node.lineno + 1
                    if n > limit:
                        out.append((str(path.relative_to(root)), node.lineno, node.name, n))
    return out


def test_no_function_over_the_limit() -> None:
    assert long_functions() == []


def test_the_measure_sees_long_functions(tmp_path: Path) -> None:
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    body = "\n".join(f"        x{i} = {i}" for i in range(MAX_LINES - 1))
    (pkg / "m.py").write_text(
        f"def short():\n    pass\n\n\nclass C:\n    def long(self):\n{body}\n", encoding="utf-8"
    )
    assert long_functions(tmp_path, ("pkg",)) == []  # def + 79 lines: exactly the limit
    (pkg / "m.py").write_text(
        f"def outer():\n    def inner():\n{body}\n        y = 0\n", encoding="utf-8"
    )
    assert long_functions(tmp_path, ("pkg",)) == [
        ("pkg/m.py", 1, "outer", MAX_LINES + 2),
        ("pkg/m.py", 2, "inner", MAX_LINES + 1),
    ]
