"""Cache keys of incremental stores: what an artifact was computed from, hashed, so a rerun
computes only what changed (a store whose recorded key equals the new one is up to date)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import zarr


def array_hash(*arrays: np.ndarray) -> str:
    """sha256 over dtype, shape and bytes of each array."""
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def cache_key(input_hash: str, digest: str, cfg: dict, version: int) -> str:
    """sha256 of (input hash, model digest, configuration, schema version)."""
    blob = json.dumps({"input": input_hash, "encoder": digest, "config": cfg,
                       "schema": version}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


def stored_key(path: Path, attr: str = "cache_key") -> str | None:
    """The key a Zarr store records in its ``attr`` attribute (None: missing or unreadable)."""
    try:
        return dict(zarr.open_group(str(path), mode="r").attrs).get(attr)
    except Exception:  # missing or unreadable: recompute
        return None
