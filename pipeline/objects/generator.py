"""The project's own default objects: procedural meshes at ContactDB-like sizes.

Boxes (cubes), cylinders, spheres, tori and square pyramids at 4, 8 and 12 cm, a mug (cup with a
handle, made with manifold3d booleans) and a bottle (a revolved profile). Every mesh is
watertight, in metres, centred on its bounding box in x/y with its base at z = 0 (so it stands
on a table at the origin). Written as binary STL, deterministic.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import trimesh

from pipeline.core.atomic import atomic_path

SIZES_CM = (4, 8, 12)


def _stand(m: trimesh.Trimesh) -> trimesh.Trimesh:
    lo, hi = m.bounds
    m.apply_translation([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])
    return m


def _pyramid(s: float) -> trimesh.Trimesh:
    h = s / 2
    pts = np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0], [0, 0, s]])
    return trimesh.convex.convex_hull(pts)


def mug() -> trimesh.Trimesh:
    """A 8 cm wide, 10 cm tall mug with a 6 mm wall and a ring handle."""
    outer = trimesh.creation.cylinder(radius=0.04, height=0.10, sections=48)
    inner = trimesh.creation.cylinder(radius=0.034, height=0.10, sections=48)
    inner.apply_translation([0, 0, 0.006])
    cup = outer.difference(inner, engine="manifold")
    handle = trimesh.creation.torus(major_radius=0.025, minor_radius=0.006, major_sections=48,
                                    minor_sections=16)
    handle.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    handle.apply_translation([0.046, 0, 0])
    return cup.union(handle, engine="manifold")


def bottle() -> trimesh.Trimesh:
    """A 7 cm wide, 23 cm tall bottle: body, shoulder, neck (revolved profile)."""
    prof = np.array([[0, 0], [0.035, 0], [0.035, 0.15], [0.02, 0.19], [0.013, 0.20],
                     [0.013, 0.23], [0, 0.23]])
    return trimesh.creation.revolve(prof, sections=48)


def default_objects() -> dict[str, Callable[[], trimesh.Trimesh]]:
    """name → mesh factory for the default object set."""
    out: dict[str, Callable[[], trimesh.Trimesh]] = {}
    for cm in SIZES_CM:
        s = cm / 100.0
        out[f"box_{cm}cm"] = lambda s=s: trimesh.creation.box(extents=(s, s, s))
        out[f"cylinder_{cm}cm"] = lambda s=s: trimesh.creation.cylinder(
            radius=s / 4, height=s, sections=48)
        out[f"sphere_{cm}cm"] = lambda s=s: trimesh.creation.icosphere(subdivisions=3,
                                                                       radius=s / 2)
        out[f"torus_{cm}cm"] = lambda s=s: trimesh.creation.torus(
            major_radius=s * 0.35, minor_radius=s * 0.15, major_sections=48, minor_sections=16)
        out[f"pyramid_{cm}cm"] = lambda s=s: _pyramid(s)
    out["mug"] = mug
    out["bottle"] = bottle
    return out


def write_object(mesh: trimesh.Trimesh, folder: Path) -> Path:
    """Write ``mesh`` as ``folder/<folder name>.stl`` (atomic); returns the file."""
    folder.mkdir(parents=True, exist_ok=True)
    target = folder / f"{folder.name}.stl"
    with atomic_path(target) as tmp:
        _stand(mesh).export(tmp, file_type="stl")
    return target
