"""The code's shape stays readable: no module past 500 lines, no function past 80 (#13)."""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src" / "vrmi"
MAX_FILE_LINES = 500
MAX_FUNCTION_LINES = 80


def _sources(*patterns: str) -> list[Path]:
    return sorted(p for pattern in patterns for p in SRC.rglob(pattern))


def test_no_source_file_is_longer_than_500_lines():
    long = {str(p.relative_to(SRC)): n for p in _sources("*.py", "*.js")
            if (n := len(p.read_text().splitlines())) > MAX_FILE_LINES}
    assert not long, f"split these modules: {long}"


def test_no_python_function_is_longer_than_80_lines():
    long = {}
    for p in _sources("*.py"):
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    long[f"{p.relative_to(SRC)}:{node.name}"] = n
    assert not long, f"split these functions: {long}"
