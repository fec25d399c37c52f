"""Are two meshes the same shape? Signed distances at fixed probe points, compared.

A shape's *signature* is its signed distance (outside positive) at :data:`N_PROBES` fixed
points in [-1, 1]³ after the mesh is normalised — into its unit ball (:mod:`pipeline.shape.frames`:
the frame the encoder sees, so the same shape at another size has the same signature) or, with
``frame="box"``, with each axis of its bounding box scaled to [-1, 1] (so a shape stretched along
its axes has the signature of the original too: the corpus's anisotropic variants of an object).

Two shapes are near-duplicates when their signatures differ by at most :data:`NEAR_DUPLICATE`
anywhere. The figure is measured (2026-12-20, the 22 default objects, pybullet_data's named
objects and re-tessellated copies): the same solid at another tessellation differs by
0.004–0.035 (icospheres of 1,280 and 20,480 faces 0.004; tori of 1,536, 288 and 65,536 faces
0.017–0.035; pybullet's soccer ball and a sphere 0.012), distinct shapes by 0.109 or more (a
rounded cube and a box; the next pairs 0.2–0.8), so 0.05 separates them with room on both
sides.
"""

from __future__ import annotations

import igl
import numpy as np
import trimesh

from pipeline.geometry.winding import inside_mesh
from pipeline.shape.frames import unit_ball_frame

N_PROBES = 512                  # SDF at this many fixed points in [-1, 1]^3
NEAR_DUPLICATE = 0.05           # max |Δ SDF| (normalised units) of two near-duplicate shapes
FRAMES = ("unit_ball", "box")


def probe_points() -> np.ndarray:
    """(N_PROBES, 3) float64 fixed points in [-1, 1]³."""
    return np.random.default_rng(0x5EED).uniform(-1.0, 1.0, size=(N_PROBES, 3))


def signed_distance(points: np.ndarray, mesh: trimesh.Trimesh) -> np.ndarray:
    """(P,) float64 signed distance of ``points`` (P, 3) to ``mesh``, outside positive.

    Same unit and frame as the mesh. Exact unsigned distance; inside iff the generalised
    winding number satisfies ``|w| > 0.5`` (robust to holes and to the face orientation).
    """
    p = np.ascontiguousarray(points, dtype=np.float64)
    v = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
    f = np.ascontiguousarray(mesh.faces, dtype=np.int64)
    if len(p) == 0:
        return np.zeros(0)
    d2 = igl.point_mesh_squared_distance(p, v, f)[0]
    return np.where(inside_mesh(v, f, p), -1.0, 1.0) * np.sqrt(np.maximum(d2, 0.0))


def normalised_vertices(vertices: np.ndarray, frame: str = "unit_ball") -> np.ndarray:
    """(V, 3) vertices in the ``frame`` (see the module docstring); any length unit in."""
    v = np.asarray(vertices, dtype=np.float64)
    if frame == "unit_ball":
        c, s = unit_ball_frame(v)
        return (v - c) / s
    if frame == "box":
        lo, hi = v.min(axis=0), v.max(axis=0)
        half = np.maximum((hi - lo) / 2, 1e-12)
        return (v - (lo + hi) / 2) / half
    raise ValueError(f"frame must be one of {FRAMES}, got {frame!r}")


def shape_signature(vertices: np.ndarray, faces: np.ndarray, frame: str = "unit_ball"
                    ) -> np.ndarray:
    """(N_PROBES,) float64: the SDF of the normalised mesh at :func:`probe_points`."""
    m = trimesh.Trimesh(normalised_vertices(vertices, frame), np.asarray(faces), process=False)
    return signed_distance(probe_points(), m)


def signature_distance(a: np.ndarray, b: np.ndarray) -> float:
    """max |a − b| of two signatures (normalised units)."""
    return float(np.abs(np.asarray(a) - np.asarray(b)).max())


def near_duplicates(queries: dict[str, np.ndarray], references: dict[str, np.ndarray],
                    tol: float = NEAR_DUPLICATE) -> list[tuple[str, str, float]]:
    """(query, reference, distance) for every pair of signatures within ``tol``, closest first
    per query; queries in input order."""
    out = []
    for q, sq in queries.items():
        hits = sorted((signature_distance(sq, sr), r) for r, sr in references.items())
        out += [(q, r, d) for d, r in hits if d <= tol]
    return out
