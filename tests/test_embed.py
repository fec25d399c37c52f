"""``somo-data embed``: link and object tokens, the cache, partial views, bad input.

The encoder here is a tiny random-initialised checkpoint written by ``save_checkpoint``: what is
tested is the stage's behaviour (shapes, frames, the cache, determinism), which does not depend
on training. The trained encoder's quality is tested in tests/test_encoder_pretraining.py.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from cli import assert_ok, in_project
from stage_project import REPO, build_project

from pipeline.shape.checkpoint import load_encoder, save_checkpoint
from pipeline.shape.embedding import (
    link_tokens,
    object_tokens,
    partial_cloud,
    partial_directions,
)
from pipeline.shape.embedding_store import read_hand_embedding, read_object_embedding
from pipeline.shape.encoder import ShapeVAE, preset


def _write_encoder(path: Path, seed: int) -> str:
    torch.manual_seed(seed)
    return save_checkpoint(path, ShapeVAE(preset("tiny"), decoder=False), encoder_only=True)


@pytest.fixture(scope="module")
def project(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("embed")
    p = yaml.safe_load((REPO / "params.yaml").read_text())
    p["embed"]["partial_views"] = 2
    p["embed"]["object_points"] = 1024
    p["embed"]["object_tokens"] = 32
    p["embed"]["link_tokens"] = 16
    build_project(root, params=yaml.safe_dump(p), hands=["gen_parallel_jaw", "gen_three_finger"],
                  objects=["somo/box_4cm", "somo/torus_8cm"], n_points=128, object_points=4096)
    _write_encoder(root / "artifacts" / "encoder" / "encoder.safetensors", 0)
    return root


def test_embed_writes_schema_checked_tokens_and_skips_when_nothing_changed(project):
    r = in_project(project, "embed")
    assert_ok(r)
    assert "4 computed, 0 up to date" in r.output
    h = read_hand_embedding(project / "artifacts/embed/hands/gen_three_finger.zarr")
    L = len(h.attrs["link_names"])
    assert h.arrays["link_latent"].shape == (L, 64) and np.isfinite(h.arrays["link_latent"]).all()
    assert (h.arrays["link_scale"] > 0).all()
    o = read_object_embedding(project / "artifacts/embed/objects/somo+box_4cm.zarr")
    assert o.arrays["tokens"].shape == (32, 64)
    assert o.arrays["partial_tokens"].shape == (2, 32, 64)
    # s_O of a 4 cm cube: half its diagonal (unit ball around the bounding-box centre)
    assert o.arrays["scale"][0] == pytest.approx(0.02 * np.sqrt(3), rel=0.02)
    assert np.abs(o.arrays["token_xyz"]).max() <= 1.0 + 1e-5
    # a partial view is a different cloud: different tokens and its own frame
    assert not np.allclose(o.arrays["partial_tokens"][0], o.arrays["tokens"])
    assert np.linalg.norm(o.arrays["partial_center"][0] - o.arrays["center"]) > 1e-3
    r = in_project(project, "embed")
    assert_ok(r)
    assert "0 computed, 4 up to date" in r.output


def test_a_new_hand_embeds_only_that_hand_and_a_new_encoder_everything(project):
    assert_ok(in_project(project, "embed"))
    before = read_hand_embedding(project / "artifacts/embed/hands/gen_three_finger.zarr")
    shutil.copytree(REPO / "data/hands/gen_four_finger", project / "data/hands/gen_four_finger")
    assert_ok(in_project(project, "hands", "build", "--n-points", "128"))
    r = in_project(project, "embed")
    assert_ok(r)
    assert "embed hand gen_four_finger" in r.output
    assert "1 computed, 4 up to date" in r.output
    after = read_hand_embedding(project / "artifacts/embed/hands/gen_three_finger.zarr")
    assert np.array_equal(before.arrays["link_latent"], after.arrays["link_latent"])
    # another encoder: every store is recomputed and the tokens change
    _write_encoder(project / "artifacts/encoder/encoder.safetensors", 1)
    r = in_project(project, "embed")
    assert_ok(r)
    assert "5 computed, 0 up to date" in r.output
    new = read_hand_embedding(project / "artifacts/embed/hands/gen_three_finger.zarr")
    assert not np.allclose(new.arrays["link_latent"], before.arrays["link_latent"])
    # a hand removed from the store: its embedding is removed by a full run
    shutil.rmtree(project / "data/hands/gen_four_finger")
    assert_ok(in_project(project, "hands", "build", "--n-points", "128"))
    assert_ok(in_project(project, "embed"))
    assert not (project / "artifacts/embed/hands/gen_four_finger.zarr").exists()


def test_bad_input_exits_2_with_one_line(project, tmp_path):
    r = in_project(project, "embed", "--checkpoint", str(tmp_path / "missing.safetensors"))
    assert r.exit_code == 2 and r.output.count("\n") == 1 and r.output.startswith("error:")
    assert "missing.safetensors" in r.output
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"not a checkpoint")
    r = in_project(project, "embed", "--checkpoint", str(junk))
    assert r.exit_code == 2 and r.output.startswith("error:") and "junk.safetensors" in r.output
    r = in_project(project, "embed", "--hand", "xhand")
    assert r.exit_code == 2 and "xhand" in r.output


def test_tokens_are_deterministic_and_frame_aware():
    torch.manual_seed(0)
    model = ShapeVAE(preset("tiny"), decoder=False).eval()
    rng = np.random.default_rng(0)
    n = rng.normal(size=(512, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    sphere = np.concatenate([0.01 * n + [0.05, 0, 0], n], axis=1).astype(np.float32)  # 1 cm, off-centre
    a = link_tokens(model, sphere[None], num_tokens=16, seed=0)
    b = link_tokens(model, sphere[None], num_tokens=16, seed=0)
    assert np.array_equal(a.latent, b.latent)
    assert a.center[0] == pytest.approx([0.05, 0, 0], abs=2e-3)
    assert a.scale[0] == pytest.approx(0.01, rel=0.05)
    # the same shape at another size and place: the same unit-ball input, the same token
    moved = sphere.copy()
    moved[:, :3] = (sphere[:, :3] - [0.05, 0, 0]) * 3 + [0, 0.2, 0]
    c = link_tokens(model, moved[None], num_tokens=16, seed=0)
    assert np.allclose(c.latent, a.latent, atol=1e-4) and c.scale[0] == pytest.approx(0.03, rel=0.05)
    # single-token pooling and partial views
    s = link_tokens(model, sphere[None], pool="single", seed=0)
    assert s.latent.shape == (1, 64)
    d = partial_directions(3, 0, "somo/box_4cm")
    assert np.allclose(np.linalg.norm(d, axis=1), 1)
    assert np.array_equal(d, partial_directions(3, 0, "somo/box_4cm"))
    half = partial_cloud(sphere, d[0])
    assert abs(len(half) - 256) <= 1 and (half[:, :3] @ d[0]).max() <= np.median(sphere[:, :3] @ d[0]) + 1e-6
    t = object_tokens(model, sphere, n_points=256, num_tokens=8, seed=0)
    assert t.tokens.shape == (8, 64) and t.xyz.shape == (8, 3)


def test_encoder_load_output_is_what_embed_reads(tmp_path):
    d = _write_encoder(tmp_path / "e.safetensors", 3)
    model, digest = load_encoder(tmp_path / "e.safetensors")
    assert digest == d and not model.training
    assert all(not p.requires_grad for p in model.parameters())
