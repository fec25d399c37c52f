"""The grasps store: grasps Parquet files (schema :mod:`schemas.grasps`), their rejects files and
contact-map sidecars — written atomically and validated, read back checked against the hands
store (joint names in order, content hash)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.core.atomic import atomic_path
from pipeline.core.errors import SchemaError
from pipeline.hands.store import open_hands_store, read_hand
from pipeline.store.zarr_groups import open_zarr_group
from schemas.core import validate_group, validate_table
from schemas.grasps import (
    CMAP_STORE,
    GRASPS_META,
    META_KEY,
    REJECT_REASONS,
    REJECTS_META,
    REJECTS_SCHEMA,
    check_hands_meta,
    check_rows,
    file_meta,
    file_schema,
    ids_to_keys,
    validate_columns,
)


def write_grasps(table: pa.Table, path: Path, hands_meta: dict[str, dict], *,
                 extra: dict[str, Any] | None = None) -> None:
    """Validate ``table`` (schema + every row invariant except the id recomputation) and write
    it atomically with the file-level metadata.

    Args:
        table: rows in :data:`GRASPS_SCHEMA`.
        path: the ``.parquet`` file.
        hands_meta: ``{hand: {"joint_names": [...], "content_hash": str, "root_link": str}}``
            for every hand in ``table`` (more are allowed).
        extra: more metadata keys (``contact_maps``, ``sources``).
    """
    path = Path(path)
    check_hands_meta(hands_meta, path)
    meta = {k: v for k, v in GRASPS_META.items() if k != "columns"}
    meta.update({"hands": hands_meta, "contact_maps": None, "sources": []})
    meta.update(extra or {})
    check_rows(table, meta, path=path, recompute_ids=False)
    schema = file_schema(table.column_names)
    table = table.select(schema.names).cast(schema).replace_schema_metadata(
        {META_KEY: json.dumps(meta, sort_keys=True).encode()})
    with atomic_path(path) as tmp:
        # dictionary pages only for the repetitive string columns (measured: 40 % faster to
        # write than dictionary-encoding floats and ids too, and smaller)
        pq.write_table(table, tmp, compression="zstd",
                       use_dictionary=[c for c in _DICT_COLUMNS if c in schema.names])


_DICT_COLUMNS = ["hand", "object", "split", "source", "source_format", "source_robot",
                 "importer_version", "sim_status", "simulator", "protocol_hash"]


def read_grasps(path: Path, hands_store: Path | None = None) -> tuple[pa.Table, dict[str, Any]]:
    """Read a grasps file: schema and metadata checked; with ``hands_store``, refuse a file
    whose hands differ from the store (joint names in order, content hash).

    Returns:
        (table, metadata dict).
    """
    path = Path(path)
    if not path.is_file():
        raise SchemaError("grasps file does not exist", path=path,
                          fix="run `somo-data import` first or correct the path")
    try:
        table = pq.read_table(path)
    except (pa.ArrowInvalid, OSError) as e:
        raise SchemaError(f"not a Parquet file ({str(e).splitlines()[0][:80]})", path=path,
                          fix="point the command at a file written by `somo-data import`") \
            from None
    meta = file_meta(table.schema, path)
    validate_columns(table, path=path)
    if hands_store is not None:
        check_hands_match(meta, hands_store, path)
    return table, meta


def check_hands_match(meta: dict[str, Any], hands_store: Path, path: Path) -> None:
    """SchemaError unless every hand of the file has the store's joint names and content hash."""
    names = open_hands_store(hands_store)
    for h, m in meta["hands"].items():
        if h not in names:
            raise SchemaError(f"hand {h!r} is not in the hands store {hands_store}", path=path,
                              fix="add the hand folder the data was imported with to the "
                                  "hands folder and rebuild the store (somo-data hands build)")
        stored = read_hand(hands_store, h).attrs
        mine, theirs = list(m["joint_names"]), list(stored["joint_names"])
        if mine != theirs:
            diff = [f"{i}: {a!r} vs {b!r}" for i, (a, b) in enumerate(zip(mine, theirs))
                    if a != b]
            if len(mine) != len(theirs):
                diff.append(f"{len(mine)} joints in the file vs {len(theirs)} in the store")
            missing = sorted(set(theirs) - set(mine))
            extra = sorted(set(mine) - set(theirs))
            if missing or extra:
                diff.append(f"only in the store {missing}, only in the file {extra}")
            raise SchemaError(f"hand {h!r}: the file's joint names differ from the hands "
                              f"store's (file vs store: {'; '.join(diff[:6])})", path=path,
                              fix="re-import the source against this hands store, or use the "
                                  "store built from the URDF the data was imported with")
        if m["content_hash"] != stored["content_hash"]:
            raise SchemaError(f"hand {h!r}: content hash {m['content_hash'][:12]}… in the file "
                              f"differs from {stored['content_hash'][:12]}… in the hands store "
                              "(the hand folder changed since the import)", path=path,
                              fix="re-import the source (somo-data import) or restore the hand "
                                  "folder the data was imported with")


def validate_grasps(path: Path, store: Path) -> dict[str, Any]:
    """Re-derive everything about a grasps file against the hands store: hands match, every
    row invariant (:func:`check_rows`, grasp ids recomputed), and the contact-map sidecar (rows
    in range, keys equal to the rows' grasp ids).

    Returns:
        a summary: ``rows``, ``hands`` {hand: rows}, ``duplicate_ids``, ``contact_maps``.
    """
    path = Path(path)
    table, meta = read_grasps(path, store)
    check_rows(table, meta, path=path, recompute_ids=True)
    ids = table.column("grasp_id").to_numpy(zero_copy_only=False)
    summary: dict[str, Any] = {
        "rows": table.num_rows,
        "hands": {h: int(c) for h, c in zip(*np.unique(
            table.column("hand").to_numpy(zero_copy_only=False), return_counts=True))},
        "duplicate_ids": int(len(ids) - len(np.unique(ids))),
        "contact_maps": 0,
    }
    if meta.get("contact_maps"):
        cm = path.parent / meta["contact_maps"]
        arrays, attrs = open_cmap_store(cm)
        rows = arrays["row"][...]
        if len(rows) and (rows.min() < 0 or rows.max() >= table.num_rows):
            raise SchemaError(f"contact-map rows point outside the {table.num_rows} grasps",
                              path=cm, fix="re-import the source with `somo-data import`")
        if not np.array_equal(arrays["grasp_key"][...], ids_to_keys(ids[rows])):
            raise SchemaError("contact-map grasp keys do not match the grasps' ids", path=cm,
                              fix="re-import the source with `somo-data import`")
        summary["contact_maps"] = int(len(rows))
    return summary


def open_cmap_store(path: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """(arrays (zarr arrays, not loaded), attrs) of a contact-map sidecar, validated."""
    path = Path(path)
    g = open_zarr_group(path, what="contact-map store",
                        fix="re-import the source with `somo-data import`")
    arrays = {k: g[k] for k in g.array_keys()}
    attrs = dict(g.attrs)
    validate_group(arrays, attrs, CMAP_STORE, path=path)
    return arrays, attrs


def write_rejects(table: pa.Table, path: Path) -> None:
    """Validate and atomically write a rejects table (:data:`REJECTS_SCHEMA`)."""
    validate_table(table, REJECTS_SCHEMA, path=path)
    reasons = table.column("reason").to_numpy(zero_copy_only=False)
    bad = sorted(set(reasons.tolist()) - set(REJECT_REASONS))
    if bad:
        raise SchemaError(f"unknown reject reason(s) {bad}", path=path,
                          fix=f"use one of {list(REJECT_REASONS)}")
    table = table.cast(REJECTS_SCHEMA).replace_schema_metadata(
        {META_KEY: json.dumps(REJECTS_META, sort_keys=True).encode()})
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd")


def read_rejects(path: Path) -> pa.Table:
    """Read and validate a rejects file."""
    path = Path(path)
    try:
        table = pq.read_table(path)
    except (pa.ArrowInvalid, OSError) as e:
        raise SchemaError(f"not a Parquet file ({str(e).splitlines()[0][:80]})", path=path,
                          fix="run `somo-data import` again") from None
    raw = (table.schema.metadata or {}).get(META_KEY)
    if raw is None or json.loads(raw).get("schema") != REJECTS_META["schema"]:
        raise SchemaError("not a somo-data rejects file", path=path,
                          fix="point the command at a file written by `somo-data import`")
    validate_table(table, REJECTS_SCHEMA, path=path)
    return table


def read_grasp_union(paths: list[Path], hands_store: Path | None = None
                     ) -> tuple[pa.Table, dict[str, Any]]:
    """Several grasps files as one table: their rows in file order, a grasp (``grasp_id``) met
    again in a later file dropped; the columns every file has; ``hands`` metadata united
    (SchemaError when two files disagree on a hand). Returns (table, metadata with
    ``sources``: per file its path, rows and rows kept)."""
    if not paths:
        raise SchemaError("no grasps file to read", fix="name at least one file")
    tables, hands, sources = [], {}, []
    seen: set[str] = set()
    for p in paths:
        t, meta = read_grasps(p, hands_store)
        for h, m in meta["hands"].items():
            if hands.setdefault(h, m) != m:
                raise SchemaError(f"hand {h!r} differs between the grasps files", path=p,
                                  fix="filter every file against the same hands store")
        ids = t.column("grasp_id").to_pylist()
        keep = [i not in seen for i in ids]
        seen.update(ids)
        tables.append(t.filter(pa.array(keep)))
        sources.append({"file": str(p), "rows": t.num_rows, "kept": int(sum(keep))})
    common = [c for c in tables[0].column_names if all(c in t.column_names for t in tables)]
    out = pa.concat_tables([t.select(common) for t in tables], promote_options="permissive")
    return out, {"hands": hands, "sources": sources}
