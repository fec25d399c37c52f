"""The report's inline 3D scenes: a render pair (a successful and a failed grasp of one hand on
one object) as one binary glTF (GLB, trimesh's exporter) that ``<model-viewer>`` shows in the
page, and that vendored viewer's script (``vendor/``, inlined so the page needs no network).

Layout: each grasp is the object mesh and the hand's link meshes at the grasp's FK poses (object
frame); the failure stands beside the success along +x with a gap of a tenth of their size, so
one scene holds the pair. Each mesh is stored once and placed by node transforms (two grasps of
one hand share their link meshes, the object is stored once). The scene is turned from the
object frame's z-up to glTF's y-up. Meshes are simplified for the page (quadric decimation,
:mod:`pipeline.geometry.simplify`): the hand's links share :data:`HAND_FACES` faces
(:func:`link_budgets`), the object has at most :data:`OBJECT_FACES`, so one scene stays under ~0.4 MB of base64 whatever the
source meshes. No normals are stored (the viewer shades flat), colours are linear-RGB PBR
factors of the renders' sRGB colours.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import trimesh
from trimesh.visual import TextureVisuals
from trimesh.visual.material import PBRMaterial

from pipeline.geometry.simplify import simplify

HAND_FACES = 8_000           # faces of all the hand's links together, per scene
OBJECT_FACES = 6_000         # faces of the object
VIEWER_JS = Path(__file__).parent / "vendor" / "model-viewer.min.js"
Z_UP_TO_Y_UP = np.array([[1.0, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]])


def viewer_script() -> str:
    """The vendored ``<model-viewer>`` (UMD build: a classic script that defines the element)."""
    return VIEWER_JS.read_text(encoding="utf-8")


def _linear(rgba: Sequence[float]) -> list[float]:
    """sRGB colour in [0, 1] → glTF's linear baseColorFactor (alpha unchanged)."""
    c = np.asarray(rgba[:3], np.float64)
    lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    return [*lin.tolist(), float(rgba[3]) if len(rgba) > 3 else 1.0]


def _material(mesh: trimesh.Trimesh, rgba: Sequence[float]) -> trimesh.Trimesh:
    m = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    m.visual = TextureVisuals(material=PBRMaterial(baseColorFactor=_linear(rgba),
                                                    metallicFactor=0.0, roughnessFactor=0.75))
    return m


def link_budgets(links: Sequence[trimesh.Trimesh | None], total: int = HAND_FACES
                 ) -> list[int]:
    """Faces each link may keep, ``total`` in all: lightest first, each keeps its own faces up
    to an equal share of what the lighter ones left (light links keep every face, the heavy
    ones split the rest evenly); 0 for links without geometry."""
    faces = [0 if m is None else len(m.faces) for m in links]
    out = [0] * len(faces)
    order = [i for i in sorted(range(len(faces)), key=lambda i: faces[i]) if faces[i]]
    left = total
    for k, i in enumerate(order):
        out[i] = min(faces[i], left // (len(order) - k))
        left -= out[i]
    return out


def _bounds(parts: list[tuple[trimesh.Trimesh, np.ndarray]]) -> np.ndarray:
    pts = np.concatenate([m.vertices @ T[:3, :3].T + T[:3, 3] for m, T in parts])
    return np.stack([pts.min(0), pts.max(0)])


def pair_glb(object_mesh: trimesh.Trimesh, links: Sequence[trimesh.Trimesh | None],
             grasps: Sequence[np.ndarray | None], *, hand_color: Sequence[float],
             object_color: Sequence[float]) -> bytes:
    """One GLB of up to two grasps of a hand on an object, side by side (module docstring).

    Args:
        object_mesh: object frame, m.
        links: each token link's mesh in its link frame (None: no geometry), (L,).
        grasps: per grasp (success, failure) the link poses (L, 4, 4) in the object frame, or
            None for a grasp that is not there (it leaves no gap).
        hand_color, object_color: sRGB(A) in [0, 1].
    """
    obj = _material(simplify(object_mesh, OBJECT_FACES), object_color)
    budgets = link_budgets(links)
    light = [None if m is None else _material(simplify(m, max(4, b)), hand_color)
             for m, b in zip(links, budgets)]
    scene = trimesh.Scene()
    base = scene.graph.base_frame
    x = None
    for k, poses in enumerate(grasps):
        if poses is None:
            continue
        parts = [(obj, np.eye(4))] + [(m, T) for m, T in zip(light, poses) if m is not None]
        lo, hi = _bounds(parts)
        shift = np.eye(4)
        if x is not None:
            shift[0, 3] = x - lo[0]
        x = (hi[0] + shift[0, 3]) + 0.1 * float(np.linalg.norm(hi - lo))
        for j, (m, T) in enumerate(parts):
            name = "object" if j == 0 else f"link{j - 1}"
            matrix = Z_UP_TO_Y_UP @ shift @ T
            if name not in scene.geometry:
                scene.add_geometry(m, geom_name=name, node_name=f"g{k}_{name}", transform=matrix)
            else:
                scene.graph.update(frame_to=f"g{k}_{name}", frame_from=base, matrix=matrix,
                                   geometry=name)
    if not scene.geometry:
        raise ValueError("pair_glb needs at least one grasp")
    return scene.export(file_type="glb", include_normals=False)
