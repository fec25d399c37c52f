"""Grasps tables (``schemas/grasps.py``) ⇄ arrays: built from root poses and joints (what
synthesis, augmentation, sampling and tests write), read back as pose matrices and joint
matrices, selected by hand / object. Root poses are matrices in the object frame, stored as
``root_t`` + ``root_quat`` (wxyz, w ≥ 0); ids are the schema's content hashes."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import torch

from pipeline.core.arrow_columns import (
    fixed_column,
    fixed_list_array,
    list_array,
    list_column,
)
from pipeline.core.errors import InputError
from pipeline.geometry.rotations import matrix_to_quaternion, quaternion_to_matrix
from pipeline.hands.store import StoredHand
from schemas.grasps import GRASPS_SCHEMA, grasp_digests


def hand_meta(sh: StoredHand) -> dict[str, Any]:
    """The ``hands`` metadata entry of a grasps file for a stored hand."""
    return {"joint_names": list(sh.attrs["joint_names"]),
            "content_hash": sh.attrs["content_hash"], "root_link": sh.attrs["root_link"]}


def grasp_table(hand: str, object_id: str, root_pose: np.ndarray, q: np.ndarray, *,
                source: str, source_format: str, version: str, split: str = "unassigned",
                extra: dict[str, Any] | None = None) -> pa.Table:
    """Rows of one (hand, object) pair.

    Args:
        root_pose: (N, 4, 4) root frame in the object frame (m).
        q: (N, J) joint values, canonical order (rad | m).
        source: where the rows come from (e.g. ``augment``); ``source_index`` = row number.
        source_format: ``synth`` | ``augment`` (``source_root`` = the root quaternion).
        version: ``importer_version`` value (who wrote the rows).
        extra: optional columns (``schemas.grasps.OPTIONAL_COLUMNS``) name → array/list.
    """
    n = len(q)
    T = torch.as_tensor(np.asarray(root_pose, dtype=np.float64).reshape(n, 4, 4))
    quat = matrix_to_quaternion(T[:, :3, :3]).numpy().astype(np.float32).reshape(n, 4)
    t = T[:, :3, 3].numpy().astype(np.float32).reshape(n, 3)
    qf = np.asarray(q, dtype=np.float32).reshape(n, -1)
    hands = np.array([hand] * n, dtype=object)
    objs = np.array([object_id] * n, dtype=object)
    offsets = np.arange(n + 1, dtype=np.int64) * qf.shape[1]
    ids, _ = grasp_digests(hands, objs, t, quat, qf.ravel(), offsets)
    cols: dict[str, Any] = {
        "grasp_id": pa.array(ids, pa.string()),
        "hand": pa.array(hands.tolist(), pa.string()),
        "object": pa.array(objs.tolist(), pa.string()),
        "split": pa.array([split] * n, pa.string()),
        "root_t": fixed_list_array(t, 3),
        "root_quat": fixed_list_array(quat, 4),
        "q": list_array(qf.ravel(), offsets),
        "source": pa.array([source] * n, pa.string()),
        "source_index": pa.array(np.arange(n, dtype=np.int64)),
        "source_format": pa.array([source_format] * n, pa.string()),
        "source_robot": pa.array([hand] * n, pa.string()),
        "source_root": list_array(quat.ravel(), np.arange(n + 1) * 4),
        "is_post_sim": pa.array([False] * n),
        "importer_version": pa.array([version] * n, pa.string()),
    }
    table = pa.table(cols).cast(GRASPS_SCHEMA)
    for k, v in (extra or {}).items():
        table = table.append_column(k, pa.array(v) if not isinstance(v, pa.Array) else v)
    return table


def pose_matrices(table: pa.Table) -> np.ndarray:
    """(N, 4, 4) float64 root poses (root frame in the object frame) from root_t / root_quat."""
    t = fixed_column(table.column("root_t"), 3)
    qu = fixed_column(table.column("root_quat"), 4).copy()
    T = np.tile(np.eye(4), (len(t), 1, 1))
    T[:, :3, :3] = quaternion_to_matrix(torch.as_tensor(qu, dtype=torch.float64)).numpy()
    T[:, :3, 3] = t
    return T


def q_matrix(table: pa.Table) -> np.ndarray:
    """(N, J) float64 from the q column (every row of one hand has the same J)."""
    v, o = list_column(table.column("q"))
    return v.astype(np.float64).reshape(len(o) - 1, -1) if len(o) > 1 else np.zeros((0, 0))


def select_rows(table: pa.Table, *, hands: list[str] | None = None,
                objects: list[str] | None = None, limit: int | None = None,
                path: Path | None = None) -> pa.Table:
    """The rows of the given hands and objects (None: all), the first ``limit`` of them;
    InputError naming ``path`` when a choice selects nothing."""
    if hands:
        table = table.filter(pc.is_in(table.column("hand"), pa.array(hands)))
        if not table.num_rows:
            raise InputError(f"no grasps of hand(s) {hands}", path=path,
                             fix="choose a hand the file has (somo-data grasps stats)")
    if objects:
        table = table.filter(pc.is_in(table.column("object"), pa.array(objects)))
        if not table.num_rows:
            raise InputError(f"no grasps of object(s) {objects}"
                             + (f" for hand(s) {hands}" if hands else ""), path=path,
                             fix="choose an object id the file has (somo-data grasps stats)")
    if limit is not None:
        table = table.slice(0, limit)
    return table
