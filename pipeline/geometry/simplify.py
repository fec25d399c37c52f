"""Mesh simplification for the places that only need a mesh's shape, not its every triangle.

Real hands ship CAD meshes of hundreds of thousands of vertices and scanned objects are denser
still, while the consumers of a mesh have budgets: pybullet's visual shapes refuse more than
131,072 vertices or 524,288 indices (:data:`PYBULLET_MAX_VERTICES`, measured on pybullet
3.2.7), TinyRenderer at a few hundred pixels draws no more detail than ~40k faces, and CoACD
takes minutes on a 600k-face mesh whose voxel preprocessing (resolution 30) keeps no detail
finer than 1/30 of the object. :func:`simplify` decimates by quadric error
(``fast-simplification``, the Fast-Quadric-Mesh-Simplification library, trimesh's
``simplify_quadric_decimation`` backend) to a face budget: the silhouette, volume and surface of
the shape are kept to well under a millimetre at the budgets used here, where dropping faces
(the renders' former ``faces[::k]``) leaves holes and keeps every vertex. A mesh within budget
is returned as it is (the same object), so light meshes are untouched bit for bit.
"""

from __future__ import annotations

import numpy as np
import trimesh

PYBULLET_MAX_VERTICES = 131_072       # createVisualShape / createCollisionShape (vertices=…)
PYBULLET_MAX_INDICES = 524_288        # createVisualShape (indices=…): 174,762 triangles
DISPLAY_FACES = 40_000                # faces per mesh drawn (renders, viewers): ≤ 120k vertices


def simplify(mesh: trimesh.Trimesh, max_faces: int) -> trimesh.Trimesh:
    """``mesh`` with at most ``max_faces`` faces (same frame and unit).

    Returned unchanged (the same object) when already within the budget; otherwise a quadric
    decimation, vertices merged. ``max_faces`` ≥ 4.
    """
    if max_faces < 4:
        raise ValueError(f"max_faces must be >= 4, got {max_faces}")
    if len(mesh.faces) <= max_faces:
        return mesh
    import fast_simplification

    v = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
    f = np.ascontiguousarray(mesh.faces, dtype=np.int64)
    # target_count is honoured to within a few faces; step down until the budget holds
    target = max_faces
    for _ in range(8):
        vs, fs = fast_simplification.simplify(v, f, target_count=target)
        if len(fs) <= max_faces:
            break
        target = max(4, int(target * 0.9))
    return trimesh.Trimesh(vs, fs, process=True)


def within_pybullet_visual(mesh: trimesh.Trimesh) -> bool:
    """Whether pybullet's ``createVisualShape`` accepts ``mesh`` as it is."""
    return len(mesh.vertices) <= PYBULLET_MAX_VERTICES and \
        3 * len(mesh.faces) <= PYBULLET_MAX_INDICES
