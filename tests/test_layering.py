"""The library never imports the app: `ledpretext` must work (train, eval, audit) without it."""

from __future__ import annotations

import ast
from pathlib import Path

LIBRARY = Path(__file__).resolve().parents[1] / "ledpretext"


def imported_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), str(path))
    names: set[str] = set()
    for node in ast.walk(tree):  # function-level (lazy) imports count too
        if isinstance(node, ast.Import):
            names |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
    return names


def test_no_library_module_imports_the_app() -> None:
    offenders = {
        str(path.relative_to(LIBRARY.parent)): sorted(
            m for m in imported_modules(path) if m == "app" or m.startswith("app.")
        )
        for path in sorted(LIBRARY.rglob("*.py"))
    }
    assert {k: v for k, v in offenders.items() if v} == {}
