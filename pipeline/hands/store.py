"""Read and write the hands store (``hands.zarr``) and its manifest (``hands.parquet``).

Layout: ``hands.zarr/<hand>/…`` one group per hand, fields in ``schemas/hands.py``. Writers
validate before the atomic rename; readers validate on open.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa

from pipeline.core.errors import SchemaError
from pipeline.core.paths import relative_to_root
from pipeline.hands.folder import content_hash
from pipeline.hands.kinematics import KinematicSpec
from pipeline.hands.record import HandRecord
from pipeline.store.zarr_groups import (
    StoredGroup,
    open_store,
    read_group,
    require_members,
    write_manifest,
    write_store,
)
from schemas.hands import HAND_GROUP, HANDS_MANIFEST, HANDS_STORE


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
        "name": h.name,
        "link_names": list(h.token_links),
        "link_parents": list(h.link_parents),
        "joint_names": list(h.joint_names),
        "joint_types": list(h.joint_types),
        "dof_names": list(h.dof_names),
        "mimic": {k: [v[0], v[1], v[2]] for k, v in h.mimic.items()},
        "root_link": h.root_link,
        "virtual_root_joints": list(h.virtual_root.joint_names) if h.virtual_root else [],
        "urdf": relative_to_root(h.source.urdf_path, project_root),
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
        "urdf": relative_to_root(r.hand.source.urdf_path, project_root),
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


def _stored_row(sh: StoredGroup) -> dict:
    """The manifest row of a hand read back from a store."""
    a = sh.attrs
    return {"hand": sh.name, "urdf": a["urdf"], "content_hash": a["content_hash"],
            "n_dof": len(a["dof_names"]), "n_joints": len(a["joint_names"]),
            "n_mimic": len(a["mimic"]), "n_token_links": len(a["link_names"]),
            "root_link": a["root_link"], "virtual_root": bool(a["virtual_root_joints"]),
            "warnings": list(a["warnings"])}


def write_hands(records: list[HandRecord], store: Path, manifest: Path, *,
                project_root: Path, keep: list[StoredGroup] | tuple[StoredGroup, ...] = ()
                ) -> None:
    """Write every hand to ``store`` and the manifest to ``manifest``, atomically each.
    ``keep``: hands read from another store, written first, as they are (a study's store that
    holds the project's hands beside new ones)."""
    internal = ("schema", "schema_version")
    groups = [(sh.name, dict(sh.arrays), {k: v for k, v in sh.attrs.items()
                                          if k not in internal}) for sh in keep]
    groups += [(r.hand.name, *_group_payload(r, project_root)) for r in records]
    write_store(store, HANDS_STORE, HAND_GROUP, "hands", groups)
    rows = manifest_table(records, project_root)
    if keep:
        rows = pa.concat_tables([pa.Table.from_pylist([_stored_row(sh) for sh in keep],
                                                      schema=HANDS_MANIFEST), rows])
    write_manifest(rows, HANDS_MANIFEST, manifest)


class StoredHand(StoredGroup):
    """One hand read back from the store."""

    def kinematic_spec(self) -> KinematicSpec:
        a = self.attrs
        return KinematicSpec(self.name, a["kinematic_urdf"], tuple(a["joint_names"]),
                             tuple(a["link_names"]),
                             {k: (v[0], float(v[1]), float(v[2])) for k, v in a["mimic"].items()},
                             self.arrays["joint_lower"], self.arrays["joint_upper"])


def open_hands_store(store: Path) -> list[str]:
    """Validate the store's root and every group; return the hand names."""
    return open_store(store, HANDS_STORE, HAND_GROUP, "hands")


def read_hand(store: Path, name: str) -> StoredHand:
    """Read and validate hand ``name`` from ``store``."""
    try:
        g = read_group(store, name, HAND_GROUP)
    except SchemaError as e:
        if "is not in the store" in e.what:
            known = open_store(store, HANDS_STORE, HAND_GROUP, "hands", check_groups=False)
            raise SchemaError(f"hand {name!r} is not in the hands store (it has {known})",
                              path=store, fix="add its folder to data/hands/ and rerun "
                                              "`somo-data hands build`") from None
        raise
    return StoredHand(g.name, g.arrays, g.attrs, g.dims)


def require_hands(names: list[str] | tuple[str, ...] | None, store: Path) -> list[str]:
    """The store's hand names, after checking that every one of ``names`` is among them
    (SchemaError naming the first that is not, and how to add it)."""
    return require_members(names, open_hands_store(store), kind="hand", store=store,
                           fix="add its folder to data/hands/ and run `somo-data hands build`")


def hand_source_folder(sh: StoredHand, hands_dir: Path, project_root: Path, store: Path
                       ) -> Path:
    """The folder the hands store built ``sh`` from, checked by content hash (SchemaError when
    the folder changed since the store was built)."""
    urdf = (project_root / sh.attrs["urdf"]).resolve()
    candidates = [hands_dir / sh.name] + [p for p in urdf.parents if p.name == sh.name]
    for c in candidates:
        if c.is_dir() and content_hash(c) == sh.attrs["content_hash"]:
            return c
    raise SchemaError(f"hand {sh.name!r}: no folder with the content the hands store was built "
                      f"from (looked at {', '.join(str(c) for c in candidates[:3])})",
                      path=store, fix="rerun `somo-data hands build` after changing a hand folder")
