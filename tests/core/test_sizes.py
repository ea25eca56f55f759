"""The package's sizes: commands parse and call one function, functions stay short, files stay readable."""

from __future__ import annotations

import ast
from pathlib import Path

from dlfd_lightning.core.layers import package_root

PACKAGE = package_root()
COMMAND_RUN_LINES = 40
"""A command's ``run``: it parses its arguments and calls one function of the layers below."""
COMMAND_FUNCTION_LINES = 40
"""Any other function of a command module (its parser's definitions, say)."""
FUNCTION_LINES = 60
"""Any other function or method of the package, from ``def`` to its last line, docstring included."""
FILE_LINES = 400
"""A module of the package."""


def _sources() -> list[Path]:
    return sorted(PACKAGE.rglob("*.py"))


def _is_command(path: Path) -> bool:
    return path.relative_to(PACKAGE).parts[0] == "commands"


def test_every_function_is_short() -> None:
    long = []
    for path in _sources():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                assert node.end_lineno is not None
                lines = node.end_lineno - node.lineno + 1
                limit = COMMAND_FUNCTION_LINES if _is_command(path) else FUNCTION_LINES
                if lines > limit:
                    where = path.relative_to(PACKAGE.parent)
                    long.append(f"{where}:{node.lineno} {node.name}: {lines} lines (at most {limit})")
    assert long == [], "split these into named steps:\n" + "\n".join(long)


def test_every_command_has_a_short_run() -> None:
    commands = [p for p in _sources() if _is_command(p) and p.stem not in ("__init__", "overrides")]
    assert commands, "no command modules found"
    long = []
    for path in commands:
        runs = [n for n in ast.parse(path.read_text()).body if isinstance(n, ast.FunctionDef) and n.name == "run"]
        assert len(runs) == 1, f"{path.relative_to(PACKAGE.parent)}: no run(args)"
        assert runs[0].end_lineno is not None
        lines = runs[0].end_lineno - runs[0].lineno + 1
        if lines > COMMAND_RUN_LINES:
            long.append(f"{path.relative_to(PACKAGE.parent)} run: {lines} lines (at most {COMMAND_RUN_LINES})")
    assert long == [], "a command parses and calls one function of apps/:\n" + "\n".join(long)


def test_every_file_is_short() -> None:
    long = []
    for path in _sources():
        lines = len(path.read_text().splitlines())
        if lines > FILE_LINES:
            long.append(f"{path.relative_to(PACKAGE.parent)}: {lines} lines (at most {FILE_LINES})")
    assert long == [], "put the new helpers in a new module of the same room:\n" + "\n".join(long)
