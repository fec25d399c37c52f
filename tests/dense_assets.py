"""Test helper: real assets as heavy as the CAD meshes and scans users drop in.

``write_dense_hand`` writes the procedural three-finger hand with its palm and one finger link
replaced by the same shapes tessellated finely (≥ 500k vertices in all: real hands ship CAD
meshes of hundreds of thousands of vertices); ``write_dense_object`` writes a torus of ≥ 300k
vertices as a scan-like object folder. Both are deterministic (no random numbers).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import trimesh

from pipeline.hands.generator import preset, write_hand

DENSE_LINKS = ("palm", "finger0_link1")


def dense_like(mesh: trimesh.Trimesh, n_vertices: int) -> trimesh.Trimesh:
    """``mesh``'s convex solid finely meshed: a UV sphere of about ``n_vertices`` vertices
    around the hull's centroid, each vertex moved along its ray onto the hull (exact for the
    generated boxes and capsules, which are convex)."""
    hull = mesh.convex_hull
    c = hull.centroid
    n = int(np.ceil(np.sqrt(n_vertices / 4)))        # trimesh: ~4 n² vertices
    s = trimesh.creation.uv_sphere(radius=1.0, count=[n, 2 * n])
    d = s.vertices / np.linalg.norm(s.vertices, axis=1, keepdims=True)
    normals = hull.face_normals                                   # (F, 3)
    h = np.einsum("fi,fi->f", normals, hull.triangles_center - c)  # plane offsets from c, > 0
    cos = d @ normals.T                                            # (V, F)
    t = np.where(cos > 1e-12, h / np.maximum(cos, 1e-12), np.inf).min(axis=1)
    return trimesh.Trimesh(c + d * t[:, None], s.faces, process=False)


def write_dense_hand(out_dir: Path, name: str = "dense_three_finger",
                     n_vertices: int = 256_000) -> Path:
    """The generated three-finger hand at ``out_dir`` with its palm and ``finger0_link1``
    meshes replaced by the same shapes at ~``n_vertices`` vertices each; the URDF path."""
    spec = preset("three_finger")
    urdf = write_hand(replace(spec, name=name), out_dir)
    for link in DENSE_LINKS:
        path = out_dir / "meshes" / f"{link}.stl"
        light = trimesh.load(path, force="mesh")
        dense = dense_like(light, n_vertices)
        path.write_bytes(dense.export(file_type="stl"))
    return urdf


def write_dense_object(out_dir: Path, n_vertices: int = 312_000) -> Path:
    """A torus (8 cm across, 2 cm tube radius) of ~``n_vertices`` vertices as an object folder
    ``out_dir`` (binary PLY, the usual format of scans); the mesh path."""
    minor = 400
    major = int(np.ceil(n_vertices / minor))
    m = trimesh.creation.torus(major_radius=0.03, minor_radius=0.012,
                               major_sections=major, minor_sections=minor)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{out_dir.name}.ply"
    path.write_bytes(m.export(file_type="ply"))
    return path
