"""The SOMO model checkpoint's metadata (``model.safetensors``, key ``somo.model``): a JSON
object validated on every read, field by field, so a truncated, hand-edited or mistyped
checkpoint is one :class:`SchemaError` that names the file and the field — never a
``KeyError`` deep inside sampling, and never a guard that reads a missing record as "nothing
to guard".

The record the evaluation guard relies on is ``lineage``: the union, over the checkpoint and
every checkpoint it was fine-tuned from (``train.init_from``), of the objects trained on and
of the hands whose GT grasps were seen. A hand in ``lineage.gt_hands`` is never annotation-free.

Field types are JSON types: ``number`` is an int or a float but not a bool; ``names`` is a
list of strings.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline.core.errors import SchemaError

FORMAT = "somo-model/1"


@dataclass(frozen=True)
class Field:
    name: str
    kind: str                      # str | number | bool | dict | names | str_or_null
    doc: str = ""
    required: bool = True


HAND_FIELDS = (
    Field("links", "names", "token links, the order of the model's tokens for this hand"),
    Field("gt", "number", "GT grasps of this hand in this run"),
    Field("prior", "bool", "the hand was in the prior path"),
    Field("annotation_free", "bool", "no GT of this hand was seen by this model or an ancestor"),
    Field("content_hash", "str", "the hand's content hash in the hands store"),
)
LINEAGE_FIELDS = (
    Field("train_objects", "names", "objects any ancestor (or this run) trained on"),
    Field("gt_hands", "names", "hands whose GT grasps any ancestor (or this run) saw"),
    Field("checkpoints", "names", "sha256 of every checkpoint this one descends from, oldest "
                                  "first"),
)
META_FIELDS = (
    Field("format", "str", f"always {FORMAT!r}"),
    Field("denoiser", "dict", "DenoiserConfig fields"),
    Field("diffusion", "dict", "DiffusionConfig fields"),
    Field("train", "dict", "TrainConfig fields of this run"),
    Field("s_ref", "number", "the prior's reference scale (m), > 0"),
    Field("hands", "dict", "hand → the fields of HAND_FIELDS"),
    Field("encoder_digest", "str", "digest of the encoder the embeddings came from"),
    Field("data_digest", "str", "digest of the training set"),
    Field("train_objects", "names", "objects this run trained on"),
    Field("eval_objects", "names", "objects held out by this run"),
    Field("annotation_free", "names", "hands listed as annotation-free for this run"),
    Field("lineage", "dict", "the fields of LINEAGE_FIELDS"),
    Field("init_from", "str_or_null", "the checkpoint this run fine-tuned, or null"),
    Field("sources", "dict", "what the training set was read from", required=False),
    Field("steps_per_epoch", "number", "GT steps per epoch", required=False),
    Field("device", "str", "where it was trained", required=False),
)


def _ok(kind: str, v: Any) -> bool:
    if kind == "str":
        return isinstance(v, str)
    if kind == "str_or_null":
        return v is None or isinstance(v, str)
    if kind == "number":
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
    if kind == "bool":
        return isinstance(v, bool)
    if kind == "dict":
        return isinstance(v, dict)
    if kind == "names":
        return isinstance(v, list) and all(isinstance(x, str) for x in v)
    raise ValueError(kind)


_KIND_TEXT = {"str": "a string", "str_or_null": "a string or null", "number": "a finite number",
              "bool": "true or false", "dict": "an object", "names": "a list of strings"}


def _check(obj: dict, fields: tuple[Field, ...], where: str, path: Path | None) -> None:
    for f in fields:
        if f.name not in obj:
            if f.required:
                raise SchemaError(f"model metadata field {where}{f.name} is missing", path=path,
                                  fix="retrain with `somo-data train` (the checkpoint is older "
                                      "than this somo-data or was edited)")
            continue
        if not _ok(f.kind, obj[f.name]):
            raise SchemaError(f"model metadata field {where}{f.name} is "
                              f"{type(obj[f.name]).__name__}, expected {_KIND_TEXT[f.kind]}",
                              path=path, fix="retrain with `somo-data train`")


def parse_model_meta(raw: str, path: Path | None = None) -> dict[str, Any]:
    """The checkpoint's metadata JSON, parsed and checked against :data:`META_FIELDS` (hands
    against :data:`HAND_FIELDS`, lineage against :data:`LINEAGE_FIELDS`). SchemaError naming
    ``path`` and the field otherwise."""
    try:
        meta = json.loads(raw)
    except (json.JSONDecodeError, RecursionError) as e:
        raise SchemaError(f"model metadata is not valid JSON ({str(e)[:60]})", path=path,
                          fix="the file is damaged: retrain or restore it") from None
    if not isinstance(meta, dict):
        raise SchemaError(f"model metadata is a JSON {type(meta).__name__}, expected an object",
                          path=path, fix="the file is damaged: retrain or restore it")
    if meta.get("format") != FORMAT:
        raise SchemaError(f"checkpoint format {meta.get('format')!r}, this somo-data reads "
                          f"{FORMAT!r}", path=path, fix="retrain with `somo-data train`")
    _check(meta, META_FIELDS, "", path)
    for h, entry in meta["hands"].items():
        if not isinstance(entry, dict):
            raise SchemaError(f"model metadata field hands.{h} is {type(entry).__name__}, "
                              "expected an object", path=path, fix="retrain with `somo-data train`")
        _check(entry, HAND_FIELDS, f"hands.{h}.", path)
    _check(meta["lineage"], LINEAGE_FIELDS, "lineage.", path)
    if not meta["s_ref"] > 0:
        raise SchemaError(f"model metadata field s_ref is {meta['s_ref']}, expected > 0",
                          path=path, fix="retrain with `somo-data train`")
    return meta
