"""Read and write the hands store (``hands.zarr``) and its manifest (``hands.parquet``).

Layout: ``hands.zarr/<hand>/…`` one group per hand, fields in ``schemas/hands.py``. Writers
validate before the atomic rename; readers validate on open.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import zarr

from pipeline.atomic import atomic_path
from pipeline.errors import SchemaError
from pipeline.hand_record import HandRecord
from pipeline.kinematics import KinematicSpec
from schemas.core import validate_group, validate_table
from schemas.hands import HAND_GROUP, HANDS_MANIFEST, HANDS_STORE


def _rel(path: Path, root: Path) -> str:
    try:
        return path.resolve().relative_to(root.resolve()).as_posix()
    except ValueError:
        return path.resolve().as_posix()


def _group_payload(rec: HandRecord, project_root: Path) -> tuple[dict[str, np.ndarray], dict]:
    h = rec.hand
    arrays = {
        "link_points": rec.link_points.astype(np.float32),
        "link_centroid": rec.link_centroid.astype(np.float64),
        "link_radius": rec.link_radius.astype(np.float64),
        "link_extent": rec.link_extent.astype(np.float64),
        "token_parent": h.token_parent.astype(np.int32),
        "joint_axis": h.joint_axes.astype(np.float64).reshape(-1, 3),
        "joint_lower": h.finite_limits()[0].astype(np.float64),
        "joint_upper": h.finite_limits()[1].astype(np.float64),
        "closing_sign": rec.closing_sign.astype(np.int8),
        "q_open": rec.q_open.astype(np.float32),
        "q_closed": rec.q_closed.astype(np.float32),
    }
    attrs = {
        "schema": HAND_GROUP.kind, "schema_version": HAND_GROUP.version,
        "name": h.name,
        "link_names": list(h.token_links),
        "link_parents": list(h.link_parents),
        "joint_names": list(h.joint_names),
        "joint_types": list(h.joint_types),
        "dof_names": list(h.dof_names),
        "mimic": {k: [v[0], v[1], v[2]] for k, v in h.mimic.items()},
        "root_link": h.root_link,
        "virtual_root_joints": list(h.virtual_root.joint_names) if h.virtual_root else [],
        "urdf": _rel(h.source.urdf_path, project_root),
        "kinematic_urdf": h.kinematic_urdf(),
        "content_hash": h.content_hash,
        "n_points": int(rec.n_points),
        "seed": int(rec.seed),
        "warnings": list(rec.warnings),
    }
    return arrays, attrs


def manifest_table(records: list[HandRecord], project_root: Path) -> pa.Table:
    rows = [{
        "hand": r.hand.name,
        "urdf": _rel(r.hand.source.urdf_path, project_root),
        "content_hash": r.hand.content_hash,
        "n_dof": r.hand.n_dof,
        "n_joints": r.hand.n_joints,
        "n_mimic": len(r.hand.mimic),
        "n_token_links": len(r.hand.token_links),
        "root_link": r.hand.root_link,
        "virtual_root": r.hand.virtual_root is not None,
        "warnings": list(r.warnings),
    } for r in records]
    return pa.Table.from_pylist(rows, schema=HANDS_MANIFEST)


def write_hands(records: list[HandRecord], store: Path, manifest: Path, *,
                project_root: Path) -> None:
    """Write every hand to ``store`` and the manifest to ``manifest``, atomically each."""
    names = [r.hand.name for r in records]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise SchemaError(f"two hands are named {dup[0]!r}", path=store,
                          fix="rename one of the hand folders")
    with atomic_path(store) as tmp:
        root = zarr.open_group(str(tmp), mode="w")
        root.attrs.update({"schema": HANDS_STORE.kind, "schema_version": HANDS_STORE.version,
                           "hands": names})
        for rec in records:
            arrays, attrs = _group_payload(rec, project_root)
            validate_group(arrays, attrs, HAND_GROUP, path=store, group=rec.hand.name)
            g = root.create_group(rec.hand.name)
            for k, v in arrays.items():
                g.create_array(k, data=v, chunks=v.shape or (1,))
            g.attrs.update(attrs)
        open_hands_store(tmp)  # re-read and validate what was written
    table = manifest_table(records, project_root)
    validate_table(table, HANDS_MANIFEST, path=manifest)
    with atomic_path(manifest) as tmp:
        pq.write_table(table, tmp)


@dataclass(frozen=True)
class StoredHand:
    """One hand read back from the store: ``arrays`` (numpy), ``attrs``, resolved ``dims``."""

    name: str
    arrays: dict[str, np.ndarray]
    attrs: dict
    dims: dict[str, int]

    def kinematic_spec(self) -> KinematicSpec:
        a = self.attrs
        return KinematicSpec(self.name, a["kinematic_urdf"], tuple(a["joint_names"]),
                             tuple(a["link_names"]),
                             {k: (v[0], float(v[1]), float(v[2])) for k, v in a["mimic"].items()},
                             self.arrays["joint_lower"], self.arrays["joint_upper"])


def open_hands_store(store: Path) -> list[str]:
    """Validate the store's root and every group; return the hand names."""
    store = Path(store)
    if not store.exists():
        raise SchemaError("hands store does not exist", path=store,
                          fix="run `somo-data hands build` (or dvc repro) first")
    try:
        root = zarr.open_group(str(store), mode="r")
    except Exception as e:  # zarr raises several types for a non-store
        raise SchemaError(f"not a Zarr store ({type(e).__name__})", path=store,
                          fix="run `somo-data hands build` to rebuild it") from None
    attrs = dict(root.attrs)
    validate_group({}, attrs, HANDS_STORE, path=store)
    for name in attrs["hands"]:
        read_hand(store, name, _root=root)
    return list(attrs["hands"])


def read_hand(store: Path, name: str, _root=None) -> StoredHand:
    """Read and validate hand ``name`` from ``store``."""
    root = _root if _root is not None else zarr.open_group(str(store), mode="r")
    if name not in root:
        known = list(dict(root.attrs).get("hands", []))
        raise SchemaError(f"hand {name!r} is not in the hands store (it has {known})",
                          path=store, fix="add its folder to data/hands/ and rerun "
                                          "`somo-data hands build`")
    g = root[name]
    arrays = {k: g[k] for k in g.array_keys()}
    attrs = dict(g.attrs)
    dims = validate_group(arrays, attrs, HAND_GROUP, path=store, group=name)
    return StoredHand(name, {k: a[...] for k, a in arrays.items()}, attrs, dims)
