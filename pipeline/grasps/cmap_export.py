"""Grasps back out to the CMap-era torch layout (``{'info', 'metadata'}``): q joints and
translation copied bit for bit, the root rotation reusing ``source_root`` where it is in the target
form (:func:`pipeline.grasps.cmap_formats.export_rotation`), so import → export → import is
bit-identical in q, roots and contact maps."""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import torch

from pipeline.core.arrow_columns import list_column
from pipeline.core.atomic import atomic_path
from pipeline.core.errors import InputError
from pipeline.grasps.cmap_formats import (
    LAYOUTS,
    VARIANTS,
    Layout,
    export_info,
    export_rotation,
    join_vectors,
)
from pipeline.grasps.store import open_cmap_store, read_grasps
from schemas.grasps import check_rows


@dataclass
class ExportReport:
    rows: int
    layout: Layout
    reused_root: int
    converted_root: int
    robots: dict[str, int]
    out: Path


def export_file(path: Path, *, target: str | None, out: Path, hand_map: dict[str, str]
                ) -> ExportReport:
    """Write a grasps file back as a torch file of ``target`` layout (default: the rows' own).

    q joints and translation are copied bit for bit; the root rotation reuses ``source_root``
    where it is in the target form (see :func:`pipeline.grasps.cmap_formats.export_rotation`)."""
    path = Path(path)
    table, meta = read_grasps(path)
    check_rows(table, meta, path=path, recompute_ids=False)
    fmts = sorted(set(table.column("source_format").to_pylist()))
    if target is None:
        if len(fmts) != 1:
            raise InputError(f"rows come from several formats {fmts}", path=path,
                             fix="pass --format cmap, cmap-filtered or multidex")
        target = fmts[0]
    if target not in LAYOUTS:
        raise InputError(f"unknown format {target!r}", path=path,
                         fix=f"use one of {', '.join(VARIANTS)}")
    layout = LAYOUTS[target]
    N = table.num_rows
    hand = table.column("hand").to_numpy(zero_copy_only=False)
    obj = table.column("object").to_pylist()
    robot = np.array(table.column("source_robot").to_pylist(), dtype=object)
    for h, name in hand_map.items():
        if h not in meta["hands"]:
            raise InputError(f"--hand-map {h}={name}: the file has no hand {h!r} (it has "
                             f"{sorted(meta['hands'])})", path=path,
                             fix="map a hand of the file: --hand-map HAND=ROBOT")
        robot[hand == h] = name
    t = table.column("root_t").combine_chunks().flatten().to_numpy().reshape(N, 3)
    quat = table.column("root_quat").combine_chunks().flatten().to_numpy().reshape(N, 4)
    rvals, roff = list_column(table.column("source_root"))
    rlen = np.diff(roff)
    padded = np.full((N, 6), np.nan, np.float32)
    for k in range(6):
        m = rlen > k
        padded[m, k] = rvals[roff[:-1][m] + k]
    src_rot = np.where(rlen == 3, "euler_xyz", "rot6d")
    rot, reused = export_rotation(quat, padded, src_rot, layout.rotation)
    qvals, qoff = list_column(table.column("q"))
    qs: list = [None] * N
    for h in np.unique(hand).tolist():
        rows_h = np.flatnonzero(hand == h)
        J = len(meta["hands"][h]["joint_names"])
        joints = qvals[qoff[:-1][rows_h][:, None] + np.arange(J)]
        full = torch.from_numpy(join_vectors(t[rows_h], rot[rows_h], joints))
        for i, v in zip(rows_h.tolist(), full.unbind(0)):
            qs[i] = v
    cmaps: list | None = None
    if layout.has_contact_map:
        cmaps = _contact_maps_for_export(path, meta, table)
    info: dict[str, Any] = export_info(robot.tolist(), obj)
    funcs = {json.dumps(s["cmap_func"]) for s in meta.get("sources", []) if "cmap_func" in s}
    if layout.has_contact_map and len(funcs) == 1:
        info["cmap_func"] = json.loads(funcs.pop())
    rnames = robot.tolist()
    if cmaps is not None:
        md = list(zip(cmaps, qs, obj, rnames))
    else:
        md = list(zip(qs, obj, rnames))
    with atomic_path(out) as tmp:
        torch.save({"info": info, "metadata": md}, tmp)
    return ExportReport(N, layout, int(reused.sum()), int((~reused).sum()),
                        dict(Counter(rnames)), out)


def _contact_maps_for_export(path: Path, meta: dict[str, Any], table: pa.Table) -> list:
    name = meta.get("contact_maps")
    if not name:
        raise InputError("has no contact maps (its rows came from a 3-tuple source), so it "
                         "cannot be written as cmap 4-tuples", path=path,
                         fix="export with --format cmap-filtered or multidex")
    arrays, attrs = open_cmap_store(path.parent / name)
    row = arrays["row"][...]
    have = np.full(table.num_rows, -1, np.int64)
    have[row] = np.arange(len(row))
    missing = int((have < 0).sum())
    if missing:
        raise InputError(f"{missing} of {table.num_rows} rows have no contact map", path=path,
                         fix="export with --format cmap-filtered or multidex")
    maps = arrays["cmap"][...]
    shape = tuple(attrs["point_shape"])
    T = torch.from_numpy(maps[have].reshape((table.num_rows,) + shape))
    return list(T.unbind(0))
