"""Headless renders of grasps: the hand's link meshes at a grasp's FK poses and the object mesh,
drawn by pybullet's TinyRenderer in ``p.DIRECT`` (a software rasteriser: no display, no GPU).

The hand is its token links' own meshes (visuals, else collisions — the meshes the hands stage
samples), placed by FK of the grasp (root pose, q), one pybullet visual shape each; the object is
the objects store's mesh. Every mesh handed to pybullet is simplified to at most
:data:`DISPLAY_FACES` faces first (quadric decimation, :mod:`pipeline.geometry.simplify`):
pybullet refuses a visual shape over 131,072 vertices, dense CAD hands and scans exceed that,
and a 240-pixel render shows no finer detail. Colours are RGBA in [0, 1]. The camera looks at the centre of the scene from a
fixed direction at a distance that fits the scene's bounding sphere.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import numpy as np
import torch
import trimesh

from pipeline.geometry.simplify import DISPLAY_FACES, simplify
from pipeline.hands.kinematics import HandKinematics
from pipeline.hands.links import MeshCache, link_mesh
from pipeline.hands.mesh_paths import MeshResolver
from pipeline.hands.model import HandModel

GREY = (0.62, 0.64, 0.68, 1.0)
GREEN = (0.35, 0.72, 0.42, 1.0)        # annotation-free hands (the paper's Fig. 3)
OBJECT = (0.85, 0.62, 0.38, 1.0)


@dataclass(frozen=True)
class HandMeshes:
    """Each token link's mesh in its link frame, simplified for display to at most
    :data:`DISPLAY_FACES` faces (None for links without geometry)."""

    meshes: list[trimesh.Trimesh | None]


def hand_meshes(hand: HandModel) -> HandMeshes:
    """The token links' display meshes of a loaded hand (its URDF folder), link frame, metres."""
    cache = MeshCache(MeshResolver(hand.source.hand_dir, hand.source.urdf_path))
    links = {link.name: link for link in hand.robot.links}
    meshes = [link_mesh(links[n], cache) for n in hand.token_links]
    return HandMeshes([None if m is None else display_mesh(m) for m in meshes])


def display_mesh(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """``mesh`` as rendered: at most :data:`DISPLAY_FACES` faces (unchanged when lighter)."""
    return simplify(mesh, DISPLAY_FACES)


def grasp_link_poses(kin: HandKinematics, q: np.ndarray, root_pose: np.ndarray) -> np.ndarray:
    """(L, 4, 4) float64 token-link poses of a grasp in the object frame: q (J,) canonical
    order, root_pose (4, 4) object frame."""
    with torch.no_grad():
        return kin.link_poses(torch.as_tensor(q, dtype=kin.dtype)[None],
                              torch.as_tensor(root_pose, dtype=kin.dtype)[None])[0].double().numpy()


def posed_hand(meshes: HandMeshes, kin: HandKinematics, q: np.ndarray, root_pose: np.ndarray
               ) -> list[trimesh.Trimesh]:
    """The hand's link meshes at a grasp, object frame (one per link with geometry): q (J,)
    canonical order, root_pose (4, 4) object frame."""
    T = grasp_link_poses(kin, q, root_pose)
    parts = []
    for m, Tl in zip(meshes.meshes, T):
        if m is not None:
            mm = m.copy()
            mm.apply_transform(Tl)
            parts.append(mm)
    return parts


def render_scene(parts: list[tuple[trimesh.Trimesh, tuple[float, float, float, float]]], *,
                 size: int = 320, direction: tuple[float, float, float] = (1.0, -0.8, 0.7)
                 ) -> np.ndarray:
    """(size, size, 3) uint8 image of the meshes (each with its RGBA colour), object frame.

    The camera is on ``direction`` from the scene's centre, at a distance that fits its
    bounding sphere in a 40° field of view; z is up. Meshes over :data:`DISPLAY_FACES` faces
    are simplified first (pass :func:`display_mesh` results to do that once per mesh).
    """
    import pybullet as p

    from pipeline.physics.stability import stdout_to_stderr

    with stdout_to_stderr():
        c = p.connect(p.DIRECT)
    try:
        pts = np.concatenate([m.vertices for m, _ in parts])
        center = (pts.min(0) + pts.max(0)) / 2
        radius = float(np.linalg.norm(pts - center, axis=1).max())
        for mesh, rgba in parts:
            m = display_mesh(mesh)
            vs = p.createVisualShape(p.GEOM_MESH, vertices=m.vertices.tolist(),
                                     indices=m.faces.ravel().astype(int).tolist(),
                                     rgbaColor=list(rgba), physicsClientId=c)
            p.createMultiBody(baseVisualShapeIndex=vs, physicsClientId=c)
        d = np.asarray(direction, np.float64)
        eye = center + d / np.linalg.norm(d) * radius / np.sin(np.radians(20.0)) * 1.05
        view = p.computeViewMatrix(eye.tolist(), center.tolist(), [0, 0, 1], physicsClientId=c)
        proj = p.computeProjectionMatrixFOV(40.0, 1.0, radius * 0.05, radius * 10,
                                            physicsClientId=c)
        w, h, rgb, _, _ = p.getCameraImage(size, size, view, proj,
                                           renderer=p.ER_TINY_RENDERER,
                                           lightDirection=[1.0, -0.5, 2.0], shadow=1,
                                           physicsClientId=c)
        return np.reshape(np.asarray(rgb, np.uint8), (h, w, 4))[..., :3].copy()
    finally:
        with contextlib.suppress(Exception):
            p.disconnect(c)
