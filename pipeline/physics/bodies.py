"""What the stability test's simulator needs about a hand and an object: plain records, written by
:mod:`pipeline.physics.assets` and read by the simulation workers (which import only this module,
numpy and pybullet, so a worker starts without loading the mesh libraries)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class PhysicsHand:
    """A written simulator hand. ``urdf``: the whole hand as one URDF; ``bodies``: the URDFs the
    stability test loads, one per branch (:func:`pipeline.physics.assets.weld_branches`);
    ``joint_names``: the hand's moving joints; ``reach``: m, an upper bound of the distance of any collision point from the root frame's
    origin over every joint configuration (sum of joint offsets and prismatic travel along
    each chain + the link's own extent)."""

    urdf: Path
    joint_names: tuple[str, ...]
    reach: float
    bodies: tuple[Path, ...] = ()     # () = load ``urdf`` as one body


@dataclass(frozen=True)
class ObjectBody:
    """An object for the simulator, object frame.

    ``parts`` / ``faces``: per convex piece its collision hull (vertices (V_i, 3) m, at most the
    cap given to :func:`pipeline.physics.assets.object_body_parts`, and triangles); ``mass``
    kg (of the full pieces); ``com`` (3,) m;
    ``inertia_diagonal`` (3,) kg·m² and ``inertia_rotation`` (3, 3): principal axes as columns
    (inertia = R diag R^T about the COM).
    """

    parts: tuple[np.ndarray, ...]
    faces: tuple[np.ndarray, ...]
    mass: float
    com: np.ndarray
    inertia_diagonal: np.ndarray
    inertia_rotation: np.ndarray

    @property
    def radius(self) -> float:
        """m, largest distance of a collision vertex from the centre of mass."""
        return max(float(np.linalg.norm(v - self.com, axis=1).max()) for v in self.parts)
