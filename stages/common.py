"""What every stage command shares: error reporting, the project root and params, output."""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import typer

from pipeline.core.errors import SomoError
from pipeline.core.params import load_params, project_root

F = TypeVar("F", bound=Callable[..., Any])


def reports_errors(fn: F) -> F:
    """Turn a :class:`SomoError` into ``error: …`` on stderr and exit code 2."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except SomoError as e:
            typer.echo(f"error: {e.message()}", err=True)
            raise typer.Exit(2) from None

    return wrapper  # type: ignore[return-value]


def context() -> tuple[Path, dict[str, Any]]:
    """(project root, params.yaml contents)."""
    root = project_root()
    return root, load_params(root)


def user_path(value: Path, root: Path) -> Path:
    """A path given on the command line: absolute as is; relative to the project root, or to
    the working directory when only that exists."""
    if value.is_absolute():
        return value
    if (root / value).exists() or not (Path.cwd() / value).exists():
        return root / value
    return Path.cwd() / value




def echo(msg: str) -> None:
    typer.echo(msg)


def warn(msg: str) -> None:
    typer.echo(f"warning: {msg}", err=True)


def stderr_is_tty() -> bool:
    return sys.stderr.isatty()

