"""What every stage command shares: error reporting, project root, params, device choice."""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import torch
import typer

from pipeline.core.errors import ParamsError, SomoError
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


def pick_device(name: str) -> torch.device:
    """``auto`` → CUDA when present, else CPU."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ParamsError("device 'cuda' requested but no CUDA device is available",
                          fix="use --device cpu or auto")
    if name not in ("cpu", "cuda"):
        raise ParamsError(f"unknown device {name!r}", fix="use auto, cpu or cuda")
    return torch.device(name)


def package_version(what: str) -> str:
    """``somo-data <installed version> <what>``: who wrote a row (provenance columns)."""
    from importlib import metadata

    try:
        v = metadata.version("somo-data")
    except metadata.PackageNotFoundError:
        v = "unknown"
    return f"somo-data {v} {what}"


def echo(msg: str) -> None:
    typer.echo(msg)


def warn(msg: str) -> None:
    typer.echo(f"warning: {msg}", err=True)


def stderr_is_tty() -> bool:
    return sys.stderr.isatty()


def require_in_stores(hands: list[str] | None, hand_names: list[str], hands_store: Path,
                      objects: list[str] | None = None, object_ids: list[str] | None = None,
                      objects_store: Path | None = None) -> None:
    """Every ``--hand`` / ``--object`` a user chose must be in its store (else SchemaError)."""
    from pipeline.core.errors import SchemaError

    for h in hands or []:
        if h not in hand_names:
            raise SchemaError(f"hand {h!r} is not in the hands store (it has {hand_names})",
                              path=hands_store, fix="add its folder to data/hands/ and run "
                                                    "`somo-data hands build`")
    for o in objects or []:
        if o not in (object_ids or []):
            raise SchemaError(f"object {o!r} is not in the objects store", path=objects_store,
                              fix="add its folder to data/objects/ and run "
                                  "`somo-data objects build`")
