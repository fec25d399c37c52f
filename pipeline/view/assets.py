"""What the viewer draws with, read once per hand / object and kept: a hand's token-link display
meshes (from the hand folder the hands store was built from, simplified to the display budget as
the report's renders are: :func:`pipeline.report.renders.hand_meshes`), its kinematics and its
stored link surface samples; an object's mesh and signed distance (objects store); a hand's
prior samples (prior store)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import trimesh

from pipeline.core.errors import SchemaError
from pipeline.hands.kinematics import HandKinematics
from pipeline.hands.model import load_hand
from pipeline.hands.prior_store import read_prior
from pipeline.hands.store import hand_source_folder, read_hand
from pipeline.objects.sdf import SDFGrid
from pipeline.objects.store import read_object
from pipeline.report.renders import display_mesh, hand_meshes
from pipeline.store.zarr_groups import open_store
from schemas.objects import OBJECT_GROUP, OBJECTS_STORE


def _arrays(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    return (np.ascontiguousarray(mesh.vertices, dtype=np.float32),
            np.ascontiguousarray(mesh.faces, dtype=np.int32))


@dataclass(frozen=True)
class HandAssets:
    """One hand as drawn. ``link_names`` (L,) its token links; ``meshes`` each link's display
    mesh in its link frame as (vertices (V, 3) float32 m, faces (F, 3) int32), None for a link
    without geometry; ``points`` (L, K, 3) float32 the hands store's surface samples per link,
    link frame, m; ``kin`` float64 kinematics."""

    name: str
    link_names: tuple[str, ...]
    meshes: tuple[tuple[np.ndarray, np.ndarray] | None, ...]
    points: np.ndarray
    kin: HandKinematics

    def link_poses(self, q: np.ndarray, root_pose: np.ndarray) -> np.ndarray:
        """(L, 4, 4) float64 token-link poses in the frame of ``root_pose`` (4, 4) for joints
        ``q`` (J,) as stored (mimic joints as given: the pose the file's numbers describe)."""
        with torch.no_grad():
            return self.kin.link_poses(torch.as_tensor(q, dtype=torch.float64)[None],
                                       torch.as_tensor(root_pose, dtype=torch.float64)[None],
                                       mimic=False)[0].numpy()


@dataclass(frozen=True)
class ObjectAssets:
    """One object as drawn: its display mesh (vertices (V, 3) float32 m, object frame; faces
    (F, 3) int32) and signed distance (positive outside, m)."""

    object_id: str
    vertices: np.ndarray
    faces: np.ndarray
    sdf: SDFGrid


class Assets:
    """Hands and objects of a project, loaded on first use and kept.

    Args:
        hands_store, objects_store: the stores (``hands.store``, ``objects.store``).
        hands_dir: the hands folder (``hands.dir``), where the link meshes are.
        project_root: the project root (the hands store records URDF paths relative to it).
    """

    def __init__(self, *, hands_store: Path, objects_store: Path, hands_dir: Path,
                 project_root: Path) -> None:
        self.hands_store = hands_store
        self.objects_store = objects_store
        self.hands_dir = hands_dir
        self.project_root = project_root
        self._hands: dict[str, HandAssets] = {}
        self._objects: dict[str, ObjectAssets] = {}

    def hand(self, name: str) -> HandAssets:
        if name not in self._hands:
            sh = read_hand(self.hands_store, name)
            folder = hand_source_folder(sh, self.hands_dir, self.project_root, self.hands_store)
            meshes = [None if m is None else _arrays(m)
                      for m in hand_meshes(load_hand(folder, name)).meshes]
            self._hands[name] = HandAssets(
                name, tuple(sh.attrs["link_names"]), tuple(meshes),
                np.asarray(sh.arrays["link_points"][..., :3], dtype=np.float32),
                HandKinematics(sh.kinematic_spec(), dtype=torch.float64))
        return self._hands[name]

    def object(self, object_id: str) -> ObjectAssets:
        if object_id not in self._objects:
            so = read_object(self.objects_store, object_id)
            mesh = trimesh.Trimesh(so.arrays["mesh_vertices"], so.arrays["mesh_faces"],
                                   process=False)
            self._objects[object_id] = ObjectAssets(object_id, *_arrays(display_mesh(mesh)),
                                                    so.sdf())
        return self._objects[object_id]

    def require_objects(self, ids: list[str], path: Path) -> None:
        """SchemaError naming the grasps file ``path`` unless every object is in the store."""
        have = set(open_store(self.objects_store, OBJECTS_STORE, OBJECT_GROUP, "objects",
                              check_groups=False))
        missing = sorted(set(ids) - have)
        if missing:
            raise SchemaError(f"grasps of object(s) {missing[:5]} that the objects store "
                              f"{self.objects_store} does not have", path=path,
                              fix="add their folders to data/objects/ and run `somo-data objects "
                                  "build`, or point --objects-store at the store they came from")


@dataclass(frozen=True)
class PriorSamples:
    """A hand's prior samples: ``poses`` (N, L, 6) ``[t m, axis-angle rad]`` per token link in
    the frame of a root at the origin (random orientation), ``q`` (N, J)."""

    hand: str
    poses: np.ndarray
    q: np.ndarray


def prior_samples(path: Path, hand: HandAssets, content_hash: str) -> PriorSamples:
    """The prior store ``path`` of ``hand``, checked against the hand (link names, the hands
    store's content hash)."""
    poses, q, attrs = read_prior(path)
    if attrs["hand"] != hand.name or list(attrs["link_names"]) != list(hand.link_names):
        raise SchemaError(f"prior of hand {attrs['hand']!r} with links {attrs['link_names'][:3]}"
                          f"…, not of hand {hand.name!r} as the hands store has it", path=path,
                          fix=f"run `somo-data prior --hand {hand.name}`")
    if attrs["hand_content_hash"] != content_hash:
        raise SchemaError(f"prior of an older version of hand {hand.name!r} (content hash "
                          f"{attrs['hand_content_hash'][:12]}…, the store has "
                          f"{content_hash[:12]}…)", path=path,
                          fix=f"run `somo-data prior --hand {hand.name}`")
    return PriorSamples(hand.name, poses.astype(np.float64), q.astype(np.float64))
