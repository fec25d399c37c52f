"""Held out means held out: the checks between what a model trained on and what it is judged on.

- :func:`check_split_shapes` (``train``): no evaluation object may be a near-duplicate of a
  training object in the unit-ball frame the encoder sees (the same shape at another size gives
  the same object tokens), by :mod:`pipeline.shape.similarity`'s signatures.
- :func:`check_held_out` (``evaluate``): no evaluation object may be among the training objects
  of the checkpoint's lineage (itself and every checkpoint it was fine-tuned from), nor a
  near-duplicate of one of them that is still in the objects store.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from pipeline.core.errors import InputError
from pipeline.grasps.splits import ObjectSplit
from pipeline.objects.store import read_object
from pipeline.shape.similarity import near_duplicates, shape_signature
from pipeline.somo.checkpoint import ModelInfo


def _signatures(objects_store: Path, ids: Sequence[str]) -> dict:
    return {o: shape_signature(*read_object(objects_store, o).mesh()) for o in ids}


def check_split_shapes(split: ObjectSplit, objects_store: Path, *, where: Path | None = None
                       ) -> None:
    """InputError naming the first evaluation object whose unit-ball shape is a near-duplicate
    of a training object's (and that object, and their signature distance)."""
    if not split.evaluate or not split.train:
        return
    hits = near_duplicates(_signatures(objects_store, split.evaluate),
                           _signatures(objects_store, split.train))
    if hits:
        ev, tr, d = hits[0]
        raise InputError(f"evaluation object {ev!r} is the shape of training object {tr!r} "
                         f"at another size (signature distance {d:.3f} in the unit ball): the "
                         "model would see its tokens in training", path=where,
                         fix="hold out the whole shape family (every size of it) in "
                             "train.eval_objects / the split file, or drop one of the two")


def check_held_out(info: ModelInfo, checkpoint: Path, object_ids: Sequence[str],
                   objects_store: Path, *, known: Sequence[str] | None = None) -> None:
    """InputError when an object of ``object_ids`` is a training object of the checkpoint's
    lineage, or a near-duplicate of one that is in the objects store (``known``: its ids;
    default: read from the store by the caller's ids)."""
    lineage = set(info.lineage["train_objects"])
    trained_on = sorted(set(object_ids) & lineage)
    if trained_on:
        raise InputError(f"object(s) {trained_on[:5]} are training objects of the checkpoint "
                         "or of one it was fine-tuned from: their figures would not be an "
                         "evaluation", path=checkpoint,
                         fix="choose held-out objects (train.eval_objects), or pass "
                             "--allow-train-objects")
    present = [o for o in sorted(lineage) if known is None or o in set(known)]
    if not present or not object_ids:
        return
    hits = near_duplicates(_signatures(objects_store, object_ids),
                           _signatures(objects_store, present))
    if hits:
        ev, tr, d = hits[0]
        raise InputError(f"object {ev!r} is the shape of training object {tr!r} at another size "
                         f"(signature distance {d:.3f}): its figures would not be an evaluation",
                         path=checkpoint, fix="evaluate on shapes the model never trained on, "
                                              "or pass --allow-train-objects")
