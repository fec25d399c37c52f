"""CMap-era grasp import / export (``stages/grasps.py``, ``pipeline/grasps/cmap_formats.py``,
``schemas/grasps.py``) through the CLI (``tests/cli.py``).

Fixtures are tiny ``{'info', 'metadata'}`` torch files written here in each of the three layouts
(GenDexGrasp CMapDataset 4-tuples with rot6d, D(R,O) CMapDataset_filtered 3-tuples with Euler XYZ,
MultiDex 3-tuples with rot6d) for the five ``cmap_*`` hands of ``../shared/assets/hands``, joint
values inside the limits, random roots. Imported rows are checked against pytorch_kinematics run
on the ORIGINAL URDF (shipped defects fixed with lxml, as in ``test_kinematics.py``) with the
ORIGINAL vector — the six virtual joints fed from the stored translation / Euler angles, or, for
rot6d, the root matrix composed here from the CMap decoding formula. No mocks.

Error contract: bad input exits 2 with one ``error: <file>: what — fix`` line and no traceback.
Tests that need ``../shared`` skip when it is absent; the others use the project's procedural
hands in ``data/hands``.
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import pytorch_kinematics as pk
import torch
import yaml
from cli import assert_ok, run
from cli import assert_one_error as _assert_one_error
from reference_urdf import original_urdf_fixed
from scipy.spatial.transform import Rotation
from shared_assets import SHARED_HANDS, needs_shared, require_shared

from pipeline.geometry import rotations as rt
from pipeline.grasps import cmap_formats as cf
from pipeline.grasps import cmap_import
from pipeline.grasps.store import read_grasps, read_rejects
from pipeline.grasps.torch_file import TorchFile
from pipeline.hands.kinematics import HandKinematics
from pipeline.hands.model import load_hand
from pipeline.hands.record import compute_hand_record
from pipeline.hands.store import read_hand, write_hands
from pipeline.store.zarr_groups import raw_chunk_writer
from schemas.grasps import META_KEY

REPO = Path(__file__).resolve().parents[1]

HANDS = ["cmap_allegro", "cmap_barrett", "cmap_ezgripper", "cmap_robotiq_3finger",
         "cmap_shadowhand"]
ROBOT = {h: h.removeprefix("cmap_") for h in HANDS}          # D(R,O)'s robot keys
HAND_MAP = [f"{r}={h}" for h, r in ROBOT.items()]
OBJECTS = ["contactdb+apple", "contactdb+cube_small", "ycb+pear", "ycb+lemon"]
SPLIT = {"train": ["contactdb+cube_small", "ycb+pear"], "validate": ["contactdb+apple"]}
LAYOUTS = ["cmap", "cmap-filtered", "multidex"]
N_PER_HAND = 6
P = 64            # contact-map points (2048 in the real data)
TOL_T = 1e-5      # m


# --------------------------------------------------------------------------- helpers


def assert_one_error(result, name: str) -> str:
    """Exit 2, no traceback, stderr is one line ``error: …`` naming ``name`` with a fix."""
    return _assert_one_error(result, name, require_fix=True)


def rot6d_decode(d6: np.ndarray) -> np.ndarray:
    """(N, 6) → (N, 3, 3), the symmetric Gram–Schmidt of cmap_formats.md §2, written here."""
    def unit(v):
        return v / np.linalg.norm(v, axis=-1, keepdims=True)
    a, b = unit(d6[:, :3]), unit(d6[:, 3:])
    m, d = unit(a + b), unit(a - b)
    x, y = unit(m + d), unit(m - d)
    return np.stack([x, y, np.cross(x, y)], axis=-1)


def root_pose_from(root_t: np.ndarray, root_quat: np.ndarray) -> torch.Tensor:
    """(N, 3) m, (N, 4) wxyz → (N, 4, 4) float64 object ← root (scipy, xyzw order)."""
    T = np.tile(np.eye(4), (len(root_t), 1, 1))
    T[:, :3, :3] = Rotation.from_quat(root_quat[:, [1, 2, 3, 0]].astype(np.float64)).as_matrix()
    T[:, :3, 3] = root_t
    return torch.as_tensor(T)


def save_pt(path: Path, rows: list, info: dict | None = None, **kw) -> Path:
    torch.save({"info": info if info is not None else {}, "metadata": rows}, path, **kw)
    return path


def bits(x: torch.Tensor) -> np.ndarray:
    return x.detach().contiguous().view(torch.int32).numpy()


def columns(path: Path) -> dict[str, np.ndarray]:
    """Numeric columns of a grasps file, flattened (bit-level comparisons)."""
    t = pq.read_table(path)
    out = {}
    for c in ("q", "root_t", "root_quat", "source_root"):
        out[c] = t.column(c).combine_chunks().flatten().to_numpy().view(np.int32)
    out["grasp_id"] = np.array(t.column("grasp_id").to_pylist())
    return out


# --------------------------------------------------------------------------- fixtures


def _write_params(root: Path, store: str) -> None:
    params = yaml.safe_load((REPO / "params.yaml").read_text())
    params.setdefault("hands", {})["store"] = store
    g = params.setdefault("grasps", {})
    for k, v in {"dir": "artifacts/grasps", "split": "", "format": "auto", "tolerance": 1e-3,
                 "hand_map": {}, "imports": {}}.items():
        g.setdefault(k, v)
    (root / "params.yaml").write_text(yaml.safe_dump(params))


def _project(tmp: Path, hand_dirs: list[Path]) -> Path:
    root = tmp.resolve()
    _write_params(root, "artifacts/hands.zarr")
    recs = [compute_hand_record(load_hand(d), n_points=16) for d in hand_dirs]
    write_hands(recs, root / "artifacts" / "hands.zarr", root / "artifacts" / "hands.parquet",
                project_root=root)
    return root


@pytest.fixture(scope="module")
def real_project(tmp_path_factory) -> Path:
    require_shared()
    return _project(tmp_path_factory.mktemp("real"), [SHARED_HANDS / h for h in HANDS])


@pytest.fixture(scope="module")
def gen_project(tmp_path_factory) -> Path:
    return _project(tmp_path_factory.mktemp("gen"),
                    [REPO / "data" / "hands" / n for n in ("gen_parallel_jaw",
                                                          "gen_three_finger")])


@pytest.fixture
def real(real_project, monkeypatch) -> Path:
    monkeypatch.setenv("SOMO_ROOT", str(real_project))
    return real_project


@pytest.fixture
def gen(gen_project, monkeypatch) -> Path:
    monkeypatch.setenv("SOMO_ROOT", str(gen_project))
    return gen_project


@lru_cache(maxsize=None)
def hand_info(project: str, hand: str):
    """(stored hand, float64 FK of the store's spec, finite limits) of ``hand``."""
    sh = read_hand(Path(project) / "artifacts" / "hands.zarr", hand)
    kin = HandKinematics(sh.kinematic_spec(), dtype=torch.float64)
    return sh, kin, (sh.arrays["joint_lower"], sh.arrays["joint_upper"])


@lru_cache(maxsize=None)
def reference_chain(hand: str) -> pk.Chain:
    """pytorch_kinematics on the ORIGINAL URDF, six virtual joints included."""
    urdf = next((SHARED_HANDS / hand / "robots").glob("*.urdf"))
    return pk.build_chain_from_urdf(original_urdf_fixed(urdf)).to(dtype=torch.float64)


def random_roots(layout: str, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3 | 6) float32 roots as stored: Euler XYZ (some beyond ±π, one at gimbal lock) or
    rot6d (columns rescaled, some slightly non-orthogonal: the decoder must cope)."""
    if layout == "cmap-filtered":
        e = rng.uniform(-np.pi, np.pi, size=(n, 3))
        e[::3] *= 1.9                            # unwrapped angles, as D(R,O) allows (±2π)
        e[1, 1] = np.pi / 2                       # gimbal lock
        return e.astype(np.float32)
    R = Rotation.random(n, random_state=int(rng.integers(1 << 30))).as_matrix()
    d6 = np.concatenate([R[:, :, 0], R[:, :, 1]], axis=1)
    d6[::2, :3] *= rng.uniform(0.5, 2.0, size=(len(d6[::2]), 1))
    d6[1::3] += rng.normal(scale=0.05, size=d6[1::3].shape)
    return d6.astype(np.float32)


def make_rows(project: Path, layout: str, seed: int, hands=HANDS, n: int = N_PER_HAND,
              robot=None) -> tuple[list, dict]:
    """A metadata list in ``layout`` plus the truth per row: hand, t, rot, joints, object."""
    rng = np.random.default_rng(seed)
    rows, truth = [], {"hand": [], "t": [], "rot": [], "joints": [], "object": [], "cmap": []}
    for h in hands:
        _, _, (lo, hi) = hand_info(str(project), h)
        joints = rng.uniform(lo, hi, size=(n, len(lo))).astype(np.float32)
        joints = np.clip(joints, lo.astype(np.float32), hi.astype(np.float32))
        t = rng.normal(scale=0.15, size=(n, 3)).astype(np.float32)
        rot = random_roots(layout, n, rng)
        q = torch.from_numpy(np.concatenate([t, rot, joints], axis=1))
        if layout == "cmap-filtered":
            block = q.clone()                   # D(R,O): rows are views of one (N, L) tensor
            qs = [block[i] for i in range(n)]
        else:
            qs = [q[i].clone() for i in range(n)]
        for i in range(n):
            o = OBJECTS[(i + len(truth["hand"])) % len(OBJECTS)]
            name = (ROBOT if robot is None else robot).get(h, h)
            if layout == "cmap":
                c = torch.rand(P, 1, generator=torch.Generator().manual_seed(seed * 1000 + i))
                rows.append((c, qs[i], o, name))
                truth["cmap"].append(c)
            else:
                rows.append((qs[i], o, name))
            truth["hand"].append(h)
            truth["t"].append(t[i])
            truth["rot"].append(rot[i])
            truth["joints"].append(joints[i])
            truth["object"].append(o)
    return rows, truth


def reference_poses(hand: str, layout: str, t: np.ndarray, rot: np.ndarray,
                    joints: np.ndarray, links: list[str]) -> np.ndarray:
    """(N, L, 4, 4) token-link poses in the object frame, from pytorch_kinematics on the
    original URDF and the original vectors."""
    chain = reference_chain(hand)
    n = len(t)
    if layout == "cmap-filtered":  # the six virtual joints take translation and Euler angles
        th = np.concatenate([t, rot, joints], axis=1).astype(np.float64)
        root = np.tile(np.eye(4), (n, 1, 1))
    else:                           # rot6d: compose the root matrix here
        th = np.concatenate([np.zeros((n, 6)), joints], axis=1).astype(np.float64)
        root = np.tile(np.eye(4), (n, 1, 1))
        root[:, :3, :3] = rot6d_decode(rot.astype(np.float64))
        root[:, :3, 3] = t
    fk = chain.forward_kinematics(torch.as_tensor(th))
    T = np.stack([fk[link].get_matrix().numpy() for link in links], axis=1)
    return root[:, None] @ T


# --------------------------------------------------------------------------- FK against pk


@needs_shared
@pytest.mark.parametrize("layout", LAYOUTS)
def test_imported_rows_reproduce_the_original_link_poses(real, layout, tmp_path):
    rows, truth = make_rows(real, layout, seed=LAYOUTS.index(layout))
    src = save_pt(tmp_path / f"{layout}.pt", rows, info={"cmap_func": "align_dist"})
    (tmp_path / "split.json").write_text(json.dumps(SPLIT))
    out = tmp_path / "g.parquet"
    hm = [a for m in HAND_MAP for a in ("--hand-map", m)]
    text = assert_ok(run("import", "--source", src, "--out", out, "--split",
                         tmp_path / "split.json", *hm))
    assert f"format {layout}" in text and f"imported {len(rows)}" in text
    assert "rejected 0" in text
    table, meta = read_grasps(out, real / "artifacts" / "hands.zarr")
    assert table.num_rows == len(rows)
    assert meta["pose_repr"] == "quat_wxyz" and meta["schema"] == "somo.grasps"
    assert (meta["contact_maps"] is not None) == (layout == "cmap")
    assert table.column("source_index").to_pylist() == list(range(len(rows)))
    assert set(table.column("source_format").to_pylist()) == {layout}
    assert set(table.column("is_post_sim").to_pylist()) == {layout == "cmap-filtered"}
    assert table.column("source_robot").to_pylist() == [ROBOT[h] for h in truth["hand"]]
    assert table.column("hand").to_pylist() == truth["hand"]
    want_split = [next((s for s, objs in SPLIT.items() if o in objs), "unassigned")
                  for o in truth["object"]]
    assert table.column("split").to_pylist() == want_split
    hands = np.array(truth["hand"])
    root_t = table.column("root_t").combine_chunks().flatten().to_numpy().reshape(-1, 3)
    root_q = table.column("root_quat").combine_chunks().flatten().to_numpy().reshape(-1, 4)
    q = table.column("q").to_pylist()
    for h in HANDS:
        idx = np.flatnonzero(hands == h)
        sh, kin, _ = hand_info(str(real), h)
        assert meta["hands"][h]["joint_names"] == list(sh.attrs["joint_names"])
        assert meta["hands"][h]["root_link"] == sh.attrs["root_link"]
        qh = np.array([q[i] for i in idx], dtype=np.float32)
        np.testing.assert_array_equal(qh, np.stack([truth["joints"][i] for i in idx]))
        np.testing.assert_array_equal(root_t[idx], np.stack([truth["t"][i] for i in idx]))
        assert (root_q[idx, 0] >= 0).all()
        np.testing.assert_allclose(np.linalg.norm(root_q[idx], axis=1), 1.0, atol=1e-6)
        with torch.no_grad():
            ours = kin.link_poses(torch.as_tensor(qh, dtype=torch.float64),
                                  root_pose_from(root_t[idx], root_q[idx]), mimic=False).numpy()
        ref = reference_poses(h, layout, np.stack([truth["t"][i] for i in idx]),
                              np.stack([truth["rot"][i] for i in idx]), qh,
                              list(sh.attrs["link_names"]))
        dt = np.abs(ours[..., :3, 3] - ref[..., :3, 3]).max()
        dr = np.abs(ours[..., :3, :3] - ref[..., :3, :3]).max()
        assert dt <= TOL_T and dr <= 1e-5, f"{h}: translation {dt:.3g} m, rotation {dr:.3g}"
    # mimic joints drawn freely: the violation is reported, the values kept as stored
    assert "mimic bh_j33_joint" in text and "kept as stored" in text
    assert_ok(run("grasps", "validate", out))


# --------------------------------------------------------------------------- round trips


@needs_shared
@pytest.mark.parametrize("layout", LAYOUTS)
def test_import_export_import_is_bit_exact(real, layout, tmp_path):
    rows, _ = make_rows(real, layout, seed=10 + LAYOUTS.index(layout))
    src = save_pt(tmp_path / "src.pt", rows)
    hm = [a for m in HAND_MAP for a in ("--hand-map", m)]
    assert_ok(run("import", "--source", src, "--out", tmp_path / "a.parquet", *hm))
    text = assert_ok(run("export", "--grasps", tmp_path / "a.parquet", "--out",
                         tmp_path / "back.pt"))
    assert f"as {layout}" in text and f"as stored for {len(rows)} rows" in text
    back = torch.load(tmp_path / "back.pt", weights_only=True)
    assert set(back) == {"info", "metadata"}
    assert set(back["info"]) == set(ROBOT.values())
    assert back["info"]["allegro"]["num_total"] == N_PER_HAND
    assert len(back["metadata"]) == len(rows)
    for i, (a, b) in enumerate(zip(rows, back["metadata"])):
        assert type(b) is tuple and len(b) == len(a), i
        for x, y in zip(a, b):
            if isinstance(x, torch.Tensor):
                assert x.dtype == y.dtype and x.shape == y.shape, i
                np.testing.assert_array_equal(bits(x), bits(y), err_msg=f"row {i}")
            else:
                assert x == y
    assert_ok(run("import", "--source", tmp_path / "back.pt", "--out", tmp_path / "b.parquet",
                  *hm))
    a, b = columns(tmp_path / "a.parquet"), columns(tmp_path / "b.parquet")
    for c in a:
        np.testing.assert_array_equal(a[c], b[c], err_msg=c)


@needs_shared
def test_export_to_another_layout_converts_through_matrices(real, tmp_path):
    rows, truth = make_rows(real, "cmap-filtered", seed=20)
    src = save_pt(tmp_path / "src.pt", rows)
    hm = [a for m in HAND_MAP for a in ("--hand-map", m)]
    assert_ok(run("import", "--source", src, "--out", tmp_path / "a.parquet", *hm))
    # a 3-tuple source has no contact maps: cmap 4-tuples cannot be written
    assert_one_error(run("export", "--grasps", tmp_path / "a.parquet", "--format", "cmap",
                         "--out", tmp_path / "x.pt"), "a.parquet")
    assert not (tmp_path / "x.pt").exists()
    text = assert_ok(run("export", "--grasps", tmp_path / "a.parquet", "--format", "multidex",
                         "--out", tmp_path / "md.pt", "--hand-map", "cmap_allegro=allegro_left"))
    assert f"converted for {len(rows)}" in text
    md = torch.load(tmp_path / "md.pt", weights_only=True)["metadata"]
    assert {r[2] for r in md} == {"allegro_left"} | set(ROBOT.values()) - {"allegro"}
    for (q, o, _), t, e, j in zip(md, truth["t"], truth["rot"], truth["joints"]):
        assert q.numel() == 9 + len(j)
        np.testing.assert_array_equal(bits(q[:3]), t.view(np.int32))
        np.testing.assert_array_equal(bits(q[9:]), j.view(np.int32))
        R = Rotation.from_euler("XYZ", e.astype(np.float64)).as_matrix()
        np.testing.assert_allclose(rot6d_decode(q[3:9].double().numpy()[None])[0], R,
                                   atol=1e-6)
    hm2 = hm + ["--hand-map", "allegro_left=cmap_allegro"]
    assert_ok(run("import", "--source", tmp_path / "md.pt", "--out", tmp_path / "b.parquet",
                  *hm2))
    a, b = columns(tmp_path / "a.parquet"), columns(tmp_path / "b.parquet")
    np.testing.assert_array_equal(a["q"], b["q"])              # joints bit-identical
    np.testing.assert_array_equal(a["root_t"], b["root_t"])
    qa, qb = a["root_quat"].view(np.float32), b["root_quat"].view(np.float32)
    np.testing.assert_allclose(qa, qb, atol=1e-6)
    # and back to Euler: same rotation (angles may differ by 2π or at gimbal lock)
    assert_ok(run("export", "--grasps", tmp_path / "b.parquet", "--format", "cmap-filtered",
                  "--out", tmp_path / "e.pt", "--hand-map", "cmap_allegro=allegro"))
    eu = torch.load(tmp_path / "e.pt", weights_only=True)["metadata"]
    for (q, _, _), e in zip(eu, truth["rot"]):
        np.testing.assert_allclose(Rotation.from_euler("XYZ", q[3:6].double().numpy())
                                   .as_matrix(),
                                   Rotation.from_euler("XYZ", e.astype(float)).as_matrix(),
                                   atol=1e-5)


@needs_shared
def test_contact_maps_go_to_the_sidecar_and_come_back(real, tmp_path, monkeypatch):
    # chunks of 4 maps: whole chunks take the direct store path, the tail the zarr one, and the
    # rejected map shifts every later row
    monkeypatch.setattr(cmap_import, "CMAP_CHUNK", 4)
    rows, truth = make_rows(real, "cmap", seed=30, hands=["cmap_allegro", "cmap_barrett"])
    rows[3] = (torch.full((P, 1), float("nan")),) + rows[3][1:]
    src = save_pt(tmp_path / "src.pt", rows)
    out = tmp_path / "g.parquet"
    text = assert_ok(run("import", "--source", src, "--out", out,
                         "--hand-map", "allegro=cmap_allegro", "--hand-map",
                         "barrett=cmap_barrett"))
    assert "non_finite 1" in text
    import zarr
    g = zarr.open_group(str(tmp_path / "g.cmap.zarr"), mode="r")
    maps, row = g["cmap"][...], g["row"][...]
    assert maps.shape == (len(rows) - 1, P) and maps.dtype == np.float32
    np.testing.assert_array_equal(row, np.arange(len(rows) - 1))
    keep = [c for i, c in enumerate(truth["cmap"]) if i != 3]
    np.testing.assert_array_equal(maps, np.stack([c.numpy()[:, 0] for c in keep]))
    assert g["cmap"].chunks == (4, P)
    assert raw_chunk_writer(g["cmap"]) is not None   # the direct path was available
    assert_ok(run("grasps", "validate", out))
    # and back: the exported maps are the source's, bit for bit, shape (P, 1)
    assert_ok(run("export", "--grasps", out, "--out", tmp_path / "back.pt"))
    back = torch.load(tmp_path / "back.pt", weights_only=True)["metadata"]
    assert len(back) == len(keep)
    for c, row in zip(keep, back):
        np.testing.assert_array_equal(bits(row[0]), bits(c))
    rej = read_rejects(tmp_path / "g.rejects.parquet").to_pylist()
    assert [(r["source_index"], r["reason"]) for r in rej] == [(3, "non_finite")]


# --------------------------------------------------------------------------- rejects


@needs_shared
def test_corrupt_rows_go_to_rejects_and_the_rest_imports(real, tmp_path):
    rows, truth = make_rows(real, "multidex", seed=40, hands=["cmap_allegro", "cmap_barrett"])
    sh, _, (lo, hi) = hand_info(str(real), "cmap_allegro")
    _, _, (_, hi_b) = hand_info(str(real), "cmap_barrett")
    J = len(lo)

    def q_with(i: int, fn) -> torch.Tensor:
        q = rows[i][0].clone()
        fn(q)
        return q

    bad = {
        0: ((q_with(0, lambda q: q.__setitem__(9 + 2, float("nan"))), OBJECTS[0], "allegro"),
            "non_finite"),
        1: ((torch.zeros(9 + J + 2), OBJECTS[0], "allegro"), "wrong_length"),
        2: ((rows[2][0], OBJECTS[0], "nohand"), "unknown_robot"),
        3: ((q_with(3, lambda q: q.__setitem__(9, float(hi[0]) + 0.05)), OBJECTS[1], "allegro"),
            "out_of_limits"),
        4: ((q_with(4, lambda q: q.__setitem__(slice(3, 9), 0.0)), OBJECTS[1], "allegro"),
            "bad_rotation"),
        5: ((rows[5][0], OBJECTS[1]), "malformed_row"),
    }
    for i, (row, _) in bad.items():
        rows[i] = row
    # within tolerance: kept as stored and reported
    rows[6] = (q_with(6, lambda q: q.__setitem__(9 + 1, float(hi_b[1]) + 5e-4)), OBJECTS[2],
               "barrett")
    src = save_pt(tmp_path / "src.pt", rows)
    text = assert_ok(run("import", "--source", src, "--out", tmp_path / "g.parquet",
                         "--hand-map", "allegro=cmap_allegro", "--hand-map",
                         "barrett=cmap_barrett"))
    for reason in ("non_finite 1", "wrong_length 1", "unknown_robot 1", "out_of_limits 1",
                   "bad_rotation 1", "malformed_row 1", f"imported {len(rows) - 6}",
                   "rejected 6"):
        assert reason in text, (reason, text)
    assert "outside the limits within tolerance" in text
    rej = read_rejects(tmp_path / "g.rejects.parquet")
    got = {r["source_index"]: r["reason"] for r in rej.to_pylist()}
    assert got == {i: reason for i, (_, reason) in bad.items()}
    details = {r["source_index"]: r["detail"] for r in rej.to_pylist()}
    assert sh.attrs["joint_names"][0] in details[3] and "tolerance" in details[3]
    assert "nohand" in details[2]
    table, _ = read_grasps(tmp_path / "g.parquet")
    assert sorted(table.column("source_index").to_pylist()) == \
        [i for i in range(len(rows)) if i not in bad]
    q6 = table.filter(pa.compute.equal(table.column("source_index"), 6)).column("q")[0]
    assert q6.as_py()[1] == float(np.float32(hi_b[1] + 5e-4))  # as stored, not clamped


@needs_shared
def test_ambiguous_layout_needs_format(real, tmp_path):
    rows_md, _ = make_rows(real, "multidex", seed=50, hands=["cmap_allegro"], n=4)
    rows_eu, _ = make_rows(real, "cmap-filtered", seed=51, hands=["cmap_allegro"], n=4)
    src = save_pt(tmp_path / "mixed.pt", rows_md + rows_eu)
    hm = ("--hand-map", "allegro=cmap_allegro")
    line = assert_one_error(run("import", "--source", src, "--out", tmp_path / "g.parquet",
                                *hm), "mixed.pt")
    assert "--format" in line and "ambiguous" in line
    text = assert_ok(run("import", "--source", src, "--out", tmp_path / "g.parquet", *hm,
                         "--format", "multidex"))
    assert "imported 4" in text and "wrong_length 4" in text
    # one odd row among many is a reject, not an ambiguity
    rows, _ = make_rows(real, "multidex", seed=52, hands=["cmap_allegro"], n=12)
    rows[5] = rows_eu[0]
    text = assert_ok(run("import", "--source", save_pt(tmp_path / "one.pt", rows), "--out",
                         tmp_path / "h.parquet", *hm))
    assert "format multidex" in text and "wrong_length 1" in text


# --------------------------------------------------------------------------- bad input


class NeedsCode:
    """Pickled by reference to this module: weights_only loading refuses it."""


def _bad_inputs(project: Path, tmp: Path) -> dict[str, tuple[Path, tuple[str, ...], str]]:
    hand = "gen_three_finger"
    sh, _, (lo, hi) = hand_info(str(project), hand)
    J = len(lo)
    good_q = torch.cat([torch.zeros(9), torch.as_tensor((lo + hi) / 2, dtype=torch.float32)])
    (tmp / "not_torch.pt").write_text("this is not a torch file\n")
    torch.save({"metadata": [NeedsCode()]}, tmp / "needs_code.pt")
    torch.save({"info": {}, "rows": []}, tmp / "no_metadata.pt")
    save_pt(tmp / "no_hand.pt", [(good_q.clone(), OBJECTS[0], "mystery_hand")] * 3)
    save_pt(tmp / "all_wrong.pt", [(torch.zeros(9 + J + 3), OBJECTS[0], hand)] * 4)
    nan_q = good_q.clone()
    nan_q[9] = float("nan")
    save_pt(tmp / "all_nan.pt", [(nan_q.clone(), OBJECTS[0], hand) for _ in range(3)])
    return {
        "not a torch file": (tmp / "not_torch.pt", (), "not a torch file"),
        "needs code": (tmp / "needs_code.pt", (), "re-save it with plain containers"),
        "no metadata": (tmp / "no_metadata.pt", (), "'metadata'"),
        "robot with no hand": (tmp / "no_hand.pt", (), "--hand-map"),
        "wrong length everywhere": (tmp / "all_wrong.pt", (), "expected"),
        "every row rejected": (tmp / "all_nan.pt", (), "non_finite 3"),
        "unknown hand in --hand-map": (tmp / "no_hand.pt", ("--hand-map", "mystery_hand=nope"),
                                       "nope"),
    }


@pytest.mark.parametrize("case", ["not a torch file", "needs code", "no metadata",
                                  "robot with no hand", "wrong length everywhere",
                                  "every row rejected", "unknown hand in --hand-map"])
def test_bad_input_exits_2_with_one_error_line(gen, case, tmp_path):
    path, extra, needle = _bad_inputs(gen, tmp_path)[case]
    out = tmp_path / "g.parquet"
    r = run("import", "--source", path, "--out", out, *extra)
    name = "hands.zarr" if case == "unknown hand in --hand-map" else path.name
    line = assert_one_error(r, name)
    assert needle in line, line
    assert not out.exists() and not (tmp_path / "g.rejects.parquet").exists()


def test_split_file_errors(gen, tmp_path):
    src = _bad_inputs(gen, tmp_path)["robot with no hand"][0]
    (tmp_path / "bad.json").write_text('{"train": ["a"],\n "validate": [}')
    line = assert_one_error(run("import", "--source", src, "--split", tmp_path / "bad.json"),
                            "bad.json:2")
    assert "JSON" in line
    (tmp_path / "both.json").write_text(json.dumps({"train": ["a"], "validate": ["a"]}))
    assert "both" in assert_one_error(run("import", "--source", src, "--split",
                                          tmp_path / "both.json"), "both.json")


# --------------------------------------------------------------------------- readers


def test_fast_reader_and_torch_load_fallback_agree(gen, tmp_path):
    """The restricted zip reader and torch.load (legacy, non-zip file) give the same rows;
    float64 q is cast with a warning."""
    hand = "gen_parallel_jaw"
    _, _, (lo, hi) = hand_info(str(gen), hand)
    rng = np.random.default_rng(60)
    R = Rotation.random(5, random_state=60).as_matrix()
    q = np.concatenate([rng.normal(size=(5, 3)) * 0.1, R[:, :, 0], R[:, :, 1],
                        rng.uniform(lo, hi, size=(5, len(lo)))], axis=1).astype(np.float32)
    block = torch.from_numpy(q)
    rows = [(block[i], OBJECTS[i % 2], hand) for i in range(5)]
    save_pt(tmp_path / "zip.pt", rows)
    save_pt(tmp_path / "legacy.pt", rows, _use_new_zipfile_serialization=False)
    tf_fast, tf_slow = TorchFile(tmp_path / "zip.pt"), TorchFile(tmp_path /
                                                                             "legacy.pt")
    assert tf_fast.fast and not tf_slow.fast
    for tf in (tf_fast, tf_slow):
        col = tf.column([r[0] for r in tf.obj["metadata"]])
        assert col.ok.all() and (col.numel == q.shape[1]).all()
        np.testing.assert_array_equal(tf.gather(col, np.arange(5)[::-1], q.shape[1]), q[::-1])
        tf.close()
    text_fast = assert_ok(run("import", "--source", tmp_path / "zip.pt", "--out",
                              tmp_path / "a.parquet"))
    text_slow = assert_ok(run("import", "--source", tmp_path / "legacy.pt", "--out",
                              tmp_path / "b.parquet"))
    assert "read with torch.load" in text_slow and "read with torch.load" not in text_fast
    a, b = columns(tmp_path / "a.parquet"), columns(tmp_path / "b.parquet")
    for c in a:
        np.testing.assert_array_equal(a[c], b[c], err_msg=c)
    save_pt(tmp_path / "f64.pt", [(r[0].double(), r[1], r[2]) for r in rows])
    r = run("import", "--source", tmp_path / "f64.pt", "--out", tmp_path / "c.parquet")
    assert_ok(r)
    assert "cast to float32" in r.stderr
    np.testing.assert_array_equal(columns(tmp_path / "c.parquet")["q"], a["q"])


def test_zip_index_matches_the_zip_reader(gen, tmp_path):
    rows = [(torch.rand(7 + i % 3), "o", "r") for i in range(300)]
    path = save_pt(tmp_path / "many.pt", rows)
    tf = TorchFile(path)
    z = tf._zip
    assert z, "the central directory of a torch.save file parses"
    reader = torch._C.PyTorchFileReader(str(path))
    for k in np.flatnonzero(z.lut >= 0).tolist():
        name = f"data/{k}"
        assert (z.data[z.lut[k]], z.size[z.lut[k]]) == (reader.get_record_offset(name),
                                                         reader.get_record_size(name))
    tf.close()


# --------------------------------------------------------------------------- validate, stats


def _import_gen(gen: Path, tmp: Path, n: int = 8) -> Path:
    hand = "gen_three_finger"
    _, _, (lo, hi) = hand_info(str(gen), hand)
    rng = np.random.default_rng(70)
    e = rng.uniform(-3, 3, size=(n, 3))
    q = np.concatenate([rng.normal(size=(n, 3)) * 0.1, e,
                        rng.uniform(lo, hi, size=(n, len(lo)))], axis=1).astype(np.float32)
    rows = [(torch.from_numpy(q[i]).clone(), OBJECTS[i % 3], hand) for i in range(n)]
    (tmp / "split.json").write_text(json.dumps(SPLIT))
    out = tmp / "g.parquet"
    assert_ok(run("import", "--source", save_pt(tmp / "src.pt", rows), "--out", out,
                  "--split", tmp / "split.json"))
    return out


def _rewrite(path: Path, table: pa.Table | None = None, meta_fn=None) -> None:
    t = pq.read_table(path)
    meta = json.loads(t.schema.metadata[META_KEY])
    if meta_fn:
        meta_fn(meta)
    t = (table if table is not None else t).replace_schema_metadata(
        {META_KEY: json.dumps(meta).encode()})
    pq.write_table(t, path)


def test_validate_passes_then_catches_tampering(gen, tmp_path):
    out = _import_gen(gen, tmp_path)
    text = assert_ok(run("grasps", "validate", out))
    assert text.startswith("ok: ") and "8 grasps" in text

    def swap_joints(meta):
        names = meta["hands"]["gen_three_finger"]["joint_names"]
        names[0], names[1] = names[1], names[0]

    bad = tmp_path / "names.parquet"
    bad.write_bytes(out.read_bytes())
    _rewrite(bad, meta_fn=swap_joints)
    line = assert_one_error(run("grasps", "validate", bad), "names.parquet")
    names = read_hand(gen / "artifacts" / "hands.zarr", "gen_three_finger").attrs["joint_names"]
    assert "gen_three_finger" in line and names[0] in line and names[1] in line

    bad = tmp_path / "hash.parquet"
    bad.write_bytes(out.read_bytes())
    _rewrite(bad, meta_fn=lambda m: m["hands"]["gen_three_finger"].update(content_hash="0" * 64))
    assert "content hash" in assert_one_error(run("grasps", "validate", bad), "hash.parquet")

    bad = tmp_path / "q.parquet"
    bad.write_bytes(out.read_bytes())
    t = pq.read_table(out)
    q = t.column("q").to_pylist()
    q[2][0] += 0.01
    _rewrite(bad, t.set_column(t.schema.get_field_index("q"), "q",
                               pa.array(q, pa.list_(pa.float32()))))
    assert "grasp_id" in assert_one_error(run("grasps", "validate", bad), "q.parquet")

    bad = tmp_path / "quat.parquet"
    bad.write_bytes(out.read_bytes())
    rq = np.array(t.column("root_quat").to_pylist(), np.float32) * 1.01
    _rewrite(bad, t.set_column(t.schema.get_field_index("root_quat"), "root_quat",
                               pa.FixedSizeListArray.from_arrays(pa.array(rq.ravel()), 4)))
    assert "unit quaternion" in assert_one_error(run("grasps", "validate", bad),
                                                 "quat.parquet")


def test_stats_prints_counts(gen, tmp_path):
    out = _import_gen(gen, tmp_path, n=9)
    text = assert_ok(run("grasps", "stats", out))
    assert "9 grasps" in text
    lines = {tuple(ln.split()[:3]): int(ln.split()[3]) for ln in text.splitlines()
             if ln.startswith("gen_three_finger ")}
    assert lines == {("gen_three_finger", "contactdb+apple", "validate"): 3,
                     ("gen_three_finger", "contactdb+cube_small", "train"): 3,
                     ("gen_three_finger", "ycb+pear", "train"): 3}
    assert "per split: train 6, validate 3" in text


def test_read_grasps_refuses_a_store_whose_hand_changed(gen, tmp_path):
    out = _import_gen(gen, tmp_path)
    other = tmp_path / "other.zarr"
    write_hands([compute_hand_record(load_hand(REPO / "data" / "hands" / "gen_four_finger",
                                               name="gen_three_finger"), n_points=8)],
                other, tmp_path / "other.parquet", project_root=tmp_path)
    line = assert_one_error(run("grasps", "validate", out, "--store", other), "g.parquet")
    assert "gen_three_finger" in line and "joint names differ" in line


# --------------------------------------------------------------------------- pure functions


def test_rotation_kernels_match_pipeline_rotations():
    rng = np.random.default_rng(80)
    e = rng.uniform(-2 * np.pi, 2 * np.pi, size=(500, 3))
    e[:5, 1] = np.pi / 2
    R = cf.rotation_to_matrix(e, "euler_xyz")
    np.testing.assert_allclose(R, rt.euler_xyz_to_matrix(torch.as_tensor(e)).numpy(),
                               atol=1e-12)
    np.testing.assert_allclose(R, Rotation.from_euler("XYZ", e).as_matrix(), atol=1e-12)
    d6 = rng.normal(size=(500, 6))
    np.testing.assert_allclose(cf.rotation_to_matrix(d6, "rot6d"),
                               rt.rot6d_to_matrix(torch.as_tensor(d6)).numpy(), atol=1e-12)
    np.testing.assert_allclose(cf.rotation_to_matrix(d6, "rot6d"), rot6d_decode(d6), atol=1e-12)
    Rq = np.concatenate([Rotation.random(500, random_state=80).as_matrix(),
                         np.stack([np.diag(d) for d in ([1, -1, -1], [-1, 1, -1], [-1, -1, 1],
                                                        [1, 1, 1])]),
                         Rotation.from_rotvec(rng.normal(size=(20, 3)) * 1e-9).as_matrix(),
                         Rotation.from_rotvec(_near_pi(rng, 20)).as_matrix()])
    q = cf.matrix_to_quat(Rq).astype(np.float64)            # float32, the stored form
    ref = Rotation.from_matrix(Rq).as_quat()[:, [3, 0, 1, 2]]
    assert (q[:, 0] >= 0).all()
    d = np.minimum(np.abs(q - ref).max(1), np.abs(q + ref).max(1))  # sign free only at w = 0
    assert d.max() < 1e-7
    np.testing.assert_allclose(Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix(), Rq,
                               atol=1e-6)
    assert not cf.not_rotation(Rq).any()
    assert cf.not_rotation(np.stack([np.diag([1, 1, -1.0]), 2 * np.eye(3)])).all()


def _near_pi(rng, n):
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    return axis * (np.pi - rng.uniform(0, 1e-7, size=(n, 1)))


def test_layout_detection_rules():
    J = np.array([16, 16, 16, 16, 8, -1])
    arity = np.array([4, 3, 3, 3, 3, 3])
    length = np.array([25, 22, 25, 22, 14, 22])
    fits = cf.fitting_layouts(arity, length, J)
    assert fits.tolist() == [[True, False, False], [False, True, False], [False, False, True],
                             [False, True, False], [False, True, False],
                             [False, False, False]]
    layout, ok = cf.choose_layout(arity[1:5], length[1:5], J[1:5], None)
    assert layout.name == "cmap-filtered" and ok.tolist() == [True, False, True, True]
    with pytest.raises(Exception, match="--format"):
        cf.choose_layout(np.array([3, 3]), np.array([22, 25]), np.array([16, 16]), None)
    layout, ok = cf.choose_layout(np.array([3, 3]), np.array([22, 25]), np.array([16, 16]),
                                  "multidex")
    assert layout.name == "multidex" and ok.tolist() == [False, True]
    assert cf.choose_layout(np.array([3]), np.array([7]), np.array([16]), None)[0] is None


def test_export_rotation_reuses_only_matching_source_values():
    rng = np.random.default_rng(90)
    e = rng.uniform(-3, 3, size=(6, 3)).astype(np.float32)
    quat = cf.root_quaternions(e, "euler_xyz")
    src = np.full((6, 6), np.nan, np.float32)
    src[:, :3] = e
    form = np.full(6, "euler_xyz")
    quat_changed = quat.copy()
    quat_changed[0] = cf.root_quaternions(e[1:2] + 0.1, "euler_xyz")[0]
    out, reused = cf.export_rotation(quat_changed, src, form, "euler_xyz")
    assert reused.tolist() == [False] + [True] * 5
    np.testing.assert_array_equal(out[1:].view(np.int32), e[1:].view(np.int32))
    np.testing.assert_allclose(cf.rotation_to_matrix(out[:1], "euler_xyz"),
                               cf.quat_to_matrix(quat_changed[:1]), atol=1e-6)
    out6, reused6 = cf.export_rotation(quat, src, form, "rot6d")
    assert not reused6.any() and out6.shape == (6, 6)
    np.testing.assert_allclose(cf.rotation_to_matrix(out6, "rot6d"), cf.rotation_to_matrix(e, "euler_xyz"),
                               atol=1e-6)
