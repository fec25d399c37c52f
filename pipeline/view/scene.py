"""A grasp (or a prior sample) as a list of scene nodes: what the viewer draws, without a viewer.

Every node is named by a scene path (``/object``, ``/hand/<link>``, ``/predicted/<link>``,
``/contacts/touch``, …), carries its geometry in its own frame and its pose in the **object
frame** (the object mesh's coordinates, m; for a prior sample, the frame of the hand's root at
the origin), and an RGB colour in [0, 1] with an opacity. Nodes:

- ``/object``: the object mesh at identity (translucent with ``object_opacity`` < 1);
- ``/hand/<link>``: each token link with geometry at its FK pose of the stored grasp (q as
  stored, root pose), coloured by the grasp's verdict (:func:`pipeline.view.records.verdict`);
- sampled grasps (files with ``link_pose_pred``): ``/predicted/<link>`` each link's mesh at the
  pose the model predicted, translucent, and ``/predicted/offsets``, a segment per link from its
  predicted origin to where IK put it;
- ``/contacts/touch`` and ``/contacts/penetration``: the hands store's link surface samples at
  the grasp whose signed distance to the object is within ``contact_tolerance`` outside, or
  below zero (inside the object) — present when there are such points;
- filtered grasps with ``settled``: ``/settled/<link>`` the hand where the stability test left it
  relative to the object, translucent.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from pipeline.geometry.rotations import vec_to_pose
from pipeline.geometry.transforms import transform_link_points
from pipeline.view.assets import HandAssets, ObjectAssets
from pipeline.view.records import (
    DISPLACEMENT,
    IK_FAILURE,
    PENETRATION,
    SIM_ERROR,
    STABLE,
    UNTESTED,
    GraspRecord,
    verdict,
)

RGB = tuple[float, float, float]

VERDICT_COLORS: dict[str, RGB] = {
    STABLE: (0.30, 0.69, 0.31),
    PENETRATION: (0.86, 0.20, 0.18),
    DISPLACEMENT: (0.96, 0.58, 0.12),
    IK_FAILURE: (0.56, 0.27, 0.68),
    SIM_ERROR: (0.35, 0.35, 0.38),
    UNTESTED: (0.62, 0.64, 0.68),
}
OBJECT_COLOR: RGB = (0.85, 0.62, 0.38)
PREDICTED_COLOR: RGB = (0.20, 0.55, 0.95)
SETTLED_COLOR: RGB = (0.55, 0.55, 0.60)
TOUCH_COLOR: RGB = (0.10, 0.45, 0.95)
PENETRATION_COLOR: RGB = (0.90, 0.05, 0.05)
PRIOR_COLOR: RGB = (0.35, 0.72, 0.42)
TRANSLUCENT = 0.35


@dataclass(frozen=True)
class MeshNode:
    """A mesh: ``vertices`` (V, 3) float32 m and ``faces`` (F, 3) int32 in the node's frame,
    ``pose`` (4, 4) float64 that frame in the scene's (object) frame."""

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    pose: np.ndarray
    color: RGB
    opacity: float = 1.0


@dataclass(frozen=True)
class PointsNode:
    """Points (N, 3) float32 in the object frame, m; ``size`` m."""

    name: str
    points: np.ndarray
    color: RGB
    size: float = 0.0015


@dataclass(frozen=True)
class SegmentsNode:
    """Line segments (N, 2, 3) float32 in the object frame, m."""

    name: str
    points: np.ndarray
    color: RGB


Node = MeshNode | PointsNode | SegmentsNode


@dataclass(frozen=True)
class SceneOptions:
    """What to draw beside the hand and the object. Tolerances in m."""

    predicted: bool = True
    contacts: bool = True
    settled: bool = False
    contact_tolerance: float = 0.002
    penetration_tolerance: float = 0.005
    object_opacity: float = 1.0            # < 1: see the penetration points inside the object


def node_name(link: str) -> str:
    """A link name as one scene-path component (no ``/``, no spaces)."""
    return "".join(c if c.isalnum() or c in "_-." else "_" for c in link) or "_"


def link_nodes(prefix: str, hand: HandAssets, poses: np.ndarray, color: RGB,
               opacity: float = 1.0) -> list[MeshNode]:
    """``prefix/<link>`` for every token link with geometry at ``poses`` (L, 4, 4)."""
    out = []
    for name, mesh, T in zip(hand.link_names, hand.meshes, poses):
        if mesh is not None:
            out.append(MeshNode(f"{prefix}/{node_name(name)}", mesh[0], mesh[1],
                                np.asarray(T, np.float64), color, opacity))
    return out


def object_node(obj: ObjectAssets, opacity: float = 1.0) -> MeshNode:
    return MeshNode("/object", obj.vertices, obj.faces, np.eye(4), OBJECT_COLOR, opacity)


def contact_points(hand: HandAssets, obj: ObjectAssets, poses: np.ndarray,
                   tolerance: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The hand's surface samples at link poses ``poses`` (L, 4, 4), object frame, against the
    object's signed distance: (touching (n, 3): 0 ≤ sdf ≤ ``tolerance``; inside (m, 3): sdf < 0;
    sdf (L·K,) m of every sample)."""
    with torch.no_grad():
        pts = transform_link_points(torch.as_tensor(poses, dtype=torch.float32)[None],
                                    torch.as_tensor(hand.points))[0].reshape(-1, 3)
        d = obj.sdf(pts).numpy()
    p = pts.numpy()
    return p[(d >= 0) & (d <= tolerance)], p[d < 0], d


def grasp_nodes(rec: GraspRecord, hand: HandAssets, obj: ObjectAssets,
                options: SceneOptions | None = None) -> list[Node]:
    """The nodes of one grasp (module docstring), object frame; ``options`` None: the
    defaults."""
    options = options or SceneOptions()
    poses = hand.link_poses(rec.q, rec.root_pose)
    color = VERDICT_COLORS[verdict(rec, options.penetration_tolerance)]
    nodes: list[Node] = [object_node(obj, options.object_opacity)]
    nodes += link_nodes("/hand", hand, poses, color)
    if options.predicted and rec.link_pose_pred is not None:
        pred = vec_to_pose(torch.as_tensor(rec.link_pose_pred, dtype=torch.float64)).numpy()
        nodes += link_nodes("/predicted", hand, pred, PREDICTED_COLOR, TRANSLUCENT)
        seg = np.stack([pred[:, :3, 3], poses[:, :3, 3]], axis=1).astype(np.float32)
        nodes.append(SegmentsNode("/predicted/offsets", seg, PREDICTED_COLOR))
    if options.contacts:
        touch, inside, _ = contact_points(hand, obj, poses, options.contact_tolerance)
        if len(touch):
            nodes.append(PointsNode("/contacts/touch", touch.astype(np.float32), TOUCH_COLOR))
        if len(inside):
            nodes.append(PointsNode("/contacts/penetration", inside.astype(np.float32),
                                    PENETRATION_COLOR, size=0.002))
    if options.settled and rec.q_settled is not None and rec.root_pose_settled is not None:
        settled = hand.link_poses(rec.q_settled, rec.root_pose_settled)
        nodes += link_nodes("/settled", hand, settled, SETTLED_COLOR, TRANSLUCENT)
    return nodes


def prior_nodes(poses: np.ndarray, hand: HandAssets) -> list[Node]:
    """One prior sample: ``/prior/<link>`` each token link at ``poses`` (L, 6) ``[t m,
    axis-angle rad]`` (the frame of the hand's root at the origin)."""
    T = vec_to_pose(torch.as_tensor(poses, dtype=torch.float64)).numpy()
    return list(link_nodes("/prior", hand, T, PRIOR_COLOR))


def node_bounds(nodes: list[Node]) -> np.ndarray:
    """(2, 3) axis-aligned bounds of every node's geometry in the scene frame, m."""
    pts = []
    for n in nodes:
        if isinstance(n, MeshNode):
            pts.append(n.vertices.astype(np.float64) @ n.pose[:3, :3].T + n.pose[:3, 3])
        elif isinstance(n, PointsNode):
            pts.append(n.points)
        else:
            pts.append(n.points.reshape(-1, 3))
    allp = np.concatenate([p for p in pts if len(p)]) if any(len(p) for p in pts) \
        else np.zeros((1, 3))
    return np.stack([allp.min(0), allp.max(0)])
