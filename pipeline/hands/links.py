"""Link shapes: URDF geometry → one trimesh per link → K surface points with normals.

Every token link gets the same number K of points (SOMO's *uniform* per-link sampling: a
fingertip gets as many points as a palm), sampled area-uniformly on the link's surface, in the
**link frame** (metres), with the outward face normal of each point's triangle. Sampling is
seeded per link from ``(seed, link name)``, so adding a link to a hand does not change the
points of the others.

A link's shape is the union of its ``<visual>`` geometries, or of its ``<collision>`` ones when it
has no visual. Primitives follow URDF conventions: box centred; cylinder and capsule along z,
centred, ``length`` = cylinder length (capsule: between the sphere centres).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from pipeline.core.errors import URDFError
from pipeline.core.seeding import keyed_seed
from pipeline.hands.mesh_paths import MeshResolver
from pipeline.hands.urdf import Geometry, Link, Shape


@dataclass(frozen=True)
class LinkSurface:
    """Surface sample of one link, link frame.

    points: (K, 3) float32 m; normals: (K, 3) float32 unit; centroid: (3,) m (area-weighted
    surface centroid); radius: m, max distance of any mesh vertex from the centroid;
    area: m²; extent: (3,) m, axis-aligned bounding-box size.
    """

    points: np.ndarray
    normals: np.ndarray
    centroid: np.ndarray
    radius: float
    area: float
    extent: np.ndarray


class MeshCache:
    """Loads each mesh file once (hands reuse one fingertip mesh on several links)."""

    def __init__(self, resolver: MeshResolver) -> None:
        self.resolver = resolver
        self._cache: dict[Path, trimesh.Trimesh] = {}
        self.not_urdf_relative: dict[str, Path] = {}  # filename -> where it was found instead

    def load(self, filename: str, line: int | None) -> trimesh.Trimesh:
        path = self.resolver.resolve(filename, line=line)
        first = self.resolver.candidates(filename)[0]
        if path != first and not filename.startswith(("package://", "file://", "/")):
            self.not_urdf_relative[filename] = path
        if path not in self._cache:
            try:
                m = trimesh.load(path, force="mesh", process=True)
            except Exception as e:  # trimesh raises many types for bad files
                raise URDFError(f"cannot read mesh {path} ({type(e).__name__}: {e})",
                                path=self.resolver.urdf_path, line=line,
                                fix="re-export the mesh as STL/OBJ/GLB/DAE") from None
            if not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0:
                raise URDFError(f"mesh {path} has no triangles", path=self.resolver.urdf_path,
                                line=line, fix="re-export the mesh with its faces")
            self._cache[path] = m
        return self._cache[path]

    def sizes(self, relative_to: Path) -> tuple[tuple[str, int, int], ...]:
        """(file relative to ``relative_to`` when inside it, vertices, faces) of every mesh
        loaded so far, largest first."""
        out = []
        for p, m in self._cache.items():
            name = p.relative_to(relative_to).as_posix() if p.is_relative_to(relative_to) \
                else str(p)
            out.append((name, len(m.vertices), len(m.faces)))
        return tuple(sorted(out, key=lambda r: (-r[1], r[0])))


def geometry_mesh(g: Geometry, cache: MeshCache, line: int | None = None) -> trimesh.Trimesh:
    """One URDF geometry as a triangle mesh in its own (visual/collision) frame."""
    if g.kind == "box":
        return trimesh.creation.box(extents=g.size)
    if g.kind == "cylinder":
        return trimesh.creation.cylinder(radius=g.size[0], height=g.size[1], sections=32)
    if g.kind == "capsule":
        return trimesh.creation.capsule(height=g.size[1], radius=g.size[0], count=[16, 16])
    if g.kind == "sphere":
        return trimesh.creation.icosphere(subdivisions=3, radius=g.size[0])
    m = cache.load(g.filename or "", line).copy()
    if g.scale != (1.0, 1.0, 1.0):
        m.apply_scale(np.asarray(g.scale))
    return m


def link_mesh(link: Link, cache: MeshCache) -> trimesh.Trimesh | None:
    """The link's shape (visuals, else collisions) in the link frame; None without geometry."""
    shapes: tuple[Shape, ...] = link.visuals or link.collisions
    if not shapes:
        return None
    parts = []
    for s in shapes:
        m = geometry_mesh(s.geometry, cache, s.line)
        m.apply_transform(s.origin)
        parts.append(m)
    mesh = parts[0] if len(parts) == 1 else trimesh.util.concatenate(parts)
    trimesh.repair.fix_normals(mesh, multibody=True)
    return mesh


def link_seed(seed: int, link_name: str) -> int:
    """A per-link seed, stable across Python runs and link orders."""
    return keyed_seed(seed, link_name)


def sample_link_surface(mesh: trimesh.Trimesh, k: int, seed: int) -> LinkSurface:
    """K area-uniform surface points with face normals (link frame)."""
    if mesh.area <= 0:
        raise ValueError("mesh has zero area")
    pts, face = trimesh.sample.sample_surface(mesh, k, seed=np.random.default_rng(seed))
    normals = mesh.face_normals[face]
    centroid = np.asarray(mesh.centroid, dtype=np.float64)
    radius = float(np.linalg.norm(mesh.vertices - centroid, axis=1).max())
    return LinkSurface(pts.astype(np.float32), normals.astype(np.float32), centroid, radius,
                       float(mesh.area), np.asarray(mesh.extents, dtype=np.float64))
