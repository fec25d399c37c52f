"""Map joint vectors between joint orders, by name.

Parsers disagree on joint order for the same hand (pytorch-kinematics: depth-first, mimic joints
free; yourdfpy: XML order, mimic dropped; simulators: their own). Every stored vector carries its
names; this module moves values between name lists and never by position.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from pipeline.core.errors import InputError

Array = np.ndarray | torch.Tensor


def reorder_index(src: Sequence[str], dst: Sequence[str]) -> np.ndarray:
    """Indices ``idx`` with ``dst_vector = src_vector[..., idx]``.

    Raises :class:`InputError` naming the joints of ``dst`` that ``src`` lacks.
    """
    pos = {n: i for i, n in enumerate(src)}
    if len(pos) != len(src):
        raise InputError("source joint names are not unique", fix="deduplicate the names")
    missing = [n for n in dst if n not in pos]
    if missing:
        raise InputError(f"joint(s) {missing} are not in the source order {list(src)}",
                         fix="map the names (e.g. --hand-map) or use the right hand")
    return np.array([pos[n] for n in dst], dtype=np.int64)


def reorder(q: Array, src: Sequence[str], dst: Sequence[str]) -> Array:
    """q: (..., len(src)) in order ``src`` → (..., len(dst)) in order ``dst`` (numpy or torch)."""
    if q.shape[-1] != len(src):
        raise InputError(f"vector has {q.shape[-1]} values but {len(src)} joint names",
                         fix="pass the names that belong to this vector")
    idx = reorder_index(src, dst)
    if isinstance(q, torch.Tensor):
        return q.index_select(-1, torch.as_tensor(idx, device=q.device))
    return q[..., idx]
