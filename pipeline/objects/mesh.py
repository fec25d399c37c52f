"""Object meshes: load, check and cheaply repair, measure, sample.

Everything is in the object frame (the mesh file's coordinates × scale), metres and kilograms.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from pipeline.core.errors import InputError
from pipeline.objects.folder import ObjectSource


@dataclass(frozen=True)
class ObjectMesh:
    """A loaded object. ``mesh`` is the repaired mesh when the repair made it watertight,
    else the mesh as loaded (merged vertices)."""

    mesh: trimesh.Trimesh
    watertight_input: bool     # as loaded (after merging duplicate vertices at UV/normal seams)
    repaired: bool             # the cheap repair (fill holes, fix winding) made it watertight
    watertight: bool           # the mesh used is watertight


def load_object_mesh(src: ObjectSource) -> ObjectMesh:
    try:
        m = trimesh.load(src.mesh_path, force="mesh", process=True)
    except Exception as e:  # trimesh raises many types for bad files
        raise InputError(f"cannot read mesh ({type(e).__name__}: {e})", path=src.mesh_path,
                         fix="re-export it as STL/OBJ/PLY/GLB") from None
    if not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0:
        raise InputError("mesh has no triangles", path=src.mesh_path,
                         fix="re-export it with its faces")
    if src.scale != (1.0, 1.0, 1.0):
        m.apply_scale(np.asarray(src.scale))
    # textured OBJs split vertices at UV seams: merge them before judging watertightness
    m.merge_vertices(merge_tex=True, merge_norm=True)
    m.remove_unreferenced_vertices()
    if m.is_watertight:
        trimesh.repair.fix_normals(m)
        return ObjectMesh(m, True, False, True)
    r = m.copy()
    r.update_faces(r.nondegenerate_faces())
    r.update_faces(r.unique_faces())
    trimesh.repair.fill_holes(r)
    trimesh.repair.fix_normals(r, multibody=True)
    if r.is_watertight:
        return ObjectMesh(r, False, True, True)
    trimesh.repair.fix_normals(m, multibody=True)
    return ObjectMesh(m, False, False, False)


def surface_sample(mesh: trimesh.Trimesh, n: int, seed: int) -> np.ndarray:
    """(n, 6) float32: area-uniform surface points (m) and unit outward face normals."""
    pts, face = trimesh.sample.sample_surface(mesh, n, seed=np.random.default_rng(seed))
    return np.concatenate([pts, mesh.face_normals[face]], axis=1).astype(np.float32)


def volume_and_mass(om: ObjectMesh, density: float) -> tuple[float, float, bool]:
    """(volume m³, mass kg, exact). Watertight: the mesh volume; otherwise the convex hull's,
    flagged inexact."""
    if om.watertight and om.mesh.volume > 0:
        v = float(om.mesh.volume)
        return v, density * v, True
    v = float(om.mesh.convex_hull.volume)
    return v, density * v, False
