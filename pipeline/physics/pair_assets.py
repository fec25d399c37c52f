"""The simulator's view of the stores: per hand its physics URDF (convex hulls, valid inertias,
one body per branch), per object its convex parts as one body — built once, cached on disk by
content (``filter.cache``) and in memory for the run."""

from __future__ import annotations

from pathlib import Path

from pipeline.core.errors import InputError
from pipeline.hands.model import load_hand
from pipeline.hands.store import StoredHand, hand_source_folder, read_hand
from pipeline.objects.store import StoredObject, read_object
from pipeline.physics.assets import (
    object_body_parts,
    physics_hand_urdf,
    write_parts_obj,
)
from pipeline.physics.bodies import ObjectBody, PhysicsHand
from pipeline.physics.runner import PairAssets


class PhysicsAssets:
    """Stored hands / objects and their simulator assets, each built at most once.

    Args:
        hands_store, objects_store: the stores (``artifacts/hands.zarr``, ``objects.zarr``).
        hands_dir: the hands folder the hands store was built from (the physics URDF needs the
            hand's meshes); project_root: what the store's relative URDF paths start from.
        cache_dir: where hull OBJ files and physics URDFs are kept by content.
        hull_vertices: cap on the vertices of each convex collision piece.
    """

    def __init__(self, hands_store: Path, objects_store: Path, hands_dir: Path,
                 project_root: Path, cache_dir: Path, hull_vertices: int = 64) -> None:
        self.hands_store, self.objects_store = Path(hands_store), Path(objects_store)
        self.hands_dir, self.project_root = Path(hands_dir), Path(project_root)
        self.cache_dir, self.hull_vertices = Path(cache_dir), hull_vertices
        self._hands: dict[str, StoredHand] = {}
        self._objects: dict[str, StoredObject] = {}
        self._physics_hands: dict[str, PhysicsHand] = {}

    def hand(self, name: str) -> StoredHand:
        if name not in self._hands:
            self._hands[name] = read_hand(self.hands_store, name)
        return self._hands[name]

    def object(self, object_id: str) -> StoredObject:
        if object_id not in self._objects:
            self._objects[object_id] = read_object(self.objects_store, object_id)
        return self._objects[object_id]

    def physics_hand(self, name: str) -> PhysicsHand:
        """The hand's simulator URDFs (from its source folder, checked by content hash)."""
        if name not in self._physics_hands:
            sh = self.hand(name)
            folder = hand_source_folder(sh, self.hands_dir, self.project_root, self.hands_store)
            self._physics_hands[name] = physics_hand_urdf(load_hand(folder, name),
                                                          self.cache_dir, self.hull_vertices)
        return self._physics_hands[name]

    def object_body(self, object_id: str) -> ObjectBody:
        """The object as one rigid body of its convex parts (InputError when it has none)."""
        so = self.object(object_id)
        body = object_body_parts(so.arrays["hull_vertices"][...], so.arrays["hull_faces"][...],
                                 so.arrays["hull_offsets"][...], float(so.attrs["density"]),
                                 self.hull_vertices)
        if body.mass <= 0 or not body.parts:
            raise InputError(f"object {object_id!r} has no collision volume in the objects "
                             "store", path=self.objects_store,
                             fix="check its mesh (somo-data objects build reports it)")
        return body

    def pair(self, hand: str, object_id: str) -> PairAssets:
        """What a worker needs to build the world of one (hand, object) pair."""
        body = self.object_body(object_id)
        return PairAssets(self.physics_hand(hand), body, write_parts_obj(body, self.cache_dir))
