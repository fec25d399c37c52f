"""Inside / outside of a triangle mesh by the generalised winding number (libigl's
``fast_winding_number``): a point is inside iff ``|w| > 0.5``. Exact for closed meshes, counts
overlapping closed shells as inside (a parity ray test counts their overlap as outside), robust
to holes and face orientation, and bit-for-bit repeatable."""

from __future__ import annotations

import igl
import numpy as np


def inside_mesh(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(P,) bool: is each of ``points`` (P, 3) inside the mesh (V, 3) / (F, 3)? Same frame and
    unit as the mesh."""
    p = np.ascontiguousarray(points, dtype=np.float64)
    if len(p) == 0:
        return np.zeros(0, dtype=bool)
    w = igl.fast_winding_number(np.ascontiguousarray(vertices, dtype=np.float64),
                                np.ascontiguousarray(faces, dtype=np.int64), p)
    return np.abs(w) > 0.5
