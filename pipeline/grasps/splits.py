"""Split files (``{"train": [...], "validate": [...]}`` lists of object names → object → split)
and the training / evaluation split of the objects store they define."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from pipeline.core.errors import InputError
from pipeline.core.params import param, string_list
from schemas.grasps import SPLITS


def read_split(path: Path) -> dict[str, str]:
    """``{"train": [...], "validate": [...]}`` → object → split (InputError when malformed)."""
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError("split file does not exist", path=path,
                         fix="pass --split FILE.json or set grasps.split in params.yaml") from None
    except json.JSONDecodeError as e:
        raise InputError(f"not valid JSON ({e.msg})", path=path, line=e.lineno,
                         fix="fix the JSON syntax") from None
    allowed = [s for s in SPLITS if s != "unassigned"]
    if not isinstance(data, dict) or not set(data) <= set(allowed) or not all(
            isinstance(v, list) and all(isinstance(o, str) for o in v) for v in data.values()):
        raise InputError(f"must be an object with lists of object names under {allowed}",
                         path=path, fix='write {"train": ["ycb+pear", ...], "validate": [...]}')
    out: dict[str, str] = {}
    for split, names in data.items():
        for o in names:
            if out.setdefault(o, split) != split:
                raise InputError(f"object {o!r} is in both {out[o]!r} and {split!r}", path=path,
                                 fix="list every object in one split only")
    return out


@dataclass(frozen=True)
class ObjectSplit:
    """Training and evaluation objects (object ids ``dataset+name``)."""

    train: tuple[str, ...]
    evaluate: tuple[str, ...]


def split_objects(object_ids: list[str], *, eval_objects: list[str] | None = None,
                  split_file: Path | None = None) -> ObjectSplit:
    """Which objects train and which are held out for evaluation.

    Either a split file (``{"train": [...], "validate": [...]}``, the grasps split format: its
    ``validate`` objects evaluate, its ``train`` objects train, others are unused) or a list of
    evaluation objects (every other object trains). Unknown ids are an InputError.
    """
    known = set(object_ids)
    if split_file is not None:
        split = read_split(split_file)
        unknown = sorted(set(split) - known)
        if unknown:
            raise InputError(f"split objects {unknown[:5]} are not in the objects store",
                             path=split_file, fix="list objects of artifacts/objects.parquet")
        train = [o for o in object_ids if split.get(o) == "train"]
        ev = [o for o in object_ids if split.get(o) == "validate"]
    else:
        ev = list(eval_objects or [])
        unknown = sorted(set(ev) - known)
        if unknown:
            raise InputError(f"train.eval_objects {unknown[:5]} are not in the objects store",
                             fix="list object ids of artifacts/objects.parquet")
        train = [o for o in object_ids if o not in set(ev)]
    return ObjectSplit(tuple(train), tuple(ev))


def split_of_params(params: dict, root: Path, object_ids: list[str]) -> ObjectSplit:
    """The split ``params.yaml`` gives for ``object_ids``: ``train.split_file`` (relative to
    the project ``root``) when set, else every object but ``train.eval_objects``."""
    split_s = param(params, "train.split_file", str, root=root)
    return split_objects(object_ids,
                         eval_objects=string_list(params, "train.eval_objects", root=root),
                         split_file=root / split_s if split_s else None)
