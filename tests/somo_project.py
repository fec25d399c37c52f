"""Test helper: a small real SOMO project — the generated jaw gripper's grasps of a 4 cm box
simulated by the filter (the GT path), the generated three-finger hand in the prior path only
(annotation-free), real prior stores and embeddings from a tiny *random-initialised* encoder (the
tests that use it check mechanics, not the encoder's training)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import torch
import yaml
from cli import assert_ok, in_project
from stage_project import REPO, build_project

from pipeline.grasps.store import write_grasps
from pipeline.grasps.table import grasp_table, hand_meta
from pipeline.hands.store import read_hand
from pipeline.shape.checkpoint import save_checkpoint
from pipeline.shape.encoder import ShapeVAE, preset

JAW, THREE = "gen_parallel_jaw", "gen_three_finger"
BOX, SPHERE, CYL = "somo+box_4cm", "somo+sphere_4cm", "somo+cylinder_4cm"
# the jaw's pads at x = ±(0.04 − q) around z = 0.095 (palm frame); the 4 cm box centred at
# (0, 0, 0.02): root_t = (0, 0, −0.075) puts it between the pads, q = 0.0175 just short of them
ROOT_T = np.array([0.0, 0.0, -0.075])


def somo_params(**train) -> dict:
    """The repository's params.yaml, sized for tests; ``train`` replaces train.* keys."""
    p = yaml.safe_load((REPO / "params.yaml").read_text())
    p["prior"]["n"] = 600
    p["embed"].update(partial_views=2, object_points=512, object_tokens=16, link_tokens=16,
                      object_subsets=2)
    p["filter"]["workers"] = 1
    p["train"].update(eval_objects=[SPHERE], annotation_free=[THREE], prior_hands=None,
                      grasps=["artifacts/filter/grasps.parquet"])
    p["train"]["config"].update(steps=12, batch_size=8, checkpoint_every=4, lr=1e-3)
    p["train"].update(train)
    p["sample"].update(n=2)
    p["sample"]["config"].update(steps=8, batch_size=64)
    p["evaluate"].update(n=2, guidance=[1.25, 2.0], workers=1, refine_steps=[5],
                         synthesis_steps=[10])
    p["augment"]["synthesis"] = {"n_steps": 40, "batch_size": 16}
    return p


def _jaw_grasps(root: Path) -> Path:
    """Jaw grasps of the box (pads just short of its faces, shifted a little), through the
    filter: the stable ones are the GT path."""
    sh = read_hand(root / "artifacts" / "hands.zarr", JAW)
    shifts = [(-0.001, 0.0), (0.0, 0.0), (0.001, 0.0), (0.0, 0.002), (0.0, -0.002), (0.0005, 0.001)]
    T = np.tile(np.eye(4), (len(shifts), 1, 1))
    T[:, :3, 3] = ROOT_T
    T[:, 0, 3] += [dx for dx, _ in shifts]
    T[:, 1, 3] += [dy for _, dy in shifts]
    q = np.full((len(shifts), 2), 0.0175)
    src = root / "artifacts" / "jaw_grasps.parquet"
    write_grasps(grasp_table(JAW, BOX, T, q, source="test", source_format="synth",
                             version="test"), src, {JAW: hand_meta(sh)})
    assert_ok(in_project(root, "filter", "--grasps", src, "--out", "artifacts/filter/grasps.parquet"))
    return root / "artifacts" / "filter" / "grasps.parquet"


def build_somo_project(root: Path) -> Path:
    """Build the project at ``root`` (stores, prior, embeddings, the filtered jaw grasps)."""
    build_project(root, params=yaml.safe_dump(somo_params()), hands=[JAW, THREE],
                  objects=["somo/box_4cm", "somo/sphere_4cm", "somo/cylinder_4cm"],
                  n_points=128, object_points=8192)
    torch.manual_seed(0)
    save_checkpoint(root / "artifacts" / "encoder" / "encoder.safetensors",
                    ShapeVAE(preset("tiny"), decoder=False), encoder_only=True)
    assert_ok(in_project(root, "prior"))
    assert_ok(in_project(root, "embed"))
    filtered = _jaw_grasps(root)
    assert pq.read_table(filtered).column("stable").to_pylist().count(True) >= 4
    return root


def set_params(root: Path, **train) -> None:
    """Rewrite the project's params.yaml with these train.* keys."""
    (root / "params.yaml").write_text(yaml.safe_dump(somo_params(**train)))
