"""Report classes over 250 lines and functions over 60 lines (``python -m tools.code_shape``).

Lines are counted from the ``def``/``class`` line to the last line of the body (decorators
and the docstring included), with ``ast``. Exit status 1 when something is over a limit.
"""

from __future__ import annotations

import ast
import sys
from collections.abc import Iterator
from pathlib import Path

MAX_CLASS_LINES = 250
MAX_FUNCTION_LINES = 60
REPO = Path(__file__).resolve().parent.parent


def spans(path: Path) -> Iterator[tuple[str, str, int]]:
    """(kind, qualified name, lines) of every class and function in ``path``."""
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))

    def walk(node: ast.AST, prefix: str) -> Iterator[tuple[str, str, int]]:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef):
                name = f"{prefix}{child.name}"
                kind = "class" if isinstance(child, ast.ClassDef) else "function"
                first = min([child.lineno, *(d.lineno for d in child.decorator_list)])
                yield kind, name, (child.end_lineno or child.lineno) - first + 1
                yield from walk(child, f"{name}.")
            else:
                yield from walk(child, prefix)

    yield from walk(tree, "")


def over_limits(paths: list[Path]) -> list[str]:
    out = []
    for path in paths:
        for kind, name, n in spans(path):
            limit = MAX_CLASS_LINES if kind == "class" else MAX_FUNCTION_LINES
            if n > limit:
                shown = path.relative_to(REPO) if path.is_relative_to(REPO) else path
                out.append(f"{shown}: {kind} {name}: {n} lines (limit {limit})")
    return out


def main(argv: list[str]) -> int:
    roots = [Path(a) for a in argv] or [REPO / "daemon"]
    paths = sorted(p for r in roots for p in (r.rglob("*.py") if r.is_dir() else [r]))
    found = over_limits([p.resolve() for p in paths])
    for line in found:
        print(line)
    print(f"{len(paths)} files, {len(found)} over the limits "
          f"(class {MAX_CLASS_LINES}, function {MAX_FUNCTION_LINES} lines)")
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
