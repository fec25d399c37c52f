"""What a checkpoint and its ancestors saw: the record behind the train/evaluation guard.

A fine-tune (``train.init_from``) inherits its parent's weights, and with them whatever the
parent learned from: its training objects and the GT grasps of its hands. The lineage is the
union of those over the whole chain of checkpoints (schemas/model.py ``LINEAGE_FIELDS``), so a
model whose grandparent trained on an evaluation object, or saw a hand's GT, cannot pass the
guard or be labelled annotation-free for that hand.
"""

from __future__ import annotations

from collections.abc import Iterable


def run_lineage(train_objects: Iterable[str], gt_hands: Iterable[str],
                parent: dict[str, list[str]] | None = None, parent_sha256: str | None = None
                ) -> dict[str, list[str]]:
    """The lineage of a new checkpoint: this run's training objects and GT hands united with
    ``parent``'s lineage (the checkpoint it was fine-tuned from, whose file digest is
    ``parent_sha256``); sorted lists."""
    p = parent or {"train_objects": [], "gt_hands": [], "checkpoints": []}
    chain = list(p["checkpoints"]) + ([parent_sha256] if parent_sha256 else [])
    return {"train_objects": sorted(set(train_objects) | set(p["train_objects"])),
            "gt_hands": sorted(set(gt_hands) | set(p["gt_hands"])),
            "checkpoints": chain}


def is_annotation_free(hand: str, listed: Iterable[str], lineage: dict[str, list[str]]) -> bool:
    """A hand is annotation-free when it is listed so and no checkpoint of the lineage saw one
    of its GT grasps."""
    return hand in set(listed) and hand not in set(lineage["gt_hands"])
