"""Held out means held out: the training set, the split, the lineage guard of ``evaluate``.

On the small SOMO project (tests/somo_project.py) whose filter output is extended with stable
GT of both kinds the training set must drop: grasps of the jaw on the held-out sphere and
grasps of the annotation-free three-finger hand on the training box. Each check has its
control (the same data with the filter switched off by the parameters keeps those grasps), so a
dataset that stopped dropping them fails here.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import yaml
from cli import assert_ok, assert_one_error, in_project
from somo_project import (
    BOX,
    CYL,
    JAW,
    ROOT_T,
    SPHERE,
    THREE,
    build_somo_project,
    set_params,
)
from stage_project import build_project

from pipeline.grasps.splits import ObjectSplit, split_objects
from pipeline.grasps.store import read_grasps, write_grasps
from pipeline.grasps.table import grasp_table, hand_meta
from pipeline.hands.store import read_hand
from pipeline.somo.checkpoint import read_model_info, save_model
from pipeline.somo.dataset import build_training_set
from pipeline.somo.denoiser import SomoDenoiser

ALL = "artifacts/filter/grasps_all.parquet"
N_EXTRA = 3


@pytest.fixture(scope="module")
def project(tmp_path_factory) -> Path:
    root = build_somo_project(tmp_path_factory.mktemp("heldout") / "proj")
    a = root / "artifacts"
    jaw, three = (read_hand(a / "hands.zarr", h) for h in (JAW, THREE))
    T = np.tile(np.eye(4), (N_EXTRA, 1, 1))
    T[:, :3, 3] = ROOT_T + np.array([[0.0, 0.0, 0.001 * i] for i in range(N_EXTRA)])
    spec = three.kinematic_spec()
    q3 = np.tile(spec.lower + 0.3 * (spec.upper - spec.lower), (N_EXTRA, 1))
    T3 = T.copy()
    T3[:, 2, 3] = -0.09
    extra = pa.concat_tables([
        grasp_table(JAW, SPHERE, T, np.full((N_EXTRA, 2), 0.0175), source="test",
                    source_format="synth", version="test"),
        grasp_table(THREE, BOX, T3, q3, source="test", source_format="synth", version="test")])
    metas = {JAW: hand_meta(jaw), THREE: hand_meta(three)}
    write_grasps(extra, a / "extra.parquet", metas)
    assert_ok(in_project(root, "filter", "--grasps", a / "extra.parquet", "--out",
                         "artifacts/extra_filtered.parquet"))
    t, _ = read_grasps(a / "extra_filtered.parquet")
    # their verdicts do not matter here: each stands for a stable grasp of its kind
    i = t.column_names.index("stable")
    t = t.set_column(i, t.schema.field(i), pa.array([True] * t.num_rows))
    base, _ = read_grasps(a / "filter" / "grasps.parquet")
    write_grasps(pa.concat_tables([base, t.select(base.column_names)]), root / ALL, metas)
    return root


def _counts(root: Path, *, eval_objects, annotation_free) -> dict:
    a = root / "artifacts"
    split = split_objects([BOX, CYL, SPHERE], eval_objects=eval_objects)
    return build_training_set(grasps=root / ALL, hands_store=a / "hands.zarr",
                              embed_dir=a / "embed", prior_dir=a / "prior", split=split,
                              annotation_free=annotation_free, prior_hands=None).counts()


def test_dataset_drops_gt_of_annotation_free_hands_and_evaluation_objects(project):
    t = pq.read_table(project / ALL)
    stable = np.asarray(t.column("stable").to_pylist())
    hand = np.asarray(t.column("hand").to_pylist())
    obj = np.asarray(t.column("object").to_pylist())
    jaw_box = int((stable & (hand == JAW) & (obj == BOX)).sum())
    assert jaw_box >= 4
    assert int((stable & (hand == JAW) & (obj == SPHERE)).sum()) == N_EXTRA
    assert int((stable & (hand == THREE)).sum()) == N_EXTRA
    c = _counts(project, eval_objects=[SPHERE], annotation_free=[THREE])
    assert c[JAW]["gt"] == jaw_box              # the held-out sphere's grasps are not GT
    assert c[THREE]["gt"] == 0                  # nor are the annotation-free hand's
    # controls: the same file with nothing held out / no annotation-free hand keeps them
    c = _counts(project, eval_objects=[], annotation_free=[THREE])
    assert c[JAW]["gt"] == jaw_box + N_EXTRA and c[THREE]["gt"] == 0
    c = _counts(project, eval_objects=[SPHERE], annotation_free=[])
    assert c[JAW]["gt"] == jaw_box and c[THREE]["gt"] == N_EXTRA


def test_a_split_file_run_trains_on_its_train_list_and_evaluates_its_validate_list(project):
    split = project / "split.json"
    split.write_text(json.dumps({"train": [BOX], "validate": [SPHERE]}))    # CYL unused
    set_params(project, split_file="split.json", grasps=ALL, annotation_free=[THREE])
    try:
        out = assert_ok(in_project(project, "train", "--out-dir", "artifacts/train_split"))
        assert "on 1 training objects (1 held out)" in out
        info = read_model_info(project / "artifacts" / "train_split" / "model.safetensors")
        assert info.meta["train_objects"] == [BOX] and info.meta["eval_objects"] == [SPHERE]
        assert info.lineage["train_objects"] == [BOX]
        assert info.lineage["gt_hands"] == [JAW] and info.hands[THREE]["annotation_free"]
        assert info.hands[JAW]["gt"] == _counts(project, eval_objects=[SPHERE, CYL],
                                                annotation_free=[THREE])[JAW]["gt"]
        # an object in both lists is refused with the file named
        split.write_text(json.dumps({"train": [BOX, SPHERE], "validate": [SPHERE]}))
        assert_one_error(in_project(project, "train", "--out-dir", "artifacts/x"), "split.json")
    finally:
        set_params(project)


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_lineage_passes_through_init_from(project):
    a = project / "artifacts"
    set_params(project, grasps=ALL, annotation_free=[])          # the parent sees THREE's GT
    assert_ok(in_project(project, "train", "--out-dir", "artifacts/parent"))
    parent = a / "parent" / "model.safetensors"
    p_info = read_model_info(parent)
    assert p_info.lineage["gt_hands"] == [JAW, THREE]
    assert p_info.lineage["train_objects"] == [BOX, CYL] and p_info.lineage["checkpoints"] == []
    # the child lists THREE annotation-free: it never can be again
    set_params(project, grasps=ALL, annotation_free=[THREE], init_from=str(parent))
    r = in_project(project, "train", "--out-dir", "artifacts/child")
    assert_ok(r)
    warnings = [ln for ln in r.stderr.splitlines() if ln.startswith("warning:")]
    assert len(warnings) == 1 and THREE in warnings[0]
    info = read_model_info(a / "child" / "model.safetensors")
    assert info.hands[THREE]["gt"] == 0 and not info.hands[THREE]["annotation_free"]
    assert info.lineage["gt_hands"] == [JAW, THREE]
    assert info.lineage["checkpoints"] == [_sha(parent)]
    # a fine-tune held out on an object its parent trained on is refused, naming both
    set_params(project, grasps=ALL, init_from=str(parent), eval_objects=[CYL])
    line = assert_one_error(in_project(project, "train", "--out-dir", "artifacts/bad"), parent)
    assert CYL in line
    set_params(project)


def _rewrite(src: Path, dst: Path, **changes) -> Path:
    """A copy of checkpoint ``src`` with metadata fields replaced (None: deleted)."""
    info = read_model_info(src)
    meta = {k: v for k, v in info.meta.items() if k not in ("format", "denoiser", "diffusion")}
    for k, v in changes.items():
        if v is None:
            meta.pop(k)
        else:
            meta[k] = v
    save_model(dst, SomoDenoiser(info.denoiser), info.diffusion, meta)
    return dst


def test_evaluate_checks_the_lineage_of_both_checkpoints(project):
    set_params(project)
    a = project / "artifacts"
    assert_ok(in_project(project, "train"))
    assert_ok(in_project(project, "train", "--prior-weight", "0", "--out-dir",
                         "artifacts/train_noprior"))
    main = a / "train" / "model.safetensors"
    lin = read_model_info(main).lineage
    # a checkpoint whose lineage trained on the evaluation object
    bad = _rewrite(main, a / "lineage_sphere.safetensors",
                   lineage={**lin, "train_objects": sorted(lin["train_objects"] + [SPHERE])})
    line = assert_one_error(in_project(project, "evaluate", "--checkpoint", bad), bad)
    assert SPHERE in line and "--allow-train-objects" in line
    # a checkpoint without the record
    old = _rewrite(main, a / "no_lineage.safetensors", lineage=None)
    assert "lineage" in assert_one_error(in_project(project, "evaluate", "--checkpoint", old),
                                         old)
    # the no-prior checkpoint is checked too: its objects, and the annotation-free hands' GT
    noprior = a / "train_noprior" / "model.safetensors"
    np_lin = read_model_info(noprior).lineage
    shutil.copy(noprior, a / "noprior_ok.safetensors")
    try:
        _rewrite(a / "noprior_ok.safetensors", noprior,
                 lineage={**np_lin, "gt_hands": sorted(np_lin["gt_hands"] + [THREE])})
        assert THREE in assert_one_error(in_project(project, "evaluate"), noprior)
        _rewrite(a / "noprior_ok.safetensors", noprior,
                 lineage={**np_lin, "train_objects": sorted(np_lin["train_objects"] + [SPHERE])})
        assert SPHERE in assert_one_error(in_project(project, "evaluate"), noprior)
    finally:
        shutil.copy(a / "noprior_ok.safetensors", noprior)


def test_train_refuses_an_evaluation_object_of_a_training_shape(tmp_path):
    """box_8cm is box_4cm at twice the size: the same unit-ball shape, the same tokens."""
    p = yaml.safe_load((Path(__file__).resolve().parents[1] / "params.yaml").read_text())
    p["train"].update(eval_objects=["somo+box_8cm"], annotation_free=[])
    root = build_project(tmp_path / "proj", params=yaml.safe_dump(p), hands=[JAW],
                         objects=["somo/box_4cm", "somo/box_8cm", "somo/sphere_4cm"],
                         n_points=64, object_points=2048)
    line = assert_one_error(in_project(root, "train"), "params.yaml")
    assert "somo+box_8cm" in line and "somo+box_4cm" in line and "family" in line
    # the library check, both ways round, and a split of distinct shapes passes
    from pipeline.core.errors import InputError
    from pipeline.somo.heldout import check_split_shapes
    store = root / "artifacts" / "objects.zarr"
    with pytest.raises(InputError, match="somo\\+box_8cm"):
        check_split_shapes(ObjectSplit(("somo+box_8cm", "somo+sphere_4cm"), ("somo+box_4cm",)),
                           store)
    check_split_shapes(ObjectSplit(("somo+box_4cm", "somo+box_8cm"), ("somo+sphere_4cm",)),
                       store)
