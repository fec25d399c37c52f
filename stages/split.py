"""The training / evaluation split of the objects, as ``params.yaml`` gives it (the stages that
train, synthesise for training or pretrain the encoder read it the same way)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pipeline.core.params import param, string_list
from pipeline.grasps.splits import ObjectSplit, split_objects


def object_split(params: dict[str, Any], root: Path, object_ids: list[str]) -> ObjectSplit:
    """The training / evaluation objects among ``object_ids``: ``train.split_file`` when set,
    else every object but ``train.eval_objects`` (:func:`split_objects`; unknown ids are an
    InputError)."""
    split_s = param(params, "train.split_file", str, root=root)
    return split_objects(object_ids,
                         eval_objects=string_list(params, "train.eval_objects", root=root),
                         split_file=root / split_s if split_s else None)
