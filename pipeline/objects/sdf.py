"""Signed distance to an object: a dense grid, queried differentiably in torch.

Convention: **positive outside, negative inside** (metres, object frame).

Building (:func:`build_sdf_grid`), from the object's dense oriented surface samples:

1. *Surface voxels*: grid points within one step of a sample.
2. *Inside*: the generalised winding number (``igl.fast_winding_number``, inside iff
   ``|w| > 0.5``) for watertight meshes — exact for them and deterministic, where trimesh's
   embree ray test (``contains``) changed 8-10 k of 200 k answers between two calls on the same
   mesh and counted the overlap of two closed shells as outside (a union of convex pieces such
   as pybullet's teddy: 22 k of its 64³ grid points); otherwise
   the grid points not reachable from the grid border without crossing surface voxels (a flood
   fill, robust to holes smaller than a voxel).
3. *Magnitude*: the Euclidean distance transform to the surface voxels (``scipy.ndimage``),
   refined within three steps of the surface by the point-to-plane distance to the nearest
   sample's tangent plane (a KD-tree query, only for those points: far-field KD queries are
   pathologically slow inside hollow shapes). Near the surface the sign of the refined value
   follows the inside test.

Querying (:class:`SDFGrid`): trilinear interpolation (``torch.nn.functional.grid_sample``),
differentiable in the query points, on CPU or CUDA; outside the grid the distance to the grid's
box is added, so the value keeps growing away from the object.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import trimesh
from scipy import ndimage
from scipy.spatial import cKDTree

from pipeline.geometry.winding import inside_mesh


def grid_axes(bounds: np.ndarray, resolution: int, margin: float) -> tuple[np.ndarray, float]:
    """(origin (3,), spacing): a cubic-voxel grid of ``resolution`` points along the longest
    side of ``bounds`` (2, 3) grown by ``margin`` m on every side."""
    lo, hi = bounds[0] - margin, bounds[1] + margin
    spacing = float((hi - lo).max() / (resolution - 1))
    return lo.astype(np.float64), spacing


def build_sdf_grid(mesh: trimesh.Trimesh, surface: np.ndarray, watertight: bool, *,
                   resolution: int = 64, margin: float = 0.02) -> tuple[np.ndarray, np.ndarray,
                                                                          float]:
    """values (R, R, R) float32 indexed [x, y, z], origin (3,) m, spacing m.

    surface: (N, 6) oriented samples of ``mesh`` (points, outward normals).
    """
    R = resolution
    origin, h = grid_axes(mesh.bounds, R, margin)
    ax = [origin[i] + h * np.arange(R) for i in range(3)]
    g = np.stack(np.meshgrid(*ax, indexing="ij"), axis=-1).reshape(-1, 3)
    # 1. surface voxels
    ijk = np.clip(np.rint((surface[:, :3] - origin) / h).astype(np.int64), 0, R - 1)
    surf = np.zeros((R, R, R), dtype=bool)
    surf[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = True
    surf = ndimage.binary_dilation(surf, iterations=1)
    # 2. inside
    if watertight:
        inside = inside_mesh(mesh.vertices, mesh.faces, g).reshape(R, R, R)
    else:
        labels, _ = ndimage.label(~surf)
        border = np.unique(np.concatenate([labels[[0, -1]].ravel(), labels[:, [0, -1]].ravel(),
                                           labels[:, :, [0, -1]].ravel()]))
        outside = np.isin(labels, border[border > 0])
        inside = ~outside & ~surf
    # 3. magnitude: distance transform, refined near the surface
    mag = ndimage.distance_transform_edt(~surf) * h + h
    near = (mag < 4.0 * h).reshape(-1)
    tree = cKDTree(surface[:, :3])
    d, idx = tree.query(g[near], k=1)
    plane = np.einsum("ij,ij->i", g[near] - surface[idx, :3], surface[idx, 3:])
    mag = mag.reshape(-1)
    mag[near] = np.where(d < 2.0 * h, np.abs(plane), d)
    inside = inside.reshape(-1)
    if not watertight:  # near the surface, the tangent plane knows the side better
        inside[near] = plane < 0
    vals = np.where(inside, -mag, mag).astype(np.float32)
    return vals.reshape(R, R, R), origin, h


@dataclass
class SDFGrid:
    """values: (R, R, R) [x, y, z] metres; origin: (3,) m (grid point [0, 0, 0]); spacing m."""

    values: torch.Tensor
    origin: torch.Tensor
    spacing: float

    @classmethod
    def from_numpy(cls, values: np.ndarray, origin: np.ndarray, spacing: float, *,
                   device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32
                   ) -> "SDFGrid":
        return cls(torch.as_tensor(values, dtype=dtype, device=device),
                   torch.as_tensor(origin, dtype=dtype, device=device), float(spacing))

    def __call__(self, points: torch.Tensor) -> torch.Tensor:
        """points: (..., 3) object frame, m → signed distance (...,), m. Differentiable."""
        shape = points.shape[:-1]
        p = points.reshape(-1, 3)
        R = torch.tensor(self.values.shape, dtype=p.dtype, device=p.device)
        extent = (R - 1) * self.spacing
        rel = p - self.origin
        clamped = torch.minimum(torch.maximum(rel, torch.zeros_like(rel)), extent)
        outside = (rel - clamped).norm(dim=-1)                        # distance to the grid box
        # grid_sample wants (x, y, z) → (W, H, D) order and coordinates in [-1, 1]
        u = clamped / extent * 2 - 1
        grid = u[:, [2, 1, 0]].reshape(1, -1, 1, 1, 3)
        vol = self.values[None, None]                                  # (1, 1, X, Y, Z)
        v = torch.nn.functional.grid_sample(vol, grid.to(vol.dtype), mode="bilinear",
                                            padding_mode="border", align_corners=True)
        return (v.reshape(-1).to(p.dtype) + outside).reshape(shape)
