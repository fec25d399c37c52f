"""``params.yaml``: the single place defaults come from.

The project root is the nearest folder, from the working directory up, that holds
``params.yaml``; relative paths in parameters and on the command line are taken from there.
"""

from __future__ import annotations

import os
from dataclasses import MISSING, fields
from pathlib import Path
from typing import Any, TypeVar

import yaml

from pipeline.core.errors import InputError, ParamsError

T = TypeVar("T")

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


def config_from_params(cls: type[T], params: dict[str, Any], key: str, *, root: Path,
                       overrides: dict[str, Any] | None = None,
                       ignore: tuple[str, ...] = ()) -> T:
    """The config dataclass ``cls`` from the mapping at ``key`` (+ ``overrides``), the one way
    params become configs.

    Unknown keys (other than ``ignore``: the section's non-config keys) are a ParamsError; a
    value whose field default is a number, bool or string is converted to that type (a YAML
    ``1`` for a float field becomes ``1.0``), a list for a tuple field becomes a tuple; the
    dataclass's own checks (``__post_init__``, a ``check()`` method) run, and what they raise
    becomes a ParamsError naming params.yaml.
    """
    raw = {k: v for k, v in param(params, key, dict, root=root).items() if k not in ignore}
    raw.update(overrides or {})
    where = root / PARAMS_FILE
    names = {f.name: f for f in fields(cls)}
    unknown = sorted(set(raw) - set(names))
    if unknown:
        raise ParamsError(f"unknown {key} key(s) {unknown}", path=where,
                          fix=f"use the fields of {cls.__name__} ({cls.__module__})")
    try:
        values = {}
        for k, v in raw.items():
            f = names[k]
            default = f.default if f.default is not MISSING else None
            if isinstance(default, (bool, int, float, str)) and not isinstance(v, (list, dict)):
                v = type(default)(v)
            elif isinstance(default, tuple) and isinstance(v, list):
                v = tuple(v)
            values[k] = v
        cfg = cls(**values)
        check = getattr(cfg, "check", None)
        if callable(check):
            check()
    except InputError as e:
        raise ParamsError(f"{key}: {e.what}", path=where, fix=e.fix) from None
    except (TypeError, ValueError) as e:
        raise ParamsError(f"bad {key} value ({e})", path=where,
                          fix=f"give values of the types of {cls.__name__}'s fields") from None
    return cfg


def string_list(params: dict[str, Any], key: str, *, root: Path, allow_null: bool = False
                ) -> list[str] | None:
    """The list of strings at ``key`` (``null`` → None when ``allow_null``)."""
    node = param(params, key.rpartition(".")[0], dict, root=root) if "." in key else params
    leaf = key.rpartition(".")[2]
    if leaf not in node:
        raise ParamsError(f"missing parameter {key!r}", path=root / PARAMS_FILE,
                          fix=f"add {key} to params.yaml")
    v = node[leaf]
    if v is None and allow_null:
        return None
    if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
        raise ParamsError(f"parameter {key!r} = {v!r} must be a list of names",
                          path=root / PARAMS_FILE,
                          fix=f"write {key}: [name, ...]" + (" or null" if allow_null else ""))
    return v


def grasp_files(params: dict[str, Any], key: str, root: Path) -> list[Path]:
    """The grasps files at ``key``: one path, a list of paths, or "" / [] for none."""
    node = param(params, key.rpartition(".")[0], dict, root=root) if "." in key else params
    v = node.get(key.rpartition(".")[2], None)
    if isinstance(v, str):
        return [root / v] if v else []
    if isinstance(v, list) and all(isinstance(x, str) and x for x in v):
        return [root / x for x in v]
    raise ParamsError(f"parameter {key!r} = {v!r} must be a grasps file or a list of them",
                      path=root / PARAMS_FILE, fix=f'write {key}: [path, ...] or ""')
