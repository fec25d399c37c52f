"""Dense meshes through every stage (issue: `dvc repro` died at `report` on a dropped-in CAD hand).

A generated three-finger hand whose palm and first finger link carry the same solids meshed at
255k vertices each (510k in all, tests/dense_assets.py) and a 312k-vertex scanned torus go
through ``hands build``, ``objects build``, ``prior``, ``augment``, ``filter`` (pybullet and
MuJoCo), ``embed``, ``train``, ``sample``, ``evaluate`` and ``report`` — the light original hand
beside them. Known answers: the dense hand's render shows the light hand's shape (the same
solids), the dense torus is decomposed into parts that keep its hole open (trimesh's own
convexity test calls it convex), and simplification keeps a shape to a fraction of a millimetre.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
import trimesh
import yaml
from cli import assert_ok, in_project
from dense_assets import DENSE_LINKS, write_dense_hand, write_dense_object
from somo_project import somo_params
from stage_project import build_project

from pipeline.geometry.simplify import (
    PYBULLET_MAX_VERTICES,
    simplify,
    within_pybullet_visual,
)
from pipeline.hands.kinematics import HandKinematics
from pipeline.hands.model import load_hand
from pipeline.hands.store import read_hand
from pipeline.objects.decomposition import is_convex
from pipeline.objects.store import read_object
from pipeline.report.renders import GREY, hand_meshes, posed_hand, render_scene
from pipeline.shape.checkpoint import save_checkpoint
from pipeline.shape.encoder import ShapeVAE, preset

DENSE, LIGHT = "dense_three_finger", "gen_three_finger"
SCAN, BOX = "scan+torus_dense", "somo+box_4cm"


@pytest.fixture(scope="module")
def dense_project(tmp_path_factory) -> Path:
    """The whole pipeline on the dense hand and object (+ the light hand and a light box)."""
    root = tmp_path_factory.mktemp("dense") / "proj"
    write_dense_hand(root / "data" / "hands" / DENSE, name=DENSE)
    write_dense_object(root / "data" / "objects" / "scan" / "torus_dense")
    p = somo_params()
    p["train"].update(eval_objects=[SCAN], annotation_free=[DENSE])
    p["evaluate"].update(noprior_checkpoint="", synthesis=False)
    p["augment"].update(per_object=4)
    build_project(root, params=yaml.safe_dump(p), hands=[LIGHT], objects=["somo/box_4cm"],
                  n_points=128, object_points=8192)
    torch.manual_seed(0)
    save_checkpoint(root / "artifacts" / "encoder" / "encoder.safetensors",
                    ShapeVAE(preset("tiny"), decoder=False), encoder_only=True)
    for cmd in (["prior"], ["augment"], ["filter"],
                ["filter", "--simulator", "mujoco", "--out", "artifacts/filter/mujoco.parquet"],
                ["embed"], ["train"], ["sample"], ["evaluate"], ["report"]):
        assert_ok(in_project(root, *cmd))
    return root


def test_every_stage_runs_and_the_report_shows_the_dense_hand(dense_project):
    hand = read_hand(dense_project / "artifacts" / "hands.zarr", DENSE).kinematic_spec()
    light = read_hand(dense_project / "artifacts" / "hands.zarr", LIGHT).kinematic_spec()
    assert list(hand.token_links) == list(light.token_links)
    # both simulators tested every synthesised grasp of the dense hand, the dense object too
    for f in ("grasps.parquet", "mujoco.parquet"):
        t = pq.read_table(dense_project / "artifacts" / "filter" / f).to_pylist()
        assert {(r["hand"], r["object"]) for r in t} >= {(DENSE, SCAN), (DENSE, BOX),
                                                         (LIGHT, SCAN)}
        assert all(r["error"] in (None, "") for r in t if "error" in r)
    sampled = pq.read_table(dense_project / "artifacts" / "sample" / "grasps.parquet")
    assert set(sampled.column("hand").to_pylist()) == {DENSE, LIGHT}
    page = (dense_project / "artifacts" / "report" / "index.html").read_text()
    # a render of each hand on the held-out scan (the page names hand and object per render)
    for h in (DENSE, LIGHT):
        assert re.search(re.escape(h) + r".{0,400}?" + re.escape(SCAN), page, flags=re.S), h
    assert page.count("data:image/png;base64,") >= 4


def test_dense_render_shows_the_light_hands_shape(dense_project):
    """The dense hand is the light hand's solids finely meshed: simplified for display, its
    render at the same grasp covers the same pixels (silhouette IoU ≥ 0.97)."""
    sh = read_hand(dense_project / "artifacts" / "hands.zarr", LIGHT)
    spec = sh.kinematic_spec()
    kin = HandKinematics(spec, dtype=torch.float64)
    q = spec.lower + 0.4 * (spec.upper - spec.lower)
    masks = []
    for h in (LIGHT, DENSE):
        hm = hand_meshes(load_hand(dense_project / "data" / "hands" / h, h))
        assert all(m is None or within_pybullet_visual(m) for m in hm.meshes)
        img = render_scene([(m, GREY) for m in posed_hand(hm, kin, q, np.eye(4))], size=160)
        masks.append(np.abs(img.astype(int) - img[0, 0].astype(int)).sum(axis=2) > 30)
    inter, union = (masks[0] & masks[1]).sum(), (masks[0] | masks[1]).sum()
    assert union > 0.05 * masks[0].size
    assert inter / union >= 0.97, inter / union


def test_dense_torus_is_decomposed_and_keeps_its_hole(dense_project):
    so = read_object(dense_project / "artifacts" / "objects.zarr", SCAN)
    mesh = trimesh.Trimesh(so.arrays["mesh_vertices"], so.arrays["mesh_faces"], process=False)
    assert len(mesh.vertices) >= 300_000
    assert mesh.is_convex            # trimesh's adjacent-face test is fooled by dense meshes…
    assert not is_convex(mesh)       # …the volume test is not
    hv, hf = so.arrays["hull_vertices"][...], so.arrays["hull_faces"][...]
    offs = so.arrays["hull_offsets"][...]
    assert len(offs) - 1 >= 4
    centre = mesh.bounds.mean(axis=0)
    for (v0, f0), (v1, f1) in zip(offs[:-1], offs[1:]):
        part = trimesh.Trimesh(hv[v0:v1], hf[f0:f1] - v0, process=False)
        assert not part.contains(centre[None])[0]       # the hole stays open


def test_simplify_keeps_the_shape_and_leaves_light_meshes_alone():
    light = trimesh.creation.box(extents=(0.1, 0.09, 0.05))
    assert simplify(light, 100) is light
    torus = trimesh.creation.torus(major_radius=0.03, minor_radius=0.012, major_sections=800,
                                   minor_sections=400)
    assert len(torus.vertices) > PYBULLET_MAX_VERTICES and not within_pybullet_visual(torus)
    s = simplify(torus, 20_000)
    assert len(s.faces) <= 20_000 and within_pybullet_visual(s) and s.is_watertight
    assert s.volume == pytest.approx(torus.volume, rel=2e-3)
    # every point of the simplified surface within 0.2 mm of the analytic torus
    p, _ = trimesh.sample.sample_surface(s, 5000, seed=0)
    rho = np.hypot(p[:, 0], p[:, 1])
    d = np.abs(np.hypot(rho - 0.03, p[:, 2]) - 0.012)
    assert d.max() < 2e-4, d.max()
    with pytest.raises(ValueError):
        simplify(torus, 3)


def test_dense_links_are_the_light_links_solids(tmp_path):
    """The fixture's own check: the dense meshes have the light ones' volume and extents."""
    write_dense_hand(tmp_path / "d", name="d")
    from pipeline.hands.generator import preset as hand_preset
    from pipeline.hands.generator import write_hand
    write_hand(hand_preset("three_finger"), tmp_path / "l")
    total = 0
    for link in DENSE_LINKS:
        d = trimesh.load(tmp_path / "d" / "meshes" / f"{link}.stl", force="mesh")
        l_ = trimesh.load(tmp_path / "l" / "meshes" / f"{link}.stl", force="mesh")
        total += len(d.vertices)
        np.testing.assert_allclose(d.extents, l_.extents, atol=1e-6)
        assert d.volume == pytest.approx(l_.convex_hull.volume, rel=1e-3)
    assert total >= 500_000
