"""Damaged model checkpoints: the metadata the evaluation guard relies on is validated on read
(schemas/model.py), so every truncated, byte-flipped or mistyped checkpoint is exit 2 and one
``error:`` line through ``somo-data sample --checkpoint`` — and a library ``SomoError``, never
a ``KeyError`` / ``TypeError`` / ``JSONDecodeError`` — whatever was damaged.

The checkpoint is made here (a small denoiser, its metadata as ``train`` writes it), so the
test needs no trained project; its mutations are seeded.
"""

from __future__ import annotations

import json
import shutil
import struct
from pathlib import Path

import numpy as np
import pytest
from cli import in_project
from safetensors.torch import save_file
from stage_project import REPO

from pipeline.core.errors import SomoError
from pipeline.somo.checkpoint import META_KEY, load_model, read_model_info, save_model
from pipeline.somo.config import DiffusionConfig, TrainConfig, preset
from pipeline.somo.denoiser import SomoDenoiser
from schemas.model import HAND_FIELDS, LINEAGE_FIELDS, META_FIELDS

WRONG = [None, True, 7, 1.5, "text", [], {}, [1, 2], {"a": 1}]


def _meta() -> dict:
    hand = {"links": ["palm", "tip"], "gt": 3, "prior": True, "annotation_free": False,
            "content_hash": "ab" * 32}
    return {"train": TrainConfig().to_dict(), "s_ref": 0.05, "hands": {"h": hand},
            "encoder_digest": "0" * 64, "data_digest": "1" * 64, "sources": {},
            "train_objects": ["a+b"], "eval_objects": ["a+c"], "annotation_free": [],
            "lineage": {"train_objects": ["a+b"], "gt_hands": ["h"], "checkpoints": []},
            "init_from": None, "steps_per_epoch": 10, "device": "cpu"}


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> tuple[Path, SomoDenoiser]:
    d = tmp_path_factory.mktemp("ckpt")
    model = SomoDenoiser(preset("cpu", width=32, layers=1, heads=2, d_link=16, time_embed=16))
    save_model(d / "model.safetensors", model, DiffusionConfig(), _meta())
    return d / "model.safetensors", model


def _with_meta(src: Path, dst: Path, meta_text: str) -> Path:
    """``src``'s tensors with the metadata string replaced (a valid safetensors file)."""
    from safetensors.torch import load_file
    save_file(load_file(str(src)), str(dst), metadata={META_KEY: meta_text})
    return dst


def _full_meta(path: Path) -> dict:
    return json.loads(json.dumps(read_model_info(path).meta))


def mutations(good: Path, out: Path) -> list[Path]:
    """Every damaged variant: wrong JSON types and missing keys at each level, non-object and
    truncated metadata, truncated files, flipped bytes in the header and in the weights."""
    base = _full_meta(good)
    files: list[Path] = []

    def add(name: str, meta: object | str) -> None:
        text = meta if isinstance(meta, str) else json.dumps(meta)
        files.append(_with_meta(good, out / f"{name}.safetensors", text))

    k = 0
    for f in META_FIELDS:
        for v in WRONG:
            m = json.loads(json.dumps(base))
            m[f.name] = v
            add(f"top{k}", m)
            k += 1
        m = json.loads(json.dumps(base))
        m.pop(f.name)
        add(f"top{k}", m)
        k += 1
    for fields, where in ((HAND_FIELDS, ("hands", "h")), (LINEAGE_FIELDS, ("lineage",))):
        for f in fields:
            for v in WRONG:
                m = json.loads(json.dumps(base))
                node = m
                for w in where:
                    node = node[w]
                node[f.name] = v
                add(f"nested{k}", m)
                k += 1
    for v in WRONG:
        m = json.loads(json.dumps(base))
        m["hands"]["h"] = v
        add(f"hand{k}", m)
        m = json.loads(json.dumps(base))
        m["denoiser"] = {**m["denoiser"], "width": v}
        add(f"cfg{k}", m)
        k += 1
    text = json.dumps(base)
    for i, cut in enumerate((1, 10, len(text) // 2, len(text) - 1)):
        add(f"cut{i}", text[:cut])
    for i, v in enumerate(("[]", "3", '"x"', "null", "", "{", "[[[[" * 50)):
        add(f"notobj{i}", v)
    raw = good.read_bytes()
    header = struct.unpack("<Q", raw[:8])[0]
    for i, n in enumerate((0, 4, 8, 20, 8 + header // 2, 8 + header, len(raw) - 1)):
        p = out / f"trunc{i}.safetensors"
        p.write_bytes(raw[:n])
        files.append(p)
    rng = np.random.default_rng(0)
    for i in range(40):
        b = bytearray(raw)
        pos = int(rng.integers(8, 8 + header)) if i < 30 else int(rng.integers(8 + header,
                                                                               len(raw)))
        b[pos] ^= 1 << int(rng.integers(0, 8))
        p = out / f"flip{i}.safetensors"
        p.write_bytes(bytes(b))
        files.append(p)
    return files


def test_every_damaged_checkpoint_is_one_error_line(good, tmp_path):
    src, _ = good
    files = mutations(src, tmp_path)
    assert len(files) >= 200
    shutil.copy(REPO / "params.yaml", tmp_path / "params.yaml")
    metadata_errors = 0
    for f in files:
        try:
            load_model(f)
        except SomoError as e:
            metadata_errors += str(f) in str(e)
        r = in_project(tmp_path, "sample", "--checkpoint", f)
        assert r.exit_code == 2, (f.name, r.exit_code, r.output, r.exception)
        assert r.exception is None or isinstance(r.exception, SystemExit), (f.name, r.exception)
        lines = r.stderr.splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: "), (f.name, r.stderr)
        assert "Traceback" not in r.output
    assert metadata_errors >= 180          # the damage is named on the checkpoint itself


def test_the_undamaged_checkpoint_loads_and_a_field_error_names_the_field(good, tmp_path):
    src, model = good
    loaded, info = load_model(src)
    assert info.lineage["gt_hands"] == ["h"] and info.hands["h"]["gt"] == 3
    meta = _full_meta(src)
    meta["lineage"]["gt_hands"] = "h"
    bad = _with_meta(src, tmp_path / "bad.safetensors", json.dumps(meta))
    with pytest.raises(SomoError, match=r"lineage\.gt_hands .*a list of strings"):
        read_model_info(bad)
    meta = _full_meta(src)
    meta["hands"]["h"].pop("annotation_free")
    bad = _with_meta(src, tmp_path / "bad2.safetensors", json.dumps(meta))
    with pytest.raises(SomoError, match=r"hands\.h\.annotation_free is missing"):
        read_model_info(bad)
