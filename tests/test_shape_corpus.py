"""Tests for pipeline.shape.corpus: SDF labels against analytic SDFs, the sign on an open mesh,
determinism, the disk cache, a small real corpus and the hold-out split."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import igl
import numpy as np
import pytest
import trimesh

from pipeline.core.errors import InputError
from pipeline.hands.generator import validate_spec
from pipeline.objects.generator import default_objects
from pipeline.shape.corpus import (
    NEAR_DUPLICATE_TOL,
    PYBULLET_LINKS,
    PYBULLET_OBJECTS,
    QUERY_NEAR,
    QUERY_SURFACE,
    QUERY_UNIFORM,
    CorpusConfig,
    ShapeRecord,
    build_corpus,
    cache_path,
    corpus_digest,
    hand_variant,
    load_mesh_file,
    normalise_mesh,
    probe_points,
    pybullet_data_dir,
    query_counts,
    random_object_files,
    shape_record,
    shape_seed,
    signed_distance,
    split_holdout,
)

SMALL = CorpusConfig(n_random_objects=5, n_generated_hands=2, n_object_variants=1,
                     n_surface=256, n_queries=512, include_pybullet_meshes=False)


def box_sdf(p: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Exact SDF of an origin-centred box with half extents ``half``, outside positive."""
    q = np.abs(p) - half
    return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)


def check_layout(r: ShapeRecord, n_surface: int, n_queries: int) -> None:
    assert r.surface.shape == (n_surface, 6) and r.surface.dtype == np.float32
    assert r.queries.shape == (n_queries, 3) and r.queries.dtype == np.float32
    assert r.sdf.shape == (n_queries,) and r.sdf.dtype == np.float32
    assert r.query_kind.shape == (n_queries,) and r.query_kind.dtype == np.int8
    n_uni, n_near, n_on = query_counts(n_queries)
    assert np.array_equal(np.bincount(r.query_kind, minlength=3), [n_uni, n_near, n_on])
    uni = r.queries[r.query_kind == QUERY_UNIFORM]
    assert np.abs(uni).max() <= 1.05 + 1e-6
    assert np.all(r.sdf[r.query_kind == QUERY_SURFACE] == 0)
    assert np.linalg.norm(r.surface[:, :3], axis=1).max() <= 1 + 1e-6
    assert np.allclose(np.linalg.norm(r.surface[:, 3:], axis=1), 1, atol=1e-5)


@pytest.fixture(scope="module")
def box_record() -> tuple[ShapeRecord, np.ndarray, np.ndarray]:
    ext = np.array([0.06, 0.04, 0.02])
    box = trimesh.creation.box(extents=ext)
    box.apply_translation([0.1, -0.2, 0.3])  # the frame must undo this
    return shape_record(box, "box", "object", n_surface=2048, n_queries=4096, seed=3), ext, box


def test_box_sdf_matches_analytic(box_record):
    r, ext, _ = box_record
    check_layout(r, 2048, 4096)
    assert r.scale == pytest.approx(np.linalg.norm(ext / 2), rel=1e-9)  # half-diagonal, m
    half = ext / 2 / r.scale
    err = np.abs(r.sdf - box_sdf(r.queries.astype(np.float64), half))
    assert err.max() < 1e-5  # exact distances, float32 storage
    on = r.queries[r.query_kind == QUERY_SURFACE].astype(np.float64)
    assert np.abs(box_sdf(on, half)).max() < 1e-6
    near = r.query_kind == QUERY_NEAR
    assert np.abs(r.sdf[near]).max() < 0.15 and np.mean(r.sdf[near] < 0) > 0.3
    # outward normals: on a centred box every face normal points away from the centre
    assert np.all(np.einsum("ij,ij->i", r.surface[:, :3], r.surface[:, 3:]) > 0)
    # area-uniform sampling: the share of points on the ±z faces is their share of the area
    on_z = np.abs(r.surface[:, 5]) > 0.99
    area_z = 2 * ext[0] * ext[1] / (2 * (ext[0] * ext[1] + ext[0] * ext[2] + ext[1] * ext[2]))
    assert abs(on_z.mean() - area_z) < 0.05


def test_sphere_sdf_and_normals():
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.03)
    r = shape_record(sphere, "sphere", "object", n_surface=1024, n_queries=2048, seed=0)
    check_layout(r, 1024, 2048)
    assert r.watertight
    analytic = np.linalg.norm(r.queries.astype(np.float64), axis=1) - 1.0
    assert np.abs(r.sdf - analytic).max() < 1e-3  # inscribed polyhedron: error ≤ ~3e-4
    clear = np.abs(analytic) > 1e-3  # off the sliver between the polyhedron and the sphere
    assert np.array_equal(np.sign(r.sdf[clear]), np.sign(analytic[clear]))
    p, n = r.surface[:, :3], r.surface[:, 3:]
    assert np.all(np.einsum("ij,ij->i", p, n) > 0.99 * np.linalg.norm(p, axis=1))


def test_inverted_mesh_gets_outward_normals_and_same_sdf():
    box = trimesh.creation.box(extents=(1.0, 2.0, 3.0))
    inv = box.copy()
    inv.invert()
    a = shape_record(box, "a", "object", n_surface=64, n_queries=256)
    b = shape_record(inv, "b", "object", n_surface=64, n_queries=256)
    assert a.content_hash == b.content_hash  # fix_normals restores the orientation
    assert np.all(np.einsum("ij,ij->i", b.surface[:, :3], b.surface[:, 3:]) > 0)


def test_open_box_sign_by_winding_number():
    box = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    top = box.face_normals[:, 2] > 0.99
    open_box = trimesh.Trimesh(box.vertices, box.faces[~top], process=False)
    r = shape_record(open_box, "open_box", "object", n_surface=512, n_queries=4096, seed=1)
    assert not r.watertight
    half = np.full(3, 1.0 / r.scale)
    q = r.queries.astype(np.float64)
    # below the box's mid-plane the missing top face is never the nearest surface: exact SDF
    low = q[:, 2] < 0
    assert np.abs(r.sdf[low] - box_sdf(q[low], half)).max() < 1e-5
    # well inside (even right under the hole) the winding number (>= 0.7) says inside
    inner = np.random.default_rng(0).uniform(-0.5, 0.5, size=(500, 3)) * half
    mesh = normalise_mesh(open_box).mesh
    assert np.all(signed_distance(inner, mesh) < 0)
    assert np.all(signed_distance(np.array([[0.0, 0.0, 2.0], [2.0, 0.0, 0.0]]), mesh) > 0)
    # why not igl.signed_distance(FAST_WINDING_NUMBER): it scales d by (1 - 2|w|)
    s = igl.signed_distance(np.zeros((1, 3)), np.ascontiguousarray(mesh.vertices),
                            np.ascontiguousarray(mesh.faces, dtype=np.int64),
                            sign_type=igl.SIGNED_DISTANCE_TYPE_FAST_WINDING_NUMBER)[0]
    assert signed_distance(np.zeros((1, 3)), mesh)[0] == pytest.approx(-half[0], abs=1e-6)
    assert abs(s[0] + half[0]) > 0.1 * half[0]


def test_bad_meshes_raise_input_error(tmp_path: Path):
    with pytest.raises(InputError, match="not found"):
        shape_record(tmp_path / "missing.obj", "x", "link")
    (tmp_path / "bad.obj").write_text("this is not a mesh\n")
    with pytest.raises(InputError, match="bad.obj"):
        shape_record(tmp_path / "bad.obj", "x", "link")
    plane = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    plane.vertices[:, 2] = 0.0  # squashed flat: zero volume
    grid = trimesh.Trimesh(*trimesh.remesh.subdivide(
        np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float),
        np.array([[0, 1, 2], [0, 2, 3]])))
    for flat in (plane, grid):
        with pytest.raises(InputError, match="flat|triangles"):
            shape_record(flat, "flat", "object")
    with pytest.raises(InputError, match="kind"):
        shape_record(trimesh.creation.box(), "x", "hand")


def test_shape_record_is_deterministic_and_content_seeded(box_record):
    r, _, box = box_record
    again = shape_record(box.copy(), "other name", "link", n_surface=2048, n_queries=4096,
                         seed=3)
    for f in ("surface", "queries", "sdf", "query_kind"):
        assert np.array_equal(getattr(r, f), getattr(again, f))
    shuffled = trimesh.Trimesh(box.vertices, np.roll(box.faces, 5, axis=0)[:, [1, 2, 0]],
                               process=False)
    same = shape_record(shuffled, "box", "object", n_surface=2048, n_queries=4096, seed=3)
    assert same.content_hash == r.content_hash  # canonical order: face/vertex order is moot
    assert np.array_equal(same.sdf, r.sdf)
    other = shape_record(box, "box", "object", n_surface=2048, n_queries=4096, seed=4)
    assert not np.array_equal(other.queries, r.queries)


@pytest.fixture(scope="module")
def small_corpus(tmp_path_factory):
    cache = tmp_path_factory.mktemp("corpus_cache")
    calls: list[tuple[int, int]] = []
    first = build_corpus(SMALL, cache, progress=lambda i, n: calls.append((i, n)))
    return first, cache, calls


def test_small_corpus_contents(small_corpus):
    corpus, _, calls = small_corpus
    rep = corpus.report
    assert calls == [(i + 1, rep.n_candidates) for i in range(rep.n_candidates)]
    assert {r.kind for r in corpus} == {"link", "object"}
    assert rep.kept["pybullet_random"] == 5 and rep.kept["generated_hands"] >= 5
    assert rep.kept["generated_objects"] >= 7
    assert rep.n_skipped == 0 and rep.computed == len(corpus) and rep.cache_hits == 0
    assert len(corpus) + len(rep.duplicates) == rep.n_candidates
    hashes = [r.content_hash for r in corpus]
    assert len(set(hashes)) == len(hashes)
    names = [r.name for r in corpus]
    assert names[0] == "pybullet_data/random_urdfs/000/000.obj"
    assert "generated_hand/0/palm" in names and "generated_object/mug/var0" in names
    dups = dict(rep.duplicates)
    assert dups["generated_object/box_8cm"] == "generated_object/box_4cm"  # same after scaling
    # the generator's STL fingertips: one sphere per hand survives (near-duplicate test)
    assert sum(n.startswith("generated_hand/1/") and n.endswith("_tip") for n in names) == 1
    assert rep.not_watertight == sum(not r.watertight for r in corpus)
    for r in corpus:
        check_layout(r, SMALL.n_surface, SMALL.n_queries)


def test_cache_and_determinism(small_corpus, tmp_path: Path):
    first, cache, _ = small_corpus
    warm = build_corpus(SMALL, cache)
    assert warm.report.cache_hits == len(first) and warm.report.computed == 0
    fresh = build_corpus(SMALL, None)  # a second cold build
    for a, b, c in zip(first, warm, fresh, strict=True):
        assert a.name == b.name == c.name and a.content_hash == b.content_hash == c.content_hash
        for f in ("surface", "queries", "sdf", "query_kind"):
            assert np.array_equal(getattr(a, f), getattr(b, f))
            assert np.array_equal(getattr(a, f), getattr(c, f))
        assert a.scale == c.scale and a.watertight == c.watertight
    # build_corpus and shape_record agree on the same mesh and seed
    mug = next(r for r in first if r.name == "generated_object/mug")
    alone = shape_record(default_objects()["mug"](), "mug", "object",
                         n_surface=SMALL.n_surface, n_queries=SMALL.n_queries, seed=SMALL.seed)
    assert np.array_equal(alone.sdf, mug.sdf) and np.array_equal(alone.surface, mug.surface)
    # a corrupt cache file is recomputed, atomically replaced, and gives the same arrays
    p = cache_path(cache, mug.content_hash, SMALL.n_surface, SMALL.n_queries,
                   shape_seed(SMALL.seed, mug.content_hash))
    assert p.is_file()
    p.write_bytes(b"garbage")
    again = build_corpus(SMALL, cache)
    assert again.report.computed == 1
    assert np.array_equal(next(r for r in again if r.name == mug.name).sdf, mug.sdf)
    # so is a corrupt normalised-mesh file
    meshes = sorted((cache / "meshes").iterdir())
    assert len(meshes) >= len(first)
    for m in meshes:
        m.write_bytes(b"")
    again = build_corpus(SMALL, cache)
    assert again.report.cache_hits == len(first) and corpus_digest(again) == corpus_digest(first)
    assert not [q for q in cache.rglob(".*")]  # no temp files left


def test_corpus_digest(small_corpus):
    corpus, _, _ = small_corpus
    d = corpus_digest(corpus)
    assert d == corpus_digest(list(reversed(corpus)), SMALL)
    assert d != corpus_digest(corpus[:-1], SMALL)
    assert d != corpus_digest(corpus, dataclasses.replace(SMALL, seed=1))


def test_split_holdout(small_corpus):
    corpus, _, _ = small_corpus
    train, held = split_holdout(corpus, fraction=0.1, seed=0)
    assert len(train) + len(held) == len(corpus)
    assert not {r.content_hash for r in train} & {r.content_hash for r in held}
    assert {r.kind for r in held} == {"link", "object"}  # each kind has >= 2 shapes
    assert {r.kind for r in train} == {"link", "object"}
    # by content, not position; a duplicate (same hash, new name) follows its twin
    twin = dataclasses.replace(held[0], name="copy_of_held")
    train2, held2 = split_holdout([twin, *reversed(corpus)], fraction=0.1, seed=0)
    assert {r.name for r in held2} == {r.name for r in held} | {"copy_of_held"}
    assert {r.name for r in train2} == {r.name for r in train}
    # the seed changes the draw, a larger fraction holds out more
    assert {r.name for r in split_holdout(corpus, 0.1, seed=1)[1]} != {r.name for r in held}
    assert len(split_holdout(corpus, 0.5)[1]) > len(held)
    assert [len(x) for x in split_holdout(corpus, 0.0)] == [len(corpus), 0]
    one = [r for r in corpus if r.kind == "link"][:1] + [r for r in corpus if r.kind == "object"]
    assert all(r.kind == "object" for r in split_holdout(one, 0.1)[1])  # a lone link trains
    with pytest.raises(InputError):
        split_holdout(corpus, 1.0)


def test_pinned_sources_exist_and_hand_variants_are_valid():
    root = pybullet_data_dir()
    missing = [r for r in (*PYBULLET_OBJECTS, *PYBULLET_LINKS) if not (root / r).is_file()]
    assert not missing
    files = random_object_files(1000)
    assert len(files) == 1000 and all(f.is_file() for f in files[:: 99])
    assert files[0].name == "000.obj" and files[-1].name == "999.obj"
    specs = [hand_variant(i, seed=0) for i in range(8)]
    for s in specs:
        validate_spec(s)
        assert all(1 <= f.n_phalanges <= 4 for f in s.fingers)
    assert len({s.palm_size for s in specs}) == 8
    assert hand_variant(3, seed=0) == specs[3] and hand_variant(3, seed=1) != specs[3]


def grid_box(extents) -> trimesh.Trimesh:
    """A box whose faces are split on a 4 x 4 grid (two midpoint subdivisions)."""
    box = trimesh.creation.box(extents=extents)
    for _ in range(2):
        box = box.subdivide()
    return box


def test_overlapping_parts_lose_their_buried_faces():
    """Two boxes crossing each other (a plus sign), concatenated without a boolean: the faces
    inside the other box go, and the record matches the union's SDF (manifold3d boolean)."""
    a, b = grid_box((2.0, 1.0, 1.0)), grid_box((1.0, 2.0, 0.5))  # grid lines meet at crossings
    parts = trimesh.util.concatenate([a, b])
    r = shape_record(parts, "plus", "object", n_surface=1024, n_queries=2048, seed=0)
    union = trimesh.boolean.union([a, b], engine="manifold")
    union.apply_translation(-normalise_mesh(parts).center)
    union.apply_scale(1.0 / r.scale)
    assert np.abs(r.sdf - signed_distance(r.queries, union)).max() < 1e-5
    assert np.abs(signed_distance(r.surface[:, :3], union)).max() < 1e-5  # no buried samples
    assert normalise_mesh(parts).mesh.area == pytest.approx(union.area, rel=1e-6)
    assert np.all(np.einsum("ij,ij->i", r.surface[:, :3], r.surface[:, 3:]) >= -1e-6)


def test_pybullet_meshes_weld_and_deduplicate():
    """OBJ files that trimesh splits per UV/normal are welded back into bodies; two pinned
    files with the same shape, triangulated differently, are near-duplicates."""
    root = pybullet_data_dir()
    raw = trimesh.load(root / "franka_panda/meshes/collision/finger.obj", force="mesh")
    assert raw.body_count > 20  # about one body per face as loaded
    welded = normalise_mesh(raw).mesh
    assert welded.body_count == 1 and welded.is_watertight
    cube, jenga = (normalise_mesh(load_mesh_file(root / f))
                   for f in ("cube.obj", "jenga/jenga.obj"))
    assert cube.content_hash != jenga.content_hash  # other diagonals
    sig = [signed_distance(probe_points(), m.mesh) for m in (cube, jenga)]
    assert np.abs(sig[0] - sig[1]).max() < NEAR_DUPLICATE_TOL


def test_held_out_shapes_and_their_near_duplicates_never_enter_the_corpus(tmp_path: Path):
    """A held-out mesh planted among the sources (the default torus, here re-tessellated and at
    another size, as a user's object would be) is dropped with every copy of it: the 4/8/12 cm
    tori and their anisotropic variants; nothing else is."""
    torus = trimesh.creation.torus(major_radius=0.05, minor_radius=0.02, major_sections=96,
                                   minor_sections=48)
    cfg = dataclasses.replace(SMALL, n_random_objects=0, n_generated_hands=0)
    full = build_corpus(cfg, tmp_path / "cache")
    held = build_corpus(cfg, tmp_path / "cache",
                        held_out={"user+torus": (torus.vertices, torus.faces)})
    gone = {n for n, _, _ in held.report.excluded}
    tori = {r.name for r in full if r.name.startswith("generated_object/torus")}
    copies = {n for n, _ in full.report.duplicates if n.startswith("generated_object/torus")}
    assert tori and copies and gone == tori | copies       # every candidate torus, each size
    assert {o for _, o, _ in held.report.excluded} == {"user+torus"}
    assert all(d <= 0.05 for _, _, d in held.report.excluded)
    assert {r.name for r in held} == {r.name for r in full} - tori
    # the box frame catches the stretched variants the unit-ball frame alone would keep
    assert any(n.endswith("/var0") for n in gone)
