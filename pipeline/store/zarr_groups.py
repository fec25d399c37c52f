"""Schema-checked Zarr v3 stores of named groups (the hands store, the objects store, …).

One writer: every group is validated against its :class:`~schemas.core.GroupSpec` before the
store is published by an atomic rename, and re-read and validated once written. Readers validate
on open. Small arrays are one chunk each; large ones chunk along their first axis (~2 MB).
"""

from __future__ import annotations

import asyncio
import sys
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import zarr
from zarr.codecs import BytesCodec
from zarr.codecs.bytes import Endian
from zarr.core.buffer import default_buffer_prototype

from pipeline.core.atomic import atomic_path
from pipeline.core.errors import SchemaError
from schemas.core import GroupSpec, validate_group, validate_table

_CHUNK_BYTES = 2 << 20


@dataclass(frozen=True)
class StoredGroup:
    """One group read back: ``arrays`` (numpy), ``attrs``, resolved symbolic ``dims``."""

    name: str
    arrays: dict[str, np.ndarray]
    attrs: dict[str, Any]
    dims: dict[str, int]


def _chunks(a: np.ndarray) -> tuple[int, ...]:
    if a.ndim == 0 or a.nbytes <= _CHUNK_BYTES:
        return a.shape or (1,)
    row = max(1, a.nbytes // max(1, a.shape[0]))
    return (max(1, _CHUNK_BYTES // row),) + a.shape[1:]


def write_store(store: Path, root_spec: GroupSpec, group_spec: GroupSpec, root_key: str,
                groups: Iterable[tuple[str, dict[str, np.ndarray], dict[str, Any]]]) -> list[str]:
    """Write groups ``(name, arrays, attrs)`` into a new store at ``store`` (atomic).

    The root's ``root_key`` attribute lists the group names. Returns them.
    """
    names: list[str] = []
    with atomic_path(store) as tmp:
        root = zarr.open_group(str(tmp), mode="w")
        for name, arrays, attrs in groups:
            if name in names:
                raise SchemaError(f"two entries are named {name!r}", path=store,
                                  fix="rename one of the input folders")
            attrs = {"schema": group_spec.kind, "schema_version": group_spec.version, **attrs}
            validate_group(arrays, attrs, group_spec, path=store, group=name)
            g = root.create_group(name)
            for k, v in arrays.items():
                g.create_array(k, data=v, chunks=_chunks(v))
            g.attrs.update(attrs)
            names.append(name)
        root.attrs.update({"schema": root_spec.kind, "schema_version": root_spec.version,
                           root_key: names})
        open_store(tmp, root_spec, group_spec, root_key, check_groups=True)
    return names


def open_zarr_group(path: Path, *, what: str, fix: str) -> zarr.Group:
    """Open the Zarr group at ``path`` read-only, or raise :class:`SchemaError` naming it."""
    path = Path(path)
    if not path.exists():
        raise SchemaError(f"{what} does not exist", path=path, fix=fix)
    try:
        return zarr.open_group(str(path), mode="r")
    except Exception as e:  # zarr raises several types for a non-store
        raise SchemaError(f"not a Zarr store ({type(e).__name__})", path=path, fix=fix) from None


def open_store(store: Path, root_spec: GroupSpec, group_spec: GroupSpec, root_key: str, *,
               check_groups: bool = True) -> list[str]:
    """Validate the root (and every group); return the group names."""
    store = Path(store)
    root = open_zarr_group(store, what=f"{root_spec.kind} store",
                           fix="run its stage first (dvc repro)")
    attrs = dict(root.attrs)
    validate_group({}, attrs, root_spec, path=store)
    names = list(attrs[root_key])
    if check_groups:
        for n in names:
            read_group(store, n, group_spec, _root=root)
    return names


def read_group(store: Path, name: str, spec: GroupSpec, *, _root=None,
               load: bool = True) -> StoredGroup:
    """Read and validate group ``name``; ``load=False`` keeps arrays as lazy Zarr arrays."""
    root = _root if _root is not None else zarr.open_group(str(store), mode="r")
    if name not in root:
        raise SchemaError(f"{name!r} is not in the store", path=store,
                          fix="add its input folder and rerun the stage that builds the store")
    g = root[name]
    arrays = {k: g[k] for k in g.array_keys()}
    attrs = dict(g.attrs)
    dims = validate_group(arrays, attrs, spec, path=store, group=name)
    return StoredGroup(name, {k: (a[...] if load else a) for k, a in arrays.items()}, attrs, dims)


def write_manifest(table: pa.Table, schema: pa.Schema, path: Path) -> None:
    """Validate ``table`` against ``schema`` and write it as Parquet (atomic)."""
    validate_table(table, schema, path=path)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)


def raw_chunk_writer(arr: zarr.Array) -> Callable[[int, np.ndarray], None] | None:
    """A writer of whole chunks along axis 0 straight to the store, for an array whose codec
    chain is only little-endian ``bytes`` (a chunk's stored form is then its C-order bytes):
    ``write(i, block)`` stores chunk ``(i, 0, …)``; ``block`` must have the full chunk shape.
    About 3× faster than ``arr[a:b] = block``, which copies through the codec pipeline
    (measured 27 vs 93 ms for a 64 MB chunk). None when the array is encoded any other way."""
    codecs = arr.metadata.codecs
    if (sys.byteorder != "little" or len(codecs) != 1 or not isinstance(codecs[0], BytesCodec)
            or codecs[0].endian not in (Endian.little, None)):
        return None
    store, prefix = arr.store_path.store, arr.store_path.path
    proto = default_buffer_prototype().buffer
    dtype = np.dtype(arr.dtype).newbyteorder("<")
    chunk_shape = tuple(arr.chunks)
    tail = (0,) * (len(chunk_shape) - 1)

    def write(i: int, block: np.ndarray) -> None:
        if block.shape != chunk_shape:
            raise ValueError(f"block {block.shape} is not a full chunk {chunk_shape}")
        block = np.ascontiguousarray(block, dtype=dtype)
        key = f"{prefix}/{arr.metadata.encode_chunk_key((i, *tail))}"
        asyncio.run(store.set(key, proto.from_array_like(block.view(np.uint8).reshape(-1))))

    return write


def write_single_group(path: Path, spec: GroupSpec, arrays: dict[str, np.ndarray],
                       attrs: dict[str, Any]) -> None:
    """Write one validated group as its own store at ``path`` (atomic); ``schema`` and
    ``schema_version`` attributes are added from ``spec``."""
    attrs = {"schema": spec.kind, "schema_version": spec.version, **attrs}
    validate_group(arrays, attrs, spec, path=path)
    with atomic_path(path) as tmp:
        g = zarr.open_group(str(tmp), mode="w")
        for k, v in arrays.items():
            g.create_array(k, data=v, chunks=_chunks(v) if v.size else (1,) * max(1, v.ndim))
        g.attrs.update(attrs)


def read_single_group(path: Path, spec: GroupSpec, *, what: str, fix: str) -> StoredGroup:
    """Read and validate a one-group store written by :func:`write_single_group`."""
    g = open_zarr_group(path, what=what, fix=fix)
    arrays = {k: g[k] for k in g.array_keys()}
    attrs = dict(g.attrs)
    dims = validate_group(arrays, attrs, spec, path=path)
    return StoredGroup(Path(path).stem, {k: a[...] for k, a in arrays.items()}, attrs, dims)


def require_members(wanted: list[str] | tuple[str, ...] | None, have: list[str], *, kind: str,
                    store: Path, fix: str) -> list[str]:
    """``have`` (a store's group names), after checking that every one of ``wanted`` is among
    them: SchemaError naming the first that is not (``kind``: what a group is, e.g. "hand")."""
    for name in wanted or []:
        if name not in have:
            shown = f" (it has {have})" if len(have) <= 12 else ""
            raise SchemaError(f"{kind} {name!r} is not in the {kind}s store{shown}", path=store,
                              fix=fix)
    return have
