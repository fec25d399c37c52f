"""Farthest-point sampling of point sets (numpy; the shape encoder's batched torch version lives
with the encoder, :func:`pipeline.shape.encoder.select_queries`)."""

from __future__ import annotations

import numpy as np


def farthest_point_indices(points: np.ndarray, k: int) -> np.ndarray:
    """Farthest-point sampling. points: (N, 3) → (min(k, N),) int64 indices, deterministic:
    starts from the point farthest from the centroid, then repeatedly takes the point farthest
    from those chosen."""
    n = len(points)
    if k >= n:
        return np.arange(n)
    out = np.empty(k, dtype=np.int64)
    out[0] = int(np.argmax(((points - points.mean(0)) ** 2).sum(1)))
    d = ((points - points[out[0]]) ** 2).sum(1)
    for i in range(1, k):
        out[i] = int(np.argmax(d))
        d = np.minimum(d, ((points - points[out[i]]) ** 2).sum(1))
    return out
