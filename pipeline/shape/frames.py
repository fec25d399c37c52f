"""The normalised frame the shape encoder sees: a shape scaled into the unit ball.

One function for every caller (pretraining corpus, link tokens, object tokens), so a link mesh
seen in pretraining and the same link's K points seen by ``embed`` land in the same frame.

``x_unit = (x - center) / scale`` with ``center`` the midpoint of the axis-aligned bounding box
of the points and ``scale`` the largest distance of a point from that centre: every point lies
in the closed unit ball (TripoSG's inputs live in about [-1, 1]³). Rotation is **not**
normalised: links stay in their own link frame, objects in their object frame (pose-aware
tokens, as SOMO uses them).
"""

from __future__ import annotations

import numpy as np

MIN_SCALE = 1e-9  # m; a shape smaller than this is degenerate


def unit_ball_frame(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre and scale of the unit-ball frame of ``points``.

    points: (N, 3) in any length unit (usually m). Returns ``center`` (3,) float64 in the same
    unit and ``scale`` (float, same unit, > 0). Raises ValueError for an empty or degenerate
    (all points equal) cloud.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise ValueError(f"points must be (N, 3) with N > 0, got {p.shape}")
    center = 0.5 * (p.min(axis=0) + p.max(axis=0))
    scale = float(np.linalg.norm(p - center, axis=1).max())
    if not np.isfinite(scale) or scale < MIN_SCALE:
        raise ValueError("the points are degenerate (all in one place) or not finite")
    return center, scale


def to_unit_ball(points_normals: np.ndarray, center: np.ndarray, scale: float) -> np.ndarray:
    """Apply the frame: (N, 6) xyz + unit normals → (N, 6) float32, normals unchanged."""
    out = np.array(points_normals, dtype=np.float32, copy=True)
    out[:, :3] = (out[:, :3] - np.asarray(center, dtype=np.float32)) / np.float32(scale)
    return out
