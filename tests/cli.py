"""Test helper: run the ``somo-data`` CLI in-process and check what a run must look like."""

from __future__ import annotations

import os
from pathlib import Path

from typer.testing import CliRunner

from stages.cli import app


def run(*args):
    """``somo-data ARGS…`` in this process (arguments may be paths or numbers)."""
    return CliRunner().invoke(app, [str(a) for a in args])


def in_project(root: Path, *args):
    """``somo-data ARGS…`` with the working directory in the project ``root``."""
    old = Path.cwd()
    os.chdir(root)
    try:
        return run(*args)
    finally:
        os.chdir(old)


def assert_ok(result) -> str:
    """Exit 0; returns stdout."""
    assert result.exit_code == 0, (result.exit_code, result.output, result.exception)
    return result.stdout


def assert_one_error(result, names: Path | str, *, require_fix: bool = False) -> str:
    """Exit 2, no traceback, stderr is exactly one line ``error: …`` that names ``names``
    (and, with ``require_fix``, carries a ``— fix`` part). Returns that line."""
    assert result.exit_code == 2, (result.exit_code, result.output, result.exception)
    assert result.exception is None or isinstance(result.exception, SystemExit), \
        repr(result.exception)
    assert "Traceback" not in result.output
    lines = result.stderr.splitlines()
    assert len(lines) == 1, repr(result.stderr)
    assert lines[0].startswith("error: "), repr(result.stderr)
    assert str(names) in lines[0], (str(names), lines[0])
    if require_fix:
        assert " — " in lines[0], lines[0]
    return lines[0]
