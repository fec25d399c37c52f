"""Everything the ``objects`` stage stores about one object (pure computation, no writing)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.objects.decomposition import ConvexParts, DecompositionParams, decompose
from pipeline.objects.folder import ObjectSource, mesh_hash
from pipeline.objects.mesh import (
    ObjectMesh,
    load_object_mesh,
    surface_sample,
    volume_and_mass,
)
from pipeline.objects.sdf import build_sdf_grid


@dataclass(frozen=True)
class ObjectRecord:
    source: ObjectSource
    mesh: ObjectMesh
    mesh_hash: str
    surface: np.ndarray          # (N, 6) float32
    sdf: np.ndarray              # (R, R, R) float32
    sdf_origin: np.ndarray       # (3,)
    sdf_spacing: float
    parts: ConvexParts
    parts_cached: bool
    volume: float
    volume_exact: bool
    density: float
    mass: float
    n_points: int
    seed: int
    decomposition: DecompositionParams


def compute_object_record(src: ObjectSource, *, n_points: int = 65536, seed: int = 0,
                          density: float = 500.0, sdf_resolution: int = 64,
                          sdf_margin: float = 0.02, decomposition: DecompositionParams =
                          DecompositionParams(), cache_dir: Path | None = None) -> ObjectRecord:
    om = load_object_mesh(src)
    surface = surface_sample(om.mesh, n_points, seed)
    sdf, origin, h = build_sdf_grid(om.mesh, surface, om.watertight, resolution=sdf_resolution,
                                    margin=sdf_margin)
    parts, cached = decompose(om.mesh, decomposition, cache_dir)
    dens = src.density if src.density is not None else density
    vol, mass, exact = volume_and_mass(om, dens)
    return ObjectRecord(src, om, mesh_hash(src), surface, sdf, origin, h, parts, cached, vol,
                        exact, dens, mass, n_points, seed, decomposition)
