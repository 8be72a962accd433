"""Fail when a function is longer than the limit (`make lint`): long functions hide what they do.

    python scripts/function_lengths.py [--max 60] [--except MODULE.py ...] PATH...

A function's length is its lines from `def` to its last statement, docstring and comments included.
The one module that may hold longer functions is the hand-optimised kernel module (shared/kernels.py).
"""

from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path


def long_functions(path: Path, limit: int) -> list[tuple[int, str, int]]:
    """(line, name, length) of every function in `path` longer than `limit` lines."""
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            start = min([node.lineno, *(d.lineno for d in node.decorator_list)])
            length = (node.end_lineno or node.lineno) - start + 1
            if length > limit:
                found.append((node.lineno, node.name, length))
    return sorted(found)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("paths", nargs="+", type=Path)
    parser.add_argument("--max", type=int, default=60, help="longest function allowed, lines")
    parser.add_argument("--except", dest="exempt", nargs="*", default=[], help="files exempt from the limit")
    args = parser.parse_args(argv)
    exempt = {Path(p).resolve() for p in args.exempt}
    bad = 0
    for root in args.paths:
        for path in sorted(root.rglob("*.py") if root.is_dir() else [root]):
            if path.resolve() in exempt or ".venv" in path.parts:
                continue
            for line, name, length in long_functions(path, args.max):
                print(f"{path}:{line}: {name} is {length} lines long (at most {args.max})")
                bad += 1
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
