"""Tests for pipeline.hands.generator, checked with independent libraries
(yourdfpy, pybullet, trimesh, lxml, scipy)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pybullet as p
import pytest
import trimesh
import yourdfpy
from lxml import etree
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from pipeline.hands.generator import (
    PRESETS,
    FingerSpec,
    HandSpec,
    change_phalanges,
    preset,
    remove_finger,
    write_hand,
)

ARTICULATED = [n for n in PRESETS if n != "parallel_jaw"]


# --------------------------------------------------------------------------- helpers


def expected(spec: HandSpec) -> dict[str, int]:
    """Counts implied by a spec, computed here independently of the generator."""
    if spec.kind == "parallel_jaw":
        return {"links": 5, "joints": 4, "movable": 2, "mimic": 1, "revolute": 0, "prismatic": 2}
    links, movable, mimic = 1, 0, 0
    for f in spec.fingers:
        extra = int(f.opposition) + int(f.abduction)
        links += extra + f.n_phalanges + 1  # (+ intermediate links) + phalanges + tip
        movable += extra + f.n_phalanges
        mimic += int(f.distal_coupling is not None) + int(f.abduction_mimic is not None)
    return {"links": links, "joints": links - 1, "movable": movable, "mimic": mimic,
            "revolute": movable, "prismatic": 0}


def prefix(spec: HandSpec, i: int) -> str:
    return "thumb" if spec.fingers[i].opposition else f"finger{i}"


def parse(urdf_path: Path) -> etree._Element:
    return etree.parse(str(urdf_path)).getroot()


def load_yourdfpy(path: Path) -> yourdfpy.URDF:
    return yourdfpy.URDF.load(str(path), build_collision_scene_graph=True, load_collision_meshes=True)


def tip_pos(urdf: yourdfpy.URDF, link: str, cfg: dict[str, float] | None = None) -> np.ndarray:
    zero = {j: 0.0 for j in urdf.actuated_joint_names}
    zero.update(cfg or {})
    urdf.update_cfg(zero)
    return urdf.get_transform(link)[:3, 3].copy()


def base_pose(f: FingerSpec) -> tuple[np.ndarray, np.ndarray]:
    """Finger base frame (rotation, translation) in the palm frame; URDF rpy == scipy 'xyz'."""
    return Rotation.from_euler("xyz", f.base_rpy).as_matrix(), np.asarray(f.base_xyz, float)


@pytest.fixture(scope="module")
def written(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("hands")
    return {name: write_hand(preset(name), root / name) for name in PRESETS}


@pytest.fixture()
def bullet():
    cid = p.connect(p.DIRECT)
    yield cid
    p.disconnect(cid)


# --------------------------------------------------------------------------- loading / structure


@pytest.mark.parametrize("name", PRESETS)
def test_files_and_mesh_references(written, name):
    urdf_path = written[name]
    assert urdf_path.name == f"{name}.urdf" and urdf_path.is_file()
    folder = urdf_path.parent
    root = parse(urdf_path)
    files = [m.get("filename") for m in root.iter("mesh")]
    assert files and all(f.startswith("meshes/") and f.endswith(".stl") for f in files)
    for f in files:
        assert (folder / f).is_file()
        mesh = trimesh.load(folder / f, force="mesh")
        assert 0 < len(mesh.faces) <= 500 and mesh.is_watertight
    # every link with a visual has a collision with the same mesh
    for link in root.iter("link"):
        vis = [m.get("filename") for m in link.findall("visual/geometry/mesh")]
        col = [m.get("filename") for m in link.findall("collision/geometry/mesh")]
        assert vis == col
    total = sum(x.stat().st_size for x in folder.rglob("*") if x.is_file())
    assert total < 300_000
    assert not list(folder.parent.glob(f".{name}.*")), "temporary directory left behind"


@pytest.mark.parametrize("name", PRESETS)
def test_yourdfpy_loads_with_meshes(written, name):
    spec = preset(name)
    urdf = load_yourdfpy(written[name])
    exp = expected(spec)
    root = parse(written[name])
    n_mesh_links = sum(1 for link in root.iter("link") if link.find("visual") is not None)
    assert len(urdf.scene.geometry) == n_mesh_links
    assert len(urdf.collision_scene.geometry) == n_mesh_links
    assert len(urdf.robot.links) == exp["links"]
    assert len(urdf.robot.joints) == exp["joints"]
    assert urdf.base_link == "palm"
    movable = [j for j in urdf.robot.joints if j.type != "fixed"]
    assert len(movable) == exp["movable"]
    assert sum(j.mimic is not None for j in movable) == exp["mimic"]
    assert len(urdf.actuated_joint_names) == exp["movable"] - exp["mimic"]
    assert sum(j.type == "revolute" for j in movable) == exp["revolute"]
    assert sum(j.type == "prismatic" for j in movable) == exp["prismatic"]
    names = [link.name for link in urdf.robot.links] + [j.name for j in urdf.robot.joints]
    assert len(set(names)) == len(names)
    for j in movable:
        assert j.limit is not None and j.limit.lower <= j.limit.upper
        assert j.limit.effort > 0 and j.limit.velocity > 0
        assert j.dynamics is not None and float(j.dynamics.damping) == pytest.approx(0.1)


@pytest.mark.parametrize("name", PRESETS)
def test_inertials_are_physical(written, name):
    urdf = load_yourdfpy(written[name])
    folder = written[name].parent
    for link in urdf.robot.links:
        inert = link.inertial
        assert inert is not None and inert.mass > 0
        tensor = np.asarray(inert.inertia)
        assert np.allclose(tensor, tensor.T)
        eig = np.linalg.eigvalsh(tensor)
        assert eig.min() > 0
        assert eig.max() <= eig.sum() - eig.max() + 1e-12  # triangle inequality
        if link.visuals:
            mesh = trimesh.load(folder / link.visuals[0].geometry.mesh.filename, force="mesh")
            assert inert.mass == pytest.approx(1000.0 * mesh.volume, rel=1e-6)


@pytest.mark.parametrize("name", PRESETS)
def test_pybullet_loads(written, name, bullet):
    spec = preset(name)
    exp = expected(spec)
    body = p.loadURDF(str(written[name]), useFixedBase=True, physicsClientId=bullet)
    assert body >= 0
    n = p.getNumJoints(body, physicsClientId=bullet)
    assert n == exp["joints"]
    info = [p.getJointInfo(body, k, physicsClientId=bullet) for k in range(n)]
    types = [i[2] for i in info]
    assert types.count(p.JOINT_REVOLUTE) == exp["revolute"]
    assert types.count(p.JOINT_PRISMATIC) == exp["prismatic"]
    assert types.count(p.JOINT_FIXED) == exp["joints"] - exp["movable"]
    for i in info:
        if i[2] != p.JOINT_FIXED:
            assert i[8] <= i[9]  # lower <= upper
        assert p.getDynamicsInfo(body, i[0], physicsClientId=bullet)[0] > 0  # mass
    # no two non-adjacent links interpenetrate at the zero configuration
    other = p.loadURDF(str(written[name]), useFixedBase=True, physicsClientId=bullet)
    parent = {i[0]: i[16] for i in info}
    for a in range(-1, n):
        for b in range(a + 1, n):
            if parent[b] == a:
                continue
            pts = p.getClosestPoints(body, other, 0.0, linkIndexA=a, linkIndexB=b, physicsClientId=bullet)
            assert not pts or min(pt[8] for pt in pts) > -5e-4, (a, b)


@pytest.mark.parametrize("name", PRESETS)
def test_pybullet_and_yourdfpy_fk_agree(written, name, bullet):
    rng = np.random.default_rng(1234)
    urdf = load_yourdfpy(written[name])
    body = p.loadURDF(str(written[name]), useFixedBase=True, physicsClientId=bullet)
    jmap = urdf.joint_map
    cfg = {j: rng.uniform(jmap[j].limit.lower, jmap[j].limit.upper) for j in urdf.actuated_joint_names}
    urdf.update_cfg(cfg)
    values = dict(cfg)
    for j in urdf.robot.joints:  # resolve mimic joints for pybullet, which ignores <mimic>
        if j.mimic is not None:
            values[j.name] = j.mimic.multiplier * cfg[j.mimic.joint] + j.mimic.offset
    for k in range(p.getNumJoints(body, physicsClientId=bullet)):
        info = p.getJointInfo(body, k, physicsClientId=bullet)
        jname = info[1].decode()
        if jname in values:
            p.resetJointState(body, k, values[jname], physicsClientId=bullet)
    for k in range(p.getNumJoints(body, physicsClientId=bullet)):
        link = p.getJointInfo(body, k, physicsClientId=bullet)[12].decode()
        pos = p.getLinkState(body, k, computeForwardKinematics=True, physicsClientId=bullet)[4]
        assert np.allclose(pos, urdf.get_transform(link)[:3, 3], atol=1e-6), link


# --------------------------------------------------------------------------- kinematics


@pytest.mark.parametrize("name", ARTICULATED)
def test_flexion_curls_towards_plus_y(written, name):
    spec = preset(name)
    urdf = load_yourdfpy(written[name])
    actuated = set(urdf.actuated_joint_names)
    for i, f in enumerate(spec.fingers):
        pre = prefix(spec, i)
        rot, trans = base_pose(f)
        rest = tip_pos(urdf, f"{pre}_tip")
        rest_local = rot.T @ (rest - trans)
        # straight finger along local +z, length = sum(lengths) to the tip-sphere centre
        assert np.allclose(rest_local, [0.0, 0.0, sum(f.lengths)], atol=1e-9)
        for k in range(1, f.n_phalanges + 1):
            joint = f"{pre}_flex{k}"
            if joint not in actuated:
                continue  # mimic (distal coupling) joint, driven by its source
            q = 0.5 * urdf.joint_map[joint].limit.upper
            bent = rot.T @ (tip_pos(urdf, f"{pre}_tip", {joint: q}) - trans)
            assert bent[1] > rest_local[1] + 1e-3, joint
            assert abs(bent[0]) < 1e-9  # flexion stays in the finger's y-z plane
            if np.allclose(f.base_rpy, 0.0):  # palm-aligned: also palm +y
                assert tip_pos(urdf, f"{pre}_tip", {joint: q})[1] > rest[1] + 1e-3


def test_three_finger_opposing_finger_closes_towards_others(written):
    spec = preset("three_finger")
    urdf = load_yourdfpy(written["three_finger"])
    closed = {f"finger{i}_flex1": 1.0 for i in range(3)}
    tips = {i: tip_pos(urdf, f"finger{i}_tip", closed) for i in range(3)}
    rest = {i: tip_pos(urdf, f"finger{i}_tip") for i in range(3)}
    assert tips[0][1] > rest[0][1] and tips[1][1] > rest[1][1]
    assert tips[2][1] < rest[2][1]
    # spread: finger1 mirrors finger0 (mimic multiplier -1)
    assert urdf.joint_map["finger1_abduct"].mimic.joint == "finger0_abduct"
    cfg = {"finger0_abduct": 0.4, "finger0_flex1": 1.0, "finger1_flex1": 1.0}
    a, b = tip_pos(urdf, "finger0_tip", cfg), tip_pos(urdf, "finger1_tip", cfg)
    assert a[0] == pytest.approx(-b[0]) and a[1] == pytest.approx(b[1])
    assert abs(a[0]) < abs(tip_pos(urdf, "finger0_tip", closed)[0])  # converge to pinch
    assert len(spec.fingers) == 3 and not any(f.opposition for f in spec.fingers)


@pytest.mark.parametrize("name", ["four_finger", "five_finger"])
def test_thumb_opposes(written, name):
    spec = preset(name)
    urdf = load_yourdfpy(written[name])
    thumb = next(f for f in spec.fingers if f.opposition)
    rest = tip_pos(urdf, "thumb_tip")
    assert rest[0] > spec.palm_size[0] / 2  # on the side of the palm
    hi = urdf.joint_map["thumb_oppose"].limit.upper
    opposed = tip_pos(urdf, "thumb_tip", {"thumb_oppose": hi})
    assert opposed[1] > rest[1] + 0.02  # swings in front of the palm (+y)
    assert abs(opposed[0]) < abs(rest[0])
    # with opposition, flexion curls the thumb across the palm (towards -x)
    curled = tip_pos(urdf, "thumb_tip", {"thumb_oppose": hi, "thumb_flex1": 0.8})
    assert curled[0] < opposed[0] - 0.01
    # some reachable configuration brings thumb tip and index tip into contact
    rng = np.random.default_rng(7)
    joints = [j for j in urdf.actuated_joint_names if j.startswith(("thumb", "finger0"))]
    bounds = [(urdf.joint_map[j].limit.lower, urdf.joint_map[j].limit.upper) for j in joints]

    def tip_distance(q: np.ndarray) -> float:
        thumb_tip = tip_pos(urdf, "thumb_tip", dict(zip(joints, q)))
        return float(np.linalg.norm(thumb_tip - urdf.get_transform("finger0_tip")[:3, 3]))

    starts = [np.array([rng.uniform(lo, hi) for lo, hi in bounds]) for _ in range(60)]
    x0 = min(starts, key=tip_distance)
    res = minimize(tip_distance, x0, bounds=bounds, method="L-BFGS-B", options={"maxiter": 60})
    assert res.fun < thumb.radius + spec.fingers[0].radius


def test_five_finger_distal_coupling_and_sizes(written):
    spec = preset("five_finger")
    assert spec.palm_size == pytest.approx((0.09, 0.025, 0.10))
    for f in spec.fingers:
        assert 0.07 <= sum(f.lengths) + f.radius <= 0.11
    urdf = load_yourdfpy(written["five_finger"])
    for i in range(4):
        mimic = urdf.joint_map[f"finger{i}_flex3"].mimic
        assert mimic.joint == f"finger{i}_flex2" and mimic.multiplier == pytest.approx(0.7)
    urdf.update_cfg({**{j: 0.0 for j in urdf.actuated_joint_names}, "finger0_flex2": 1.0})
    rel = np.linalg.inv(urdf.get_transform("finger0_link2")) @ urdf.get_transform("finger0_link3")
    angle = Rotation.from_matrix(rel[:3, :3]).as_rotvec()
    assert angle == pytest.approx([-0.7, 0.0, 0.0], abs=1e-9)  # about -x by 0.7 rad


def test_phalanx_mesh_placement(written):
    spec = preset("five_finger")
    folder = written["five_finger"].parent
    f = spec.fingers[0]
    for k, length in enumerate(f.lengths, start=1):
        m = trimesh.load(folder / "meshes" / f"finger0_link{k}.stl", force="mesh")
        lo, hi = m.bounds
        assert lo == pytest.approx([-f.radius, -f.radius, -f.radius], abs=1e-6)
        assert hi == pytest.approx([f.radius, f.radius, length + f.radius], abs=1e-6)  # STL stores float32


def test_parallel_jaw(written):
    spec = preset("parallel_jaw")
    root = parse(written["parallel_jaw"])
    assert len(root.findall("joint/mimic")) == 1
    mimic = root.find("joint/mimic")
    assert mimic.get("joint") == "finger0_slide"
    assert float(mimic.get("multiplier")) == 1.0 and float(mimic.get("offset")) == 0.0
    urdf = load_yourdfpy(written["parallel_jaw"])
    assert urdf.actuated_joint_names == ["finger0_slide"]
    j0, j1 = urdf.joint_map["finger0_slide"], urdf.joint_map["finger1_slide"]
    assert j0.type == j1.type == "prismatic"
    assert (j0.limit.lower, j0.limit.upper) == pytest.approx((0.0, spec.jaw_stroke))
    prev_gap = None
    for q in np.linspace(0.0, spec.jaw_stroke, 5):
        urdf.update_cfg([q])
        t0, t1 = urdf.get_transform("finger0_tip"), urdf.get_transform("finger1_tip")
        # jaws slide along +x / -x and pads face each other
        assert t0[:3, 0] @ (t1[:3, 3] - t0[:3, 3]) > 0 and t1[:3, 0] @ (t0[:3, 3] - t1[:3, 3]) > 0
        assert np.allclose(t0[:3, 0], [1, 0, 0]) and np.allclose(t1[:3, 0], [-1, 0, 0])
        gap = t1[0, 3] - t0[0, 3]
        if prev_gap is not None:
            assert gap < prev_gap
        prev_gap = gap
        assert t0[1, 3] == pytest.approx(t1[1, 3]) and t0[2, 3] == pytest.approx(t1[2, 3])
    # at full stroke the pad surfaces touch (measured on the meshes)
    urdf.update_cfg([spec.jaw_stroke])
    folder = written["parallel_jaw"].parent
    pads = []
    for i in range(2):
        m = trimesh.load(folder / "meshes" / f"finger{i}_tip.stl", force="mesh")
        m.apply_transform(urdf.get_transform(f"finger{i}_tip"))
        pads.append(m.bounds)
    assert pads[1][0][0] - pads[0][1][0] == pytest.approx(0.0, abs=1e-6)
    urdf.update_cfg([0.0])
    assert urdf.get_transform("finger1_tip")[0, 3] - urdf.get_transform("finger0_tip")[0, 3] == pytest.approx(
        2 * spec.jaw_stroke + 2 * 0.003
    )


def test_parallel_jaw_pybullet_prismatic(written, bullet):
    body = p.loadURDF(str(written["parallel_jaw"]), useFixedBase=True, physicsClientId=bullet)
    info = {p.getJointInfo(body, k, physicsClientId=bullet)[1].decode(): p.getJointInfo(body, k, physicsClientId=bullet)
            for k in range(p.getNumJoints(body, physicsClientId=bullet))}
    for j in ("finger0_slide", "finger1_slide"):
        assert info[j][2] == p.JOINT_PRISMATIC
        assert info[j][9] == pytest.approx(0.04)


# --------------------------------------------------------------------------- determinism / writing


def _tree_bytes(folder: Path) -> dict[str, bytes]:
    return {str(x.relative_to(folder)): x.read_bytes() for x in sorted(folder.rglob("*")) if x.is_file()}


@pytest.mark.parametrize("name", PRESETS)
def test_deterministic(tmp_path, name):
    a = write_hand(preset(name), tmp_path / "a")
    b = write_hand(preset(name), tmp_path / "b")
    ta, tb = _tree_bytes(a.parent), _tree_bytes(b.parent)
    assert ta.keys() == tb.keys() and ta == tb
    c = write_hand(preset(name), tmp_path / "a", overwrite=True)
    assert _tree_bytes(c.parent) == ta


def test_overwrite_refusal(tmp_path):
    out = tmp_path / "hand"
    write_hand(preset("three_finger"), out)
    before = _tree_bytes(out)
    with pytest.raises(ValueError):
        write_hand(preset("five_finger"), out)
    assert _tree_bytes(out) == before
    (out / "stale.txt").write_text("x")
    path = write_hand(preset("five_finger"), out, overwrite=True)
    assert path == out / "five_finger.urdf" and path.is_file()
    assert not (out / "stale.txt").exists() and not (out / "three_finger.urdf").exists()
    assert sorted(x.name for x in tmp_path.iterdir()) == ["hand"]
    empty = tmp_path / "empty"
    empty.mkdir()
    assert write_hand(preset("parallel_jaw"), empty).is_file()
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError):
        write_hand(preset("parallel_jaw"), tmp_path / "file", overwrite=True)


def test_invalid_specs(tmp_path):
    with pytest.raises(ValueError):
        preset("six_finger")
    good = preset("four_finger")
    bad_finger = FingerSpec(n_phalanges=2, lengths=(0.03,), radius=0.01, base_xyz=(0, 0, 0.1),
                            base_rpy=(0, 0, 0), abduction=False)
    for bad in (
        HandSpec(name="x", palm_size=(0.1, 0.02, 0.1), fingers=(bad_finger,)),
        HandSpec(name="bad name", palm_size=good.palm_size, fingers=good.fingers),
        HandSpec(name="x", palm_size=good.palm_size, fingers=()),
        HandSpec(name="x", palm_size=good.palm_size, fingers=good.fingers, kind="parallel_jaw"),
    ):
        with pytest.raises(ValueError):
            write_hand(bad, tmp_path / "bad")
    assert not (tmp_path / "bad").exists()


# --------------------------------------------------------------------------- design-study edits


@pytest.mark.parametrize("name", ARTICULATED)
def test_remove_finger(tmp_path, name, bullet):
    spec = preset(name)
    for idx in range(len(spec.fingers)):
        f = spec.fingers[idx]
        smaller = remove_finger(spec, idx)
        assert len(smaller.fingers) == len(spec.fingers) - 1
        removed_links = int(f.opposition) + int(f.abduction) + f.n_phalanges + 1
        exp = expected(smaller)
        assert exp["links"] == expected(spec)["links"] - removed_links
        path = write_hand(smaller, tmp_path / f"{name}_{idx}")
        urdf = load_yourdfpy(path)
        assert len(urdf.robot.links) == exp["links"]
        assert len(urdf.actuated_joint_names) == exp["movable"] - exp["mimic"]
        body = p.loadURDF(str(path), useFixedBase=True, physicsClientId=bullet)
        assert p.getNumJoints(body, physicsClientId=bullet) == exp["joints"]
    with pytest.raises(IndexError):
        remove_finger(spec, len(spec.fingers))


def test_remove_mimic_source_frees_the_follower():
    spec = preset("three_finger")
    smaller = remove_finger(spec, 0)
    assert all(f.abduction_mimic is None for f in smaller.fingers)
    assert expected(smaller)["mimic"] == 0 and expected(smaller)["movable"] == 7
    keep_source = remove_finger(spec, 2)
    assert keep_source.fingers[1].abduction_mimic == (0, -1.0)
    with pytest.raises(ValueError):
        remove_finger(preset("parallel_jaw"), 0)


@pytest.mark.parametrize("name", ARTICULATED)
@pytest.mark.parametrize("delta", [1, -1])
def test_change_phalanges(tmp_path, name, delta, bullet):
    spec = preset(name)
    new = change_phalanges(spec, delta)
    assert expected(new)["links"] == expected(spec)["links"] + delta * len(spec.fingers)
    for old_f, new_f in zip(spec.fingers, new.fingers):
        assert new_f.n_phalanges == old_f.n_phalanges + delta == len(new_f.lengths)
        assert sum(new_f.lengths) == pytest.approx(sum(old_f.lengths), abs=1e-8)
        assert min(new_f.lengths) > 0
    path = write_hand(new, tmp_path / "h")
    urdf = load_yourdfpy(path)
    assert len(urdf.robot.links) == expected(new)["links"]
    body = p.loadURDF(str(path), useFixedBase=True, physicsClientId=bullet)
    assert p.getNumJoints(body, physicsClientId=bullet) == expected(new)["joints"]
    # total finger length is preserved in FK too
    for i, f in enumerate(new.fingers):
        rot, trans = base_pose(f)
        tip = rot.T @ (tip_pos(urdf, f"{prefix(new, i)}_tip") - trans)
        assert tip == pytest.approx([0.0, 0.0, sum(spec.fingers[i].lengths)], abs=1e-8)
    total = sum(x.stat().st_size for x in path.parent.rglob("*") if x.is_file())
    assert total < 300_000


def test_change_phalanges_limits():
    spec = preset("five_finger")
    one = change_phalanges(spec, -2)
    assert all(f.n_phalanges == 1 and f.distal_coupling is None for f in one.fingers)
    assert expected(one)["mimic"] == 0
    with pytest.raises(ValueError):
        change_phalanges(spec, -3)
    with pytest.raises(ValueError):
        change_phalanges(preset("parallel_jaw"), 1)
    assert change_phalanges(change_phalanges(spec, 1), -1).fingers[0].n_phalanges == 3
    assert math.isclose(sum(change_phalanges(spec, 2).fingers[0].lengths), sum(spec.fingers[0].lengths))
