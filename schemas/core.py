"""A small schema language for Zarr groups and Parquet files.

A :class:`GroupSpec` lists the arrays (dtype + symbolic shape such as ``("L", "K", 6)``) and the
attributes (JSON type, optional symbolic length) one Zarr group must carry. Validation resolves
each symbol once per group and fails on the first inconsistency with a :class:`SchemaError` that
names the store, the group and the field.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from pipeline.core.errors import SchemaError

Dim = str | int


@dataclass(frozen=True)
class ArraySpec:
    name: str
    dtype: str                 # numpy dtype name, e.g. "float32"
    shape: tuple[Dim, ...]     # ints are fixed sizes, strings are symbols shared in the group
    doc: str = ""


@dataclass(frozen=True)
class AttrSpec:
    name: str
    type: type | tuple[type, ...]   # JSON type(s) of the value: str, int, float, list, dict, bool
    length: str | None = None       # for lists: a symbol that must match the arrays' dims
    doc: str = ""


@dataclass(frozen=True)
class GroupSpec:
    kind: str
    version: int
    arrays: tuple[ArraySpec, ...] = ()
    attrs: tuple[AttrSpec, ...] = ()

    def doc_table(self) -> str:
        """Markdown table of the fields (used by the README and ``--help`` texts)."""
        rows = ["| field | dtype / type | shape | meaning |", "|---|---|---|---|"]
        for a in self.arrays:
            rows.append(f"| `{a.name}` | {a.dtype} | ({', '.join(map(str, a.shape))}) | {a.doc} |")
        for a in self.attrs:
            t = a.type.__name__ if isinstance(a.type, type) else "/".join(x.__name__ for x in a.type)
            rows.append(f"| `{a.name}` (attr) | {t} | {f'({a.length})' if a.length else ''} | "
                        f"{a.doc} |")
        return "\n".join(rows)


def _bind(dims: dict[str, int], sym: Dim, size: int, where: str, path: Path | None) -> None:
    if isinstance(sym, int):
        if sym != size:
            raise SchemaError(f"{where} has size {size}, expected {sym}", path=path,
                              fix="rebuild the artifact with this version of somo-data")
        return
    if sym in dims and dims[sym] != size:
        raise SchemaError(f"{where} has size {size} but {sym} = {dims[sym]} elsewhere", path=path,
                          fix="the artifact is inconsistent: rebuild it")
    dims[sym] = size


def validate_group(arrays: dict[str, Any], attrs: dict[str, Any], spec: GroupSpec, *,
                   path: Path | None = None, group: str = "") -> dict[str, int]:
    """Check arrays (name → object with ``.shape`` and ``.dtype``) and attrs against ``spec``.

    Returns the resolved symbolic dimensions, e.g. ``{"L": 21, "K": 512, "J": 16}``.
    """
    where = f"group {group!r}" if group else "root group"
    if attrs.get("schema") != spec.kind:
        raise SchemaError(f"{where} is a {attrs.get('schema')!r} artifact, expected {spec.kind!r}",
                          path=path, fix="point the command at the right artifact")
    if attrs.get("schema_version") != spec.version:
        raise SchemaError(f"{where} has schema version {attrs.get('schema_version')!r}, this "
                          f"somo-data reads version {spec.version}", path=path,
                          fix="rebuild it (dvc repro) with this version of somo-data")
    dims: dict[str, int] = {}
    for a in spec.arrays:
        if a.name not in arrays:
            raise SchemaError(f"{where} lacks array {a.name!r}", path=path,
                              fix="rebuild the artifact")
        arr = arrays[a.name]
        if np.dtype(arr.dtype) != np.dtype(a.dtype):
            raise SchemaError(f"{where} array {a.name!r} is {arr.dtype}, expected {a.dtype}",
                              path=path, fix="rebuild the artifact")
        if len(arr.shape) != len(a.shape):
            raise SchemaError(f"{where} array {a.name!r} has shape {tuple(arr.shape)}, expected "
                              f"({', '.join(map(str, a.shape))})", path=path,
                              fix="rebuild the artifact")
        for i, (sym, size) in enumerate(zip(a.shape, arr.shape)):
            _bind(dims, sym, int(size), f"{where} array {a.name!r} axis {i}", path)
    for s in spec.attrs:
        if s.name not in attrs:
            raise SchemaError(f"{where} lacks attribute {s.name!r}", path=path,
                              fix="rebuild the artifact")
        v = attrs[s.name]
        types = s.type if isinstance(s.type, tuple) else (s.type,)
        if float in types and isinstance(v, int) and not isinstance(v, bool):
            pass
        elif not isinstance(v, types) or (bool not in types and isinstance(v, bool)):
            raise SchemaError(f"{where} attribute {s.name!r} is {type(v).__name__}, expected "
                              f"{'/'.join(t.__name__ for t in types)}", path=path,
                              fix="rebuild the artifact")
        if s.length is not None:
            _bind(dims, s.length, len(v), f"{where} attribute {s.name!r}", path)
    return dims


def validate_table(table: pa.Table | pa.Schema, schema: pa.Schema, *, path: Path | None = None
                   ) -> None:
    """Check that ``table`` has exactly the fields of ``schema`` with the same types."""
    got = table.schema if isinstance(table, pa.Table) else table
    for f in schema:
        if f.name not in got.names:
            raise SchemaError(f"column {f.name!r} is missing", path=path,
                              fix="rebuild the file with this version of somo-data")
        g = got.field(f.name)
        if not g.type.equals(f.type):
            raise SchemaError(f"column {f.name!r} is {g.type}, expected {f.type}", path=path,
                              fix="rebuild the file with this version of somo-data")
    extra = [n for n in got.names if n not in schema.names]
    if extra:
        raise SchemaError(f"unexpected column(s) {extra}", path=path,
                          fix="rebuild the file with this version of somo-data")
