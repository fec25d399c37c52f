"""Read and write the objects store (``objects.zarr``) and its manifest (``objects.parquet``).
Fields: ``schemas/objects.py``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from pipeline.objects.record import ObjectRecord
from pipeline.objects.sdf import SDFGrid
from pipeline.store.zarr_groups import (
    StoredGroup,
    open_store,
    read_group,
    require_members,
    write_manifest,
    write_store,
)
from schemas.objects import OBJECT_GROUP, OBJECTS_MANIFEST, OBJECTS_STORE


def mesh_ref(rec: ObjectRecord, project_root: Path) -> str:
    p = rec.source.mesh_path.resolve()
    try:
        return p.relative_to(project_root.resolve()).as_posix()
    except ValueError:
        return rec.source.mesh_ref if ":" in rec.source.mesh_ref else p.as_posix()


def _payload(rec: ObjectRecord, project_root: Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    m = rec.mesh.mesh
    arrays = {
        "surface": rec.surface,
        "mesh_vertices": m.vertices.astype(np.float32),
        "mesh_faces": m.faces.astype(np.int32),
        "sdf": rec.sdf,
        "hull_vertices": rec.parts.vertices.astype(np.float32),
        "hull_faces": rec.parts.faces.astype(np.int32),
        "hull_offsets": rec.parts.offsets.astype(np.int64),
    }
    attrs = {
        "object_id": rec.source.object_id, "dataset": rec.source.dataset,
        "name": rec.source.name, "mesh": mesh_ref(rec, project_root),
        "scale": list(rec.source.scale), "mesh_hash": rec.mesh_hash,
        "watertight_input": rec.mesh.watertight_input, "repaired": rec.mesh.repaired,
        "watertight": rec.mesh.watertight,
        "extents": [float(v) for v in m.extents],
        "bounds": [[float(v) for v in m.bounds[0]], [float(v) for v in m.bounds[1]]],
        "centroid": [float(v) for v in rec.surface[:, :3].mean(axis=0)],
        "volume": rec.volume, "volume_exact": rec.volume_exact, "density": rec.density,
        "mass": rec.mass, "sdf_origin": [float(v) for v in rec.sdf_origin],
        "sdf_spacing": rec.sdf_spacing, "n_points": rec.n_points, "seed": rec.seed,
        "decomposition": dict(rec.decomposition.__dict__),
    }
    return arrays, attrs


def write_objects(records: list[ObjectRecord], store: Path, manifest: Path, *,
                  project_root: Path) -> None:
    write_store(store, OBJECTS_STORE, OBJECT_GROUP, "objects",
                ((r.source.object_id, *_payload(r, project_root)) for r in records))
    rows = [{
        "object_id": r.source.object_id, "dataset": r.source.dataset, "name": r.source.name,
        "mesh": mesh_ref(r, project_root), "n_faces": len(r.mesh.mesh.faces),
        "watertight_input": r.mesh.watertight_input, "repaired": r.mesh.repaired,
        "watertight": r.mesh.watertight, "extents": [float(v) for v in r.mesh.mesh.extents],
        "volume": r.volume, "volume_exact": r.volume_exact, "mass": r.mass,
        "n_hull_parts": r.parts.n_parts, "mesh_hash": r.mesh_hash,
    } for r in records]
    write_manifest(pa.Table.from_pylist(rows, schema=OBJECTS_MANIFEST), OBJECTS_MANIFEST,
                   manifest)


def open_objects_store(store: Path) -> list[str]:
    """Validate the store and every object; return the object ids."""
    return open_store(store, OBJECTS_STORE, OBJECT_GROUP, "objects")


class StoredObject(StoredGroup):
    """One object read back from the store."""

    def mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """(vertices (V, 3) float64 m, object frame; faces (F, 3) int64) of its mesh."""
        return (np.asarray(self.arrays["mesh_vertices"][...], np.float64),
                np.asarray(self.arrays["mesh_faces"][...], np.int64))

    def sdf(self, device: str = "cpu") -> SDFGrid:
        return SDFGrid.from_numpy(self.arrays["sdf"], np.asarray(self.attrs["sdf_origin"]),
                                  self.attrs["sdf_spacing"], device=device)


def read_object(store: Path, object_id: str) -> StoredObject:
    g = read_group(store, object_id, OBJECT_GROUP)
    return StoredObject(g.name, g.arrays, g.attrs, g.dims)


def require_objects(ids: list[str] | tuple[str, ...] | None, store: Path) -> list[str]:
    """The store's object ids, after checking that every one of ``ids`` is among them
    (SchemaError naming the first that is not, and how to add it)."""
    return require_members(ids, open_objects_store(store), kind="object", store=store,
                           fix="add its folder to data/objects/ and run `somo-data objects build`")
