"""Build grasps tables (``schemas/grasps.py``) from arrays: what synthesis, augmentation and tests
write. Root poses come in as matrices in the object frame and are stored as ``root_t`` +
``root_quat`` (wxyz, w ≥ 0); ids are the schema's content hashes."""

from __future__ import annotations

from typing import Any

import numpy as np
import pyarrow as pa
import torch

from pipeline.hands.store import StoredHand
from pipeline.geometry.rotations import matrix_to_quaternion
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
        "root_t": pa.FixedSizeListArray.from_arrays(pa.array(t.ravel(), pa.float32()), 3),
        "root_quat": pa.FixedSizeListArray.from_arrays(pa.array(quat.ravel(), pa.float32()), 4),
        "q": pa.ListArray.from_arrays(pa.array(offsets.astype(np.int32)),
                                      pa.array(qf.ravel(), pa.float32())),
        "source": pa.array([source] * n, pa.string()),
        "source_index": pa.array(np.arange(n, dtype=np.int64)),
        "source_format": pa.array([source_format] * n, pa.string()),
        "source_robot": pa.array([hand] * n, pa.string()),
        "source_root": pa.ListArray.from_arrays(pa.array((np.arange(n + 1) * 4).astype(np.int32)),
                                                pa.array(quat.ravel(), pa.float32())),
        "is_post_sim": pa.array([False] * n),
        "importer_version": pa.array([version] * n, pa.string()),
    }
    table = pa.table(cols).cast(GRASPS_SCHEMA)
    for k, v in (extra or {}).items():
        table = table.append_column(k, pa.array(v) if not isinstance(v, pa.Array) else v)
    return table
