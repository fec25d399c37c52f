"""SOMO's training examples, trainer and sampler through the real stages, on a small real project:
the generated jaw gripper's grasps of a 4 cm box simulated by the filter (the GT path), the
generated three-finger hand in the prior path only (annotation-free), real prior stores and
embeddings.

The shape encoder here is a tiny *random-initialised* checkpoint: what these tests check is the
mechanics (normalisation, padding, determinism, resume, the output file, bad input), which do not
depend on the encoder's training. What the model learns is measured by ``bench/somo.py``.
"""

from __future__ import annotations

import math
import signal
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from cli import assert_ok, assert_one_error, in_project
from processes import cli_process
from safetensors.torch import load_file
from scipy.spatial.transform import Rotation
from somo_project import (
    BOX,
    CYL,
    JAW,
    SPHERE,
    THREE,
    build_somo_project,
    set_params,
    somo_params,
)

from pipeline.grasps.splits import split_objects
from pipeline.grasps.store import read_grasps
from pipeline.hands.kinematics import HandKinematics
from pipeline.hands.prior_store import read_prior
from pipeline.hands.store import read_hand
from pipeline.shape.embedding_store import read_object_embedding
from pipeline.somo.dataset import (
    ROTATION_SCALE,
    build_training_set,
    draw_batch,
)
from schemas.grasps import SAMPLE_COLUMN_NAMES


@pytest.fixture(scope="module")
def project(tmp_path_factory) -> Path:
    return build_somo_project(tmp_path_factory.mktemp("somo") / "proj")


def _data(root: Path):
    a = root / "artifacts"
    split = split_objects([BOX, CYL, SPHERE], eval_objects=[SPHERE])
    return build_training_set(grasps=a / "filter" / "grasps.parquet", hands_store=a / "hands.zarr",
                              embed_dir=a / "embed", prior_dir=a / "prior", split=split,
                              annotation_free=[THREE], prior_hands=None)


# --------------------------------------------------------------------------- examples


def test_examples_are_normalised_by_the_conditioning_point_set(project):
    data = _data(project)
    assert data.hand_names == [JAW, THREE]
    counts = data.counts()
    stable = pq.read_table(project / "artifacts" / "filter" / "grasps.parquet").column(
        "stable").to_pylist().count(True)
    assert counts[JAW]["gt"] == stable and counts[THREE]["gt"] == 0     # annotation-free
    assert counts[JAW]["prior"] == 600 and counts[THREE]["prior"] == 600
    # s_ref = the median s_O of the training objects (box and cylinder, not the held-out sphere)
    scales = [o.scale[0] for o in data.objects]
    assert [o.object_id for o in data.objects] == [BOX, CYL]
    assert data.s_ref == pytest.approx(float(np.median(scales)))
    # every object offers the full cloud + the embed stage's seeded subsets
    emb = read_object_embedding(project / "artifacts" / "embed" / "objects" / f"{BOX}.zarr")
    assert emb.arrays["subset_tokens"].shape == (2, 16, 64)
    assert data.objects[0].tokens.shape == (3, 16, 64)
    # a GT example: FK of the stored grasp, then (t − c)/s and r/π with its token set's frame
    sh = read_hand(project / "artifacts" / "hands.zarr", JAW)
    kin = HandKinematics(sh.kinematic_spec(), dtype=torch.float64)
    table, _ = read_grasps(project / "artifacts" / "filter" / "grasps.parquet")
    row = table.filter(table.column("stable")).slice(0, 1)
    T = np.eye(4)
    T[:3, 3] = np.array(row.column("root_t").to_pylist()[0])
    q = torch.tensor([row.column("q").to_pylist()[0]], dtype=torch.float64)
    links = kin.link_poses(q, torch.as_tensor(T[None]), mimic=False)[0]
    i = data.gt_ids.index(row.column("grasp_id")[0].as_py())
    L = len(data.hands[0].link_names)
    np.testing.assert_allclose(data.gt_t[i, :L], links[:, :3, 3].numpy(), atol=1e-6)
    gen = torch.Generator().manual_seed(0)
    batch = draw_batch(data, 6, 6, gen, p_uncond=0.0)
    assert batch.pose.shape[0] == 12 and batch.link_mask.shape == batch.pose.shape[:2]
    L_jaw, L_three = len(data.hands[0].link_names), len(data.hands[1].link_names)
    assert batch.pose.shape[1] == max(L_jaw, L_three)
    gt = batch.path == 0
    assert batch.cond[gt].all() and not batch.cond[~gt].any()
    assert (batch.object_tokens[~gt] == 0).all()
    # the jaw's GT rows use its own links only; padding is zero and masked
    assert (batch.link_mask[gt].sum(1) == L_jaw).all()
    assert (batch.pose[~batch.link_mask] == 0).all()
    o = data.objects[data.gt_object[i]]
    t_norm = (data.gt_t[i, :L_jaw] - o.center[0]) / o.scale[0]
    # s_O is appended to every object token (SOMO §3.2)
    assert torch.allclose(batch.object_tokens[gt][:, :, -1],
                          batch.object_tokens[gt][:, :1, -1].expand(-1, 16))
    assert np.abs(t_norm).max() < 10 and np.abs(data.gt_r).max() <= ROTATION_SCALE + 1e-6
    # prior examples sit at the origin, in units of s_ref
    pr = batch.pose[~gt]
    assert pr[..., :3].abs().max() < 0.5 / data.s_ref


def test_batch_poses_are_eq1_of_the_grasps_and_their_token_sets(project):
    """Every GT row of a batch is SOMO Eq. 1 of one stored grasp under one of its object's
    token sets: t̃ = (t − c_O) / s_O with (c_O, s_O) of that point set (read from the embed
    store), r̃ = r / π; every prior row is a prior sample's (t / s_ref, r / π). Worked out
    here from FK of the grasps file and the embed store, not from the dataset's helpers."""
    data = _data(project)
    a = project / "artifacts"
    sh = read_hand(a / "hands.zarr", JAW)
    kin = HandKinematics(sh.kinematic_spec(), dtype=torch.float64)
    table, _ = read_grasps(a / "filter" / "grasps.parquet")
    table = table.filter(table.column("stable"))
    L = len(sh.attrs["link_names"])
    candidates = []
    for i in range(table.num_rows):
        row = table.slice(i, 1)
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat(row.column("root_quat").to_pylist()[0],
                                       scalar_first=True).as_matrix()
        T[:3, 3] = row.column("root_t").to_pylist()[0]
        q = torch.tensor([row.column("q").to_pylist()[0]], dtype=torch.float64)
        links = kin.link_poses(q, torch.as_tensor(T[None]), mimic=False)[0].numpy()
        t = links[:, :3, 3]
        r = Rotation.from_matrix(links[:, :3, :3]).as_rotvec()
        emb = read_object_embedding(a / "embed" / "objects" /
                                    f"{row.column('object')[0].as_py()}.zarr").arrays
        centres = np.concatenate([emb["center"][None], emb["subset_center"]])
        scales = np.concatenate([emb["scale"], emb["subset_scale"]])
        for c, s_o in zip(centres, scales):
            candidates.append(np.concatenate([(t - c) / s_o, r / math.pi], axis=1))
    candidates = np.stack(candidates)                              # (grasps × sets, L, 6)
    batch = draw_batch(data, 16, 16, torch.Generator().manual_seed(1), p_uncond=0.0)
    gt = (batch.path == 0).numpy()
    for pose, hand, m in zip(batch.pose[gt].numpy(), batch.hand[gt].numpy(),
                             batch.link_mask[gt].numpy()):
        assert data.hand_names[hand] == JAW and m.sum() == L
        err = np.abs(candidates - pose[None, :L]).max(axis=(1, 2))
        assert err.min() < 1e-5, err.min()
    # the prior rows: a prior sample of their hand, at the origin, in units of s_ref
    for pose, hand, m in zip(batch.pose[~gt].numpy(), batch.hand[~gt].numpy(),
                             batch.link_mask[~gt].numpy()):
        poses, _, _ = read_prior(a / "prior" / f"{data.hand_names[hand]}.zarr")
        pp = np.asarray(poses, np.float64)
        want = np.concatenate([pp[..., :3] / data.s_ref, pp[..., 3:] / math.pi], axis=-1)
        n = int(m.sum())
        assert np.abs(want - pose[None, :n]).max(axis=(1, 2)).min() < 1e-5


# --------------------------------------------------------------------------- trainer


def _weights(path: Path) -> dict[str, torch.Tensor]:
    return load_file(str(path))


def test_training_is_deterministic_and_writes_plots_metrics_and_digests(project):
    set_params(project)
    assert_ok(in_project(project, "train", "--out-dir", "artifacts/train_a"))
    assert_ok(in_project(project, "train", "--out-dir", "artifacts/train_b"))
    a, b = (_weights(project / "artifacts" / f"train_{k}" / "model.safetensors") for k in "ab")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    from pipeline.somo.checkpoint import read_model_info
    info = read_model_info(project / "artifacts" / "train_a" / "model.safetensors")
    assert info.hands[JAW]["gt"] > 0 and info.hands[THREE]["annotation_free"]
    assert info.meta["eval_objects"] == [SPHERE] and len(info.encoder_digest) == 64
    assert info.meta["data_digest"] and info.hands[JAW]["content_hash"]
    losses = (project / "artifacts" / "train_a" / "losses.tsv").read_text().splitlines()
    assert losses[0].split("\t")[:4] == ["step", "loss", "loss_gt", "loss_prior"]
    assert len(losses) == 13                                 # header + 12 steps
    assert (project / "artifacts" / "train_a" / "metrics.json").is_file()


def _train_cli(root: Path, out_dir: str):
    return cli_process(root, "train", "--out-dir", out_dir)


def test_sigkill_mid_training_resumes_to_the_same_weights(project):
    set_params(project, config={**somo_params()["train"]["config"], "steps": 300,
                                 "checkpoint_every": 20})
    ref = _train_cli(project, "artifacts/train_full")
    assert ref.wait(timeout=600) == 0, ref.stderr.read()
    resume_dir = project / ".cache" / "train"
    assert not list(resume_dir.glob("*.safetensors"))          # removed once the model is written
    p = _train_cli(project, "artifacts/train_killed")
    t0 = time.time()
    while not list(resume_dir.glob("*.safetensors")) and time.time() - t0 < 300:
        time.sleep(0.05)
    time.sleep(0.3)
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert list(resume_dir.glob("*.safetensors")), "no resume state was written"
    assert not (project / "artifacts" / "train_killed" / "model.safetensors").exists()
    again = _train_cli(project, "artifacts/train_killed")
    out, err = again.communicate(timeout=600)
    assert again.returncode == 0, err
    assert "resumed at step" in out
    a, b = (_weights(project / "artifacts" / f"train_{k}" / "model.safetensors")
            for k in ("full", "killed"))
    assert all(torch.equal(a[k], b[k]) for k in a)
    set_params(project)


def test_v_prediction_min_snr_and_a_cosine_warmup_train_and_resume_exactly(project, tmp_path):
    """The levers beyond the paper's recipe: the lr of every step is the warm-up + cosine
    factor, the loss is finite, and a run stopped after a checkpoint resumes to the
    weights of the uninterrupted one (LambdaLR's state, the generator, the optimiser)."""
    from pipeline.somo.config import DiffusionConfig, TrainConfig, preset
    from pipeline.somo.train import lr_factor, train

    data = _data(project)
    tp = somo_params()["train"]
    model_cfg = preset(tp["preset"], **tp["overrides"])
    diffusion = DiffusionConfig(prediction="v", schedule="cosine")
    cfg = TrainConfig(steps=40, batch_size=8, lr=1e-3, lr_schedule="cosine", warmup_steps=5,
                      min_snr_gamma=5.0, checkpoint_every=20)
    cpu = torch.device("cpu")
    full = train(data, model_cfg, diffusion, cfg, checkpoint=tmp_path / "a.safetensors",
                 run_key="k", device=cpu)
    factor = lr_factor(cfg, step_size=1)
    np.testing.assert_allclose(full.history[:, 4], [1e-3 * factor(k) for k in range(40)],
                               rtol=1e-12)
    assert factor(0) == pytest.approx(0.2) and factor(4) == 1.0 and factor(5) == 1.0
    assert factor(39) == pytest.approx(0.5 * (1 + math.cos(math.pi * 34 / 35)))
    assert np.isfinite(full.history[:, 1]).all()

    class Stop(Exception):
        pass

    def stop(step: int, _losses: dict) -> None:
        if step == 25:
            raise Stop

    with pytest.raises(Stop):
        train(data, model_cfg, diffusion, cfg, checkpoint=tmp_path / "b.safetensors",
              run_key="k", device=cpu, on_step=stop)
    resumed = train(data, model_cfg, diffusion, cfg, checkpoint=tmp_path / "b.safetensors",
                    run_key="k", device=cpu)
    assert resumed.resumed_from == 20
    a, b = full.model.state_dict(), resumed.model.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    np.testing.assert_array_equal(full.history, resumed.history)


# --------------------------------------------------------------------------- sampler


def test_sampled_grasps_are_a_grasps_file_the_filter_reads(project):
    set_params(project)
    assert_ok(in_project(project, "train"))
    r = in_project(project, "sample", "--hand", JAW, "--hand", THREE, "--n", "3")
    assert_ok(r)
    table, meta = read_grasps(project / "artifacts" / "sample" / "grasps.parquet",
                              project / "artifacts" / "hands.zarr")
    assert table.num_rows == 2 * 1 * 3                        # hands × eval objects × n
    assert set(table.column("object").to_pylist()) == {SPHERE}
    assert set(table.column("source_format").to_pylist()) == {"somo"}
    assert set(SAMPLE_COLUMN_NAMES) <= set(table.column_names)
    assert meta["sample"]["annotation_free"] == [THREE]
    L = {h: len(read_hand(project / "artifacts" / "hands.zarr", h).attrs["link_names"])
         for h in (JAW, THREE)}
    for h, lp in zip(table.column("hand").to_pylist(), table.column("link_pose_pred").to_pylist()):
        assert len(lp) == 6 * L[h]
    assert all(np.isfinite(table.column("ik_position_error_mean").to_numpy()))
    # the same seed → the same grasps
    assert_ok(in_project(project, "sample", "--hand", JAW, "--hand", THREE, "--n", "3", "--out",
                  "artifacts/sample/again.parquet"))
    again = pq.read_table(project / "artifacts" / "sample" / "again.parquet")
    for c in ("q", "root_t", "root_quat", "link_pose_pred"):
        assert again.column(c).to_pylist() == table.column(c).to_pylist(), c
    # the filter reads it as it is
    assert_ok(in_project(project, "filter", "--grasps", "artifacts/sample/grasps.parquet", "--out",
                  "artifacts/sample/filtered.parquet", "--no-dataset-mode"))
    assert pq.read_table(project / "artifacts" / "sample" / "filtered.parquet").num_rows == 6


def test_sample_bad_input_exits_2_with_one_line(project):
    set_params(project)
    if not (project / "artifacts" / "train" / "model.safetensors").exists():
        assert_ok(in_project(project, "train"))
    assert_one_error(in_project(project, "sample", "--guidance", "nan"), "guidance")
    assert_one_error(in_project(project, "sample", "--steps", "0"), "steps")
    assert_one_error(in_project(project, "sample", "--hand", "no_such_hand"), "no_such_hand")
    assert_one_error(in_project(project, "sample", "--object", "somo+nothing"), "somo+nothing")
    assert_one_error(in_project(project, "sample", "--checkpoint", "artifacts/none.safetensors"),
                     "none.safetensors")
    # an object without embeddings
    emb = project / "artifacts" / "embed" / "objects" / f"{CYL}.zarr"
    moved = emb.with_name("moved.zarr")
    emb.rename(moved)
    try:
        assert_one_error(in_project(project, "sample", "--object", CYL), CYL)
    finally:
        moved.rename(emb)
    # a checkpoint made for other embeddings: another encoder, another link-latent width
    from pipeline.somo.checkpoint import read_model_info, save_model
    from pipeline.somo.denoiser import SomoDenoiser
    info = read_model_info(project / "artifacts" / "train" / "model.safetensors")
    other = project / "artifacts" / "train" / "other_encoder.safetensors"
    save_model(other, SomoDenoiser(info.denoiser), info.diffusion,
               {**{k: v for k, v in info.meta.items() if k not in ("format", "denoiser",
                                                                   "diffusion")},
                "encoder_digest": "0" * 64})
    assert_one_error(in_project(project, "sample", "--checkpoint", other), "encoder")
    wide = project / "artifacts" / "train" / "wide.safetensors"
    cfg = type(info.denoiser)(**{**info.denoiser.to_dict(), "link_latent": 32})
    save_model(wide, SomoDenoiser(cfg), info.diffusion,
               {k: v for k, v in info.meta.items() if k not in ("format", "denoiser",
                                                                "diffusion")})
    assert_one_error(in_project(project, "sample", "--checkpoint", wide), "link-latent")
    # training: an annotation-free hand the store lacks; an unknown evaluation object
    set_params(project, annotation_free=["no_such_hand"])
    assert_one_error(in_project(project, "train"), "no_such_hand")
    set_params(project, eval_objects=["somo+nothing"])
    assert_one_error(in_project(project, "train"), "somo+nothing")
    set_params(project)


def test_a_hand_the_checkpoint_never_saw_is_sampled_with_one_warning(project):
    set_params(project, prior_hands=[JAW], annotation_free=[])
    assert_ok(in_project(project, "train", "--out-dir", "artifacts/train_jaw"))
    r = in_project(project, "sample", "--checkpoint", "artifacts/train_jaw/model.safetensors",
            "--out", "artifacts/sample/unseen.parquet")
    assert_ok(r)
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("warning:")]
    assert len(lines) == 1 and THREE in lines[0] and "train.init_from" in lines[0]
    set_params(project)
