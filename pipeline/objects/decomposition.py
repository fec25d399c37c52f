"""Convex decomposition of object meshes for simulation (CoACD, or V-HACD), cached by content.

pybullet collides a dynamic mesh body as its convex hull (a sphere inside a torus's hole reports
contact), so the stability filter needs the object as a union of convex parts. CoACD
(collision-aware, used by DexGraspNet) is the default; V-HACD (``vhacdx``) is the alternative.
Results are cached under ``cache_dir/<sha256(mesh + method + params)>.npz``: a rerun or another
object with the same mesh computes nothing.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from pipeline.core.atomic import atomic_path
from pipeline.core.errors import InputError
from pipeline.geometry.simplify import simplify

METHODS = ("coacd", "vhacd")


@dataclass(frozen=True)
class DecompositionParams:
    method: str = "coacd"
    threshold: float = 0.1           # CoACD concavity threshold (smaller = more parts)
    max_parts: int = 16
    preprocess_resolution: int = 30  # CoACD manifold pre-processing voxel resolution
    mcts_iterations: int = 60        # CoACD search budget (its default 150 is ~3× slower)
    mcts_depth: int = 2
    seed: int = 0
    max_input_faces: int = 20_000    # denser meshes are simplified before the solver (see decompose)


@dataclass(frozen=True)
class ConvexParts:
    """Parts as one vertex/face soup: part i is ``vertices[v0:v1]``, ``faces[f0:f1] - v0`` with
    ``(v0, f0), (v1, f1) = offsets[i], offsets[i + 1]``. Object frame, m."""

    vertices: np.ndarray   # (V, 3) float32
    faces: np.ndarray      # (F, 3) int32, indices into vertices
    offsets: np.ndarray    # (P + 1, 2) int64

    @property
    def n_parts(self) -> int:
        return len(self.offsets) - 1

    def part(self, i: int) -> trimesh.Trimesh:
        (v0, f0), (v1, f1) = self.offsets[i], self.offsets[i + 1]
        return trimesh.Trimesh(self.vertices[v0:v1], self.faces[f0:f1] - v0, process=False)


def _pack(parts: list[tuple[np.ndarray, np.ndarray]]) -> ConvexParts:
    vs, fs, offs = [], [], [(0, 0)]
    for v, f in parts:
        hull = trimesh.Trimesh(v, f, process=True).convex_hull  # make each part exactly convex
        vs.append(hull.vertices.astype(np.float32))
        fs.append(hull.faces.astype(np.int32) + offs[-1][0])
        offs.append((offs[-1][0] + len(hull.vertices), offs[-1][1] + len(hull.faces)))
    return ConvexParts(np.concatenate(vs), np.concatenate(fs), np.array(offs, dtype=np.int64))


def _require(module: str):
    try:
        return __import__(module)
    except ImportError:
        raise InputError(f"convex decomposition needs the {module!r} package, which is not "
                         "installed", fix=f"pip install {module} (or reinstall somo-data)") \
            from None


def _run(mesh: trimesh.Trimesh, p: DecompositionParams) -> list[tuple[np.ndarray, np.ndarray]]:
    if p.method == "coacd":
        coacd = _require("coacd")
        coacd.set_log_level("error")
        parts = coacd.run_coacd(coacd.Mesh(mesh.vertices, mesh.faces), threshold=p.threshold,
                                max_convex_hull=p.max_parts,
                                preprocess_resolution=p.preprocess_resolution,
                                mcts_iterations=p.mcts_iterations, mcts_max_depth=p.mcts_depth,
                                seed=p.seed)
        return [(np.asarray(v), np.asarray(f)) for v, f in parts]
    if p.method == "vhacd":
        vhacdx = _require("vhacdx")
        return [(np.asarray(v), np.asarray(f)) for v, f in vhacdx.compute_vhacd(
            mesh.vertices, mesh.faces.astype(np.uint32), maxConvexHulls=p.max_parts)]
    raise InputError(f"unknown decomposition method {p.method!r}", fix=f"use one of {METHODS}")


def _normalise(mesh: trimesh.Trimesh) -> tuple[trimesh.Trimesh, np.ndarray, float]:
    """The mesh moved to its bounding-box centre and scaled to unit size, and that (centre,
    size): decompositions are computed and cached in this frame, so the same shape at another
    size or place (the 4/8/12 cm tori) is decomposed once."""
    centre = mesh.bounds.mean(axis=0)
    size = float(mesh.extents.max())
    m = mesh.copy()
    m.apply_translation(-centre)
    m.apply_scale(1.0 / size)
    return m, centre, size


def cache_key(mesh: trimesh.Trimesh, p: DecompositionParams) -> str:
    """Key of the (normalised) mesh's decomposition."""
    h = hashlib.sha256()
    h.update(np.rint(np.asarray(mesh.vertices, dtype=np.float64) * 1e4).astype(np.int64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    h.update(json.dumps(p.__dict__, sort_keys=True).encode())
    return h.hexdigest()


def is_convex(mesh: trimesh.Trimesh, rtol: float = 1e-4) -> bool:
    """Whether a closed mesh is convex: its volume equals its convex hull's (to ``rtol``).

    trimesh's ``is_convex`` tests the angle between adjacent faces against a fixed tolerance,
    so a finely tessellated non-convex mesh (a 300k-vertex scanned torus: neighbouring faces
    nearly coplanar) passes it; the volume test does not depend on the tessellation. An open
    mesh has no volume and counts as non-convex (it is decomposed).
    """
    if not mesh.is_watertight:
        return False
    hull = mesh.convex_hull.volume
    return hull > 0 and abs(hull - abs(mesh.volume)) <= rtol * hull


def decompose(mesh: trimesh.Trimesh, p: DecompositionParams, cache_dir: Path | None
              ) -> tuple[ConvexParts, bool]:
    """(parts in the object frame, from_cache). A convex mesh is its own single part.

    A mesh over ``p.max_input_faces`` faces is decimated to that budget before the solver: CoACD
    took 235 s on a 624k-face scanned torus (1.3 s after simplification, the same 8 parts),
    and its voxel preprocessing keeps no detail finer than 1/``preprocess_resolution`` of the
    object, which the decimation's sub-millimetre error is far below. The cache key is the
    full mesh's.
    """
    if is_convex(mesh):
        return _pack([(mesh.vertices, mesh.faces)]), False
    unit, centre, size = _normalise(mesh)
    key = cache_key(unit, p)
    path = cache_dir / f"{key}.npz" if cache_dir is not None else None
    cached = path is not None and path.is_file()
    if cached:
        with np.load(path) as z:
            parts = ConvexParts(z["vertices"], z["faces"], z["offsets"])
    else:
        parts = _pack(_run(simplify(unit, p.max_input_faces), p))
        if path is not None:
            with atomic_path(path) as tmp:
                with open(tmp, "wb") as fh:
                    np.savez(fh, vertices=parts.vertices, faces=parts.faces,
                             offsets=parts.offsets)
    verts = (parts.vertices.astype(np.float64) * size + centre).astype(np.float32)
    return ConvexParts(verts, parts.faces, parts.offsets), cached
