"""``params.yaml``: the single place defaults come from.

The project root is the nearest folder, from the working directory up, that holds
``params.yaml``; relative paths in parameters and on the command line are taken from there.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import yaml

from pipeline.core.errors import ParamsError

PARAMS_FILE = "params.yaml"


def project_root(start: Path | None = None) -> Path:
    """Nearest ancestor of ``start`` (default: cwd, or ``$SOMO_ROOT``) holding params.yaml."""
    if start is None and os.environ.get("SOMO_ROOT"):
        return Path(os.environ["SOMO_ROOT"]).resolve()
    d = (start or Path.cwd()).resolve()
    for c in (d, *d.parents):
        if (c / PARAMS_FILE).is_file():
            return c
    raise ParamsError(f"no {PARAMS_FILE} in {d} or any parent folder", path=d,
                      fix="run somo-data inside the project (the folder with params.yaml)")


def load_params(root: Path) -> dict[str, Any]:
    path = root / PARAMS_FILE
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        raise ParamsError(f"not valid YAML ({getattr(e, 'problem', e)})", path=path,
                          line=None if mark is None else mark.line + 1,
                          fix="fix the YAML syntax") from None
    if not isinstance(data, dict):
        raise ParamsError("must be a mapping of keys to values", path=path,
                          fix="write key: value lines")
    return data


def param(params: dict[str, Any], key: str, kind: type, *, root: Path) -> Any:
    """The value at dotted ``key`` (e.g. ``"hands.n_points"``), checked to be of ``kind``."""
    node: Any = params
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            raise ParamsError(f"missing parameter {key!r}", path=root / PARAMS_FILE,
                              fix=f"add {key} to params.yaml or pass it on the command line")
        node = node[part]
    if kind is float and isinstance(node, int) and not isinstance(node, bool):
        node = float(node)
    if kind is Path:
        if not isinstance(node, str):
            raise ParamsError(f"parameter {key!r} must be a path string", path=root / PARAMS_FILE,
                              fix="write a path relative to the project root")
        return root / node
    if not isinstance(node, kind) or (kind is not bool and isinstance(node, bool)):
        raise ParamsError(f"parameter {key!r} = {node!r} must be {kind.__name__}",
                          path=root / PARAMS_FILE, fix=f"give a {kind.__name__}")
    return node


def option_or_param(value: Any, params: dict[str, Any], key: str, kind: type, *,
                    root: Path) -> Any:
    """A CLI option's value, or the params.yaml default at ``key`` when it was not given."""
    return value if value is not None else param(params, key, kind, root=root)


def resolve_path(value: Path | None, params: dict[str, Any], key: str, root: Path) -> Path:
    """A CLI path option (relative to the project root) or the params.yaml default."""
    if value is None:
        return param(params, key, Path, root=root)
    return value if value.is_absolute() else root / value
