"""The objects stage: geometry facts with known answers, repair, SDF accuracy, decomposition
cache, the store round trip, default objects, shared ContactDB/YCB meshes."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from cli import run
from shared_assets import SHARED_OBJECTS, needs_shared

from pipeline.core.errors import InputError
from pipeline.objects.decomposition import DecompositionParams, decompose
from pipeline.objects.folder import discover_objects, read_object
from pipeline.objects.generator import default_objects, write_object
from pipeline.objects.mesh import load_object_mesh, surface_sample
from pipeline.objects.record import compute_object_record
from pipeline.objects.sdf import SDFGrid, build_sdf_grid
from pipeline.objects.store import open_objects_store
from pipeline.objects.store import read_object as read_stored

ROOT = Path(__file__).resolve().parents[1]
SHARED = SHARED_OBJECTS


def _folder(tmp_path: Path, name: str, mesh: trimesh.Trimesh, dataset: str = "test") -> Path:
    f = tmp_path / dataset / name
    write_object(mesh, f)
    return f


def test_box_volume_mass_extents(tmp_path):
    f = _folder(tmp_path, "box", trimesh.creation.box(extents=(0.1, 0.05, 0.02)))
    rec = compute_object_record(read_object(f), n_points=4096, density=500.0, cache_dir=None)
    assert rec.source.object_id == "test+box"
    assert rec.volume == pytest.approx(1e-4, rel=1e-6)
    assert rec.mass == pytest.approx(0.05, rel=1e-6)          # 500 kg/m³ × 1e-4 m³ (STL: float32)
    np.testing.assert_allclose(rec.mesh.mesh.extents, [0.1, 0.05, 0.02], atol=1e-12)
    assert rec.mesh.watertight_input and rec.volume_exact and rec.parts.n_parts == 1
    n = rec.surface[:, 3:]
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
    # every sample lies on a face of the box and its normal points out of it
    p = rec.surface[:, :3] - rec.mesh.mesh.bounds.mean(axis=0)
    on_face = np.isclose(np.abs(p), [0.05, 0.025, 0.01], atol=1e-6)
    assert on_face.any(axis=1).all()
    assert (np.einsum("ij,ij->i", p, n) > 0).all()


def test_object_yaml_scale_density_and_package_reference(tmp_path):
    f = tmp_path / "pb" / "duck"
    f.mkdir(parents=True)
    (f / "object.yaml").write_text("mesh: pybullet_data:duck.obj\nscale: 0.05\ndensity: 1000\n")
    src = read_object(f)
    assert src.mesh_path.is_file() and "pybullet_data" in str(src.mesh_path)
    assert not any(p.suffix == ".obj" for p in f.iterdir())   # referenced, not copied
    om = load_object_mesh(src)
    raw = trimesh.load(src.mesh_path, force="mesh")
    np.testing.assert_allclose(om.mesh.extents, raw.extents * 0.05, rtol=1e-6)
    assert not raw.is_watertight and om.watertight    # split at UV seams as loaded; merged here


def test_split_vertex_mesh_is_repaired(tmp_path):
    # a sphere with its vertices split per face (like a textured OBJ) and one face missing
    s = trimesh.creation.icosphere(subdivisions=2, radius=0.03)
    soup = trimesh.Trimesh(s.vertices[s.faces].reshape(-1, 3),
                           np.arange(len(s.faces) * 3).reshape(-1, 3)[1:], process=False)
    f = tmp_path / "t" / "holey"
    f.mkdir(parents=True)
    soup.export(f / "holey.obj")
    om = load_object_mesh(read_object(f))
    assert not om.watertight_input and om.repaired and om.watertight
    assert om.mesh.volume == pytest.approx(s.volume, rel=1e-6)


def test_sdf_inside_test_is_deterministic_and_counts_overlapping_shells_inside():
    """A closed mesh made of two overlapping boxes (as a union of convex pieces is): the
    overlap is inside, and building the grid twice gives the same values (trimesh's embree
    ray test got the overlap wrong and changed answers between calls)."""
    a = trimesh.creation.box((0.06, 0.03, 0.03))
    b = trimesh.creation.box((0.03, 0.03, 0.06))
    m = trimesh.util.concatenate([a, b])
    assert m.is_watertight
    surf = surface_sample(m, 65536, 0)
    v1, o, h = build_sdf_grid(m, surf, True, resolution=48, margin=0.02)
    v2, _, _ = build_sdf_grid(m, surf, True, resolution=48, margin=0.02)
    np.testing.assert_array_equal(v1, v2)
    sdf = SDFGrid.from_numpy(v1, o, h)
    d = sdf(torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 0.008], [0.02, 0.0, 0.0],
                          [0.0, 0.0, 0.02], [0.02, 0.0, 0.02]], dtype=torch.float32))
    assert (d[:4] < -0.002).all()        # the overlap and both arms: inside
    assert d[4] > 0.002                  # the corner between the arms: outside


def test_sdf_matches_analytic_sphere_and_is_differentiable():
    m = trimesh.creation.icosphere(subdivisions=4, radius=0.04)
    surf = surface_sample(m, 65536, 0)
    for watertight in (True, False):
        v, o, h = build_sdf_grid(m, surf, watertight, resolution=64, margin=0.02)
        sdf = SDFGrid.from_numpy(v, o, h)
        p = torch.tensor(np.random.default_rng(0).uniform(-0.07, 0.07, (5000, 3)),
                         dtype=torch.float32, requires_grad=True)
        d = sdf(p)
        ref = p.detach().norm(dim=1) - 0.04
        near = ref.abs() < 0.005
        assert (d.detach() - ref)[near].abs().max() < 5e-4          # ≪ one voxel (1.8 mm)
        assert (d.detach() - ref).abs().median() < 1.5e-3
        assert (torch.sign(d.detach()) == torch.sign(ref))[ref.abs() > 2 * h].all()
        d.sum().backward()                                          # gradient ≈ radial unit
        g = p.grad[near]
        radial = p.detach()[near] / p.detach()[near].norm(dim=1, keepdim=True)
        assert torch.nn.functional.cosine_similarity(g, radial).mean() > 0.95
    far = sdf(torch.tensor([[1.0, 0.0, 0.0]]))                     # outside the grid: grows
    assert far.item() > 0.9


def test_torus_hole_is_outside_and_decomposition_keeps_it_open(tmp_path):
    mesh = default_objects()["torus_8cm"]()
    f = _folder(tmp_path, "torus", mesh)
    rec = compute_object_record(read_object(f), n_points=16384, cache_dir=tmp_path / "cache")
    c = rec.mesh.mesh.bounds.mean(axis=0)
    sdf = SDFGrid.from_numpy(rec.sdf, rec.sdf_origin, rec.sdf_spacing)
    assert sdf(torch.tensor(c[None], dtype=torch.float32)).item() > 0.01   # the hole is empty
    assert rec.parts.n_parts > 1
    inside_any = [rec.parts.part(i).contains(c[None])[0] for i in range(rec.parts.n_parts)]
    assert not any(inside_any)           # no convex part covers the hole (a hull would)
    # cached: a second decomposition of the same shape at another size runs no solver
    big = rec.mesh.mesh.copy()
    big.apply_scale(1.5)
    parts, cached = decompose(big, rec.decomposition, tmp_path / "cache")
    assert cached and parts.n_parts == rec.parts.n_parts
    np.testing.assert_allclose(parts.vertices, rec.parts.vertices * 1.5, atol=2e-6)


def test_store_round_trip_and_cli(tmp_path, monkeypatch):
    shutil.copy(ROOT / "params.yaml", tmp_path / "params.yaml")
    monkeypatch.chdir(tmp_path)
    _folder(tmp_path / "data" / "objects", "box_4cm", default_objects()["box_4cm"](), "somo")
    _folder(tmp_path / "data" / "objects", "sphere_4cm", default_objects()["sphere_4cm"](), "somo")
    r = run("objects", "build", "--n-points", "2048")
    assert r.exit_code == 0, r.output
    ids = open_objects_store(tmp_path / "artifacts" / "objects.zarr")
    assert ids == ["somo+box_4cm", "somo+sphere_4cm"]
    o = read_stored(tmp_path / "artifacts" / "objects.zarr", "somo+box_4cm")
    assert o.arrays["surface"].shape == (2048, 6)
    assert o.attrs["mass"] == pytest.approx(500 * 0.04 ** 3)
    assert o.sdf()(torch.zeros(1, 3) + torch.tensor(o.attrs["centroid"])).item() == \
        pytest.approx(-0.02, abs=1e-3)                               # 2 cm inside the cube
    import pyarrow.parquet as pq
    rows = pq.read_table(tmp_path / "artifacts" / "objects.parquet").to_pylist()
    assert [r["object_id"] for r in rows] == ids and all(r["watertight"] for r in rows)
    # one process or two (each object in its own spawned worker): the same store
    r = run("objects", "build", "--n-points", "2048", "--workers", "2", "--out",
            "artifacts/objects2.zarr", "--manifest", "artifacts/objects2.parquet")
    assert r.exit_code == 0, r.output
    r = run("objects", "build", "--n-points", "2048", "--workers", "1", "--out",
            "artifacts/objects1.zarr", "--manifest", "artifacts/objects1.parquet")
    assert r.exit_code == 0, r.output
    for oid in ids:
        a, b = (read_stored(tmp_path / "artifacts" / f"objects{k}.zarr", oid) for k in "12")
        assert a.arrays.keys() == b.arrays.keys()
        assert all(np.array_equal(np.asarray(a.arrays[k]), np.asarray(b.arrays[k]))
                   for k in a.arrays)
    # a mesh that cannot be read fails inside a worker: still one error line naming it
    broken = tmp_path / "data" / "objects" / "somo" / "broken"
    broken.mkdir()
    (broken / "broken.stl").write_bytes(b"solid broken\nthis is not an STL\n")
    before = sorted(p.name for p in (tmp_path / "artifacts").iterdir())
    r = run("objects", "build", "--workers", "2")
    assert r.exit_code == 2, r.output
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "broken" in lines[0], lines
    assert sorted(p.name for p in (tmp_path / "artifacts").iterdir()) == before
    shutil.rmtree(broken)
    # bad input: an object folder without a mesh → exit 2, one line, nothing half-written
    (tmp_path / "data" / "objects" / "somo" / "empty").mkdir()
    before = sorted(p.name for p in (tmp_path / "artifacts").iterdir())
    r = run("objects", "build")
    assert r.exit_code == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "empty" in lines[0]
    assert sorted(p.name for p in (tmp_path / "artifacts").iterdir()) == before


def test_default_objects_are_committed():
    srcs = discover_objects(ROOT / "data" / "objects")
    ids = {s.object_id for s in srcs}
    for cm in (4, 8, 12):
        for kind in ("box", "cylinder", "sphere", "torus", "pyramid"):
            assert f"somo+{kind}_{cm}cm" in ids
    assert {"somo+mug", "somo+bottle", "pybullet+duck", "pybullet+teddy"} <= ids
    with pytest.raises(InputError):
        read_object(ROOT / "data" / "objects")          # not an object folder: no mesh


@needs_shared
@pytest.mark.parametrize("rel, watertight", [
    ("contactdb/cube_small", True), ("contactdb/torus_small", True),
    ("contactdb/flashlight", False), ("ycb/foam_brick", None)])
def test_shared_objects_build_and_report_watertightness(rel, watertight):
    src = read_object(SHARED / rel)
    rec = compute_object_record(src, n_points=4096,
                                decomposition=DecompositionParams(max_parts=4), cache_dir=None)
    assert rec.parts.n_parts >= 1 and rec.mass > 0 and np.isfinite(rec.sdf).all()
    if watertight is not None:
        assert rec.mesh.watertight_input is watertight
