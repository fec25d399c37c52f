"""Design variants of any hand (``somo-data hands variant``, pipeline/hands/variants.py): on a
four-finger hand (Allegro) and a three-finger gripper (Barrett) of ../shared, on a generated
hand and on a small hand written here whose joint origins rotate and whose mimic joints chain
across fingers.

Known answers: the DOF / joint / link counts each edit must give (worked out from the URDFs'
structure in the comments), FK of every link the edit leaves alone equal to the parent's to
1e-9 (float64), the shortened / lengthened finger's tip where the parent's joint origins put
it when multiplied here by hand (the composition rule of the module docstring), mimic joints
re-pointed to the value the parent hand gave them, the written URDF equal to the edited
structure, and the variants through ``hands check``, ``prior`` and ``filter``. Bad edits exit
2 with one line naming the URDF.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
import yaml
from cli import assert_ok, assert_one_error, run
from scipy.spatial.transform import Rotation
from shared_assets import needs_shared
from stage_project import REPO

from pipeline.grasps.store import write_grasps
from pipeline.grasps.table import grasp_table, hand_meta
from pipeline.hands.generator import preset, write_hand
from pipeline.hands.kinematics import HandKinematics
from pipeline.hands.model import HandModel, load_hand
from pipeline.hands.store import read_hand
from pipeline.hands.urdf import parse_urdf
from pipeline.hands.variant_folder import write_variant
from pipeline.hands.variants import (
    VariantEdits,
    find_fingers,
    make_variant,
    thumb_index,
)
from pipeline.objects.store import read_object

# --------------------------------------------------------------------------- a hand written here

# palm + two fingers (A, B) + a thumb (C, far from them). Finger A: the joint between its last
# two moving links (jA2) mimics jA1, its segment is a2 + a fixed pad link a2_pad, and the
# origins of the pad and of jA3 rotate — so shortening composes a real rotation. Finger B's
# joints mimic the thumb's (jB1 = −jC1, jB2 = 2·jC2 + 0.1, jC2 = 0.5·jC1): removing the thumb
# must leave B consistent.
BOX = '<visual><geometry><box size="0.012 0.012 0.02"/></geometry></visual>'
PAD = '<collision><origin xyz="0 0 0.004"/><geometry><sphere radius="0.006"/></geometry></collision>'


def _link(name: str, geom: str = BOX) -> str:
    return (f'<link name="{name}">{geom}<inertial><origin xyz="0 0 0.01"/><mass value="0.02"/>'
            '<inertia ixx="1e-6" ixy="0" ixz="0" iyy="1e-6" iyz="0" izz="1e-6"/></inertial>'
            '</link>')


def _joint(name: str, parent: str, child: str, xyz: str, rpy: str = "0 0 0", axis: str = "1 0 0",
           kind: str = "revolute", mimic: str = "") -> str:
    lim = '<limit lower="-0.5" upper="1.5" effort="1" velocity="1"/>' if kind != "fixed" else ""
    ax = f'<axis xyz="{axis}"/>' if kind != "fixed" else ""
    return (f'<joint name="{name}" type="{kind}"><origin xyz="{xyz}" rpy="{rpy}"/>'
            f'<parent link="{parent}"/><child link="{child}"/>{ax}{lim}{mimic}</joint>')


def _mimic(leader: str, k: float, b: float = 0.0) -> str:
    return f'<mimic joint="{leader}" multiplier="{k}" offset="{b}"/>'


SMALL_URDF = "\n".join([
    '<?xml version="1.0"?>', '<robot name="small">',
    '<link name="palm"><visual><geometry><box size="0.08 0.02 0.09"/></geometry></visual></link>',
    _link("a0"), _link("a1"), _link("a2"), _link("a2_pad", PAD), _link("a3"), _link("a3_tip", PAD),
    _joint("jA0", "palm", "a0", "0.03 0 0.05", axis="0 0 1"),
    _joint("jA1", "a0", "a1", "0 0 0.03", "0.3 0 0"),
    _joint("jA2", "a1", "a2", "0 0 0.03", "0 0.2 0.1", mimic=_mimic("jA1", 0.5, 0.05)),
    _joint("jA2_pad", "a2", "a2_pad", "0 0.002 0.02", "0.1 -0.3 0.2", kind="fixed"),
    _joint("jA3", "a2_pad", "a3", "0 0.001 0.008", "0.4 -0.2 0.3", axis="0.6 0.8 0"),
    _joint("jA3_tip", "a3", "a3_tip", "0 0 0.02", kind="fixed"),
    _link("b0"), _link("b1"), _link("b2"),
    _joint("jB0", "palm", "b0", "-0.03 0 0.05", axis="0 0 1"),
    _joint("jB1", "b0", "b1", "0 0 0.03", mimic=_mimic("jC1", -1.0)),
    _joint("jB2", "b1", "b2", "0 0 0.03", mimic=_mimic("jC2", 2.0, 0.1)),
    _link("c0"), _link("c1"), _link("c2"),
    _joint("jC0", "palm", "c0", "0.05 0.03 -0.03", "0 1.2 0", axis="0 0 1"),
    _joint("jC1", "c0", "c1", "0 0 0.03"),
    _joint("jC2", "c1", "c2", "0 0 0.03", mimic=_mimic("jC1", 0.5)),
    '<gazebo reference="b2"><mu1>0.9</mu1></gazebo>',
    '<gazebo reference="a1"><mu1>0.8</mu1></gazebo>',
    '<transmission name="tB1"><joint name="jB1"/><actuator name="mB1"/></transmission>',
    '</robot>', ""])


@pytest.fixture(scope="module")
def small_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("small") / "small"
    d.mkdir()
    (d / "small.urdf").write_text(SMALL_URDF)
    return d


@pytest.fixture(scope="module")
def five_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("gen") / "gen_five"
    write_hand(preset("five_finger"), d)
    return d


def variant_of(src: Path, out: Path, edits: VariantEdits):
    hand = load_hand(src)
    v = make_variant(hand, parse_urdf(hand.source.urdf_path), edits)
    write_variant(hand, v, out, overwrite=True)
    return hand, v, load_hand(out)


def counts(h: HandModel) -> tuple[int, int, int]:
    return h.n_dof, h.n_joints, len(h.token_links)


# --------------------------------------------------------------------------- kinematics helpers


def random_q(h: HandModel, n: int, seed: int) -> dict[str, np.ndarray]:
    """n random configurations of ``h`` within its limits, mimic applied: joint → (n,)."""
    kin = HandKinematics(h.kinematic_spec(), dtype=torch.float64)
    lo, hi = h.finite_limits()
    rng = np.random.default_rng(seed)
    q = lo + rng.random((n, len(lo))) * (hi - lo)
    q = kin.apply_mimic(torch.as_tensor(q)).numpy()
    return {name: q[:, i] for i, name in enumerate(h.joint_names)}


def poses(h: HandModel, q: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Token-link poses (n, 4, 4) in the root frame, q given by joint name (mimic NOT
    re-applied: the values are used as given)."""
    kin = HandKinematics(h.kinematic_spec(), dtype=torch.float64)
    Q = torch.as_tensor(np.stack([q[n] for n in h.joint_names], axis=1))
    T = kin.link_poses(Q, mimic=False).numpy()
    return {name: T[:, i] for i, name in enumerate(h.token_links)}


def axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.asarray(axis) * angle).as_matrix()
    return T


def rot_only(T: np.ndarray) -> np.ndarray:
    R = np.eye(4)
    R[:3, :3] = T[:3, :3]
    return R


def path_joints(robot, root: str, link: str) -> list:
    """The parent robot's joints from ``root`` down to ``link``."""
    into = {j.child: j for j in robot.joints}
    out = []
    while link != root:
        j = into[link]
        out.append(j)
        link = j.parent
    return out[::-1]


def fk_by_hand(robot, root: str, link: str, q: dict[str, np.ndarray]) -> np.ndarray:
    """(n, 4, 4) pose of ``link`` in ``root``'s frame: the joint origins and rotations of
    ``robot`` (a parsed URDF) multiplied here, in float64."""
    n = len(next(iter(q.values())))
    out = np.zeros((n, 4, 4))
    for k in range(n):
        T = np.eye(4)
        for j in path_joints(robot, root, link):
            T = T @ j.origin
            if j.type != "fixed":
                T = T @ axis_rotation(j.axis, q[j.name][k])
        out[k] = T
    return out


def assert_tip(child: HandModel, tip: str, q: dict[str, np.ndarray], want: np.ndarray) -> None:
    """The variant's tip where ``want`` (the parent's origins composed) puts it: its written
    URDF multiplied out to 1e-12, and its HandKinematics FK to 1e-7 — pytorch_kinematics parses
    joint origins in float32 (measured: 2–3e-8 on the parents themselves)."""
    written = parse_urdf(child.source.urdf_path)
    np.testing.assert_allclose(fk_by_hand(written, child.root_link, tip, q), want, atol=1e-12,
                               rtol=0)
    np.testing.assert_allclose(poses(child, q)[tip], want, atol=1e-7, rtol=0)


def assert_untouched(parent: HandModel, child: HandModel, links: list[str], seed: int = 0
                     ) -> None:
    """FK of ``links`` in the variant equals the parent's, to 1e-9 m / 1e-9, for random
    parent configurations (joints by name; joints new in the variant at random values)."""
    q = random_q(parent, 32, seed)
    rng = np.random.default_rng(seed + 1)
    lo, hi = child.finite_limits()
    qc = {}
    for i, n in enumerate(child.joint_names):
        qc[n] = q[n] if n in q else lo[i] + rng.random(32) * (hi[i] - lo[i])
    a, b = poses(parent, q), poses(child, qc)
    assert links
    for name in links:
        np.testing.assert_allclose(b[name], a[name], atol=1e-9, rtol=0, err_msg=name)


# --------------------------------------------------------------------------- fingers and thumb


@needs_shared
def test_fingers_and_thumb_of_shared_hands(shared_hand):
    from pipeline.hands.model import palm_link
    allegro = load_hand(shared_hand("allegro"))
    palm = palm_link(allegro)
    fingers = find_fingers(allegro.robot, palm)
    assert palm == "base_link"
    assert [f.base for f in fingers] == ["link_0.0", "link_4.0", "link_8.0", "link_12.0"]
    assert [len(f.moving) for f in fingers] == [4, 4, 4, 4]
    assert fingers[thumb_index(allegro.robot, palm, fingers)].base == "link_12.0"
    barrett = load_hand(shared_hand("barrett"))
    bf = find_fingers(barrett.robot, palm_link(barrett))
    # the third finger has no spread joint and sits opposite the other two: the thumb
    assert [f.base for f in bf] == ["finger_1_prox_link", "finger_2_prox_link",
                                    "finger_3_med_link"]
    assert bf[thumb_index(barrett.robot, palm_link(barrett), bf)].base == "finger_3_med_link"
    # the Shadow hand's little finger starts deep in the palm; its thumb is still found
    shadow = load_hand(shared_hand("shadow"))
    sf = find_fingers(shadow.robot, palm_link(shadow))
    assert sf[thumb_index(shadow.robot, palm_link(shadow), sf)].base == "thbase"


def test_fingers_and_thumb_of_generated_and_small_hands(five_dir, small_dir):
    from pipeline.hands.model import palm_link
    five = load_hand(five_dir)
    ff = find_fingers(five.robot, palm_link(five))
    assert len(ff) == 5
    assert ff[thumb_index(five.robot, palm_link(five), ff)].base == "thumb_oppose_link"
    small = load_hand(small_dir)
    sf = find_fingers(small.robot, "palm")
    assert [f.base for f in sf] == ["a0", "b0", "c0"]
    assert sf[thumb_index(small.robot, "palm", sf)].base == "c0"
    jaw = load_hand(REPO / "data" / "hands" / "gen_parallel_jaw")
    jf = find_fingers(jaw.robot, palm_link(jaw))
    assert len(jf) == 2 and thumb_index(jaw.robot, palm_link(jaw), jf) is None


# --------------------------------------------------------------------------- counts


# Allegro: 16 DOF, 21 token links; four fingers of 4 revolute joints + a fixed tip link each.
# Removing a finger: −4 DOF, −5 links. Shortening: each finger loses the link between its last
# two moving joints and the last joint: −1 DOF, −1 link per finger. Lengthening: +1 each.
ALLEGRO = [
    ("no_middle", VariantEdits(remove_fingers=("link_4.0",)), (12, 12, 16)),
    ("no_index", VariantEdits(remove_fingers=("link_0.0",)), (12, 12, 16)),
    ("short", VariantEdits(shorten=True), (12, 12, 17)),
    ("long", VariantEdits(lengthen=True), (20, 20, 25)),
    ("short_keep_thumb", VariantEdits(shorten=True, keep_thumb=True), (13, 13, 18)),
]
# Barrett: 8 DOF, 9 links; fingers 1 and 2 have spread + med + dist, finger 3 med + dist.
BARRETT = [
    ("no_f2", VariantEdits(remove_fingers=("finger_2_prox_link",)), (5, 5, 6)),
    ("short", VariantEdits(shorten=True), (5, 5, 6)),
    ("long", VariantEdits(lengthen=True), (11, 11, 12)),
    ("short_keep_thumb", VariantEdits(shorten=True, keep_thumb=True), (6, 6, 7)),
    ("scaled", VariantEdits(scale=1.25, fingers=("finger_3_dist_link",)), (8, 8, 9)),
]


@needs_shared
@pytest.mark.parametrize("hand,key,edits,expected",
                         [("allegro", *c) for c in ALLEGRO] + [("barrett", *c) for c in BARRETT],
                         ids=lambda v: v if isinstance(v, str) else "")
def test_counts_of_shared_hand_variants(shared_hand, tmp_path, hand, key, edits, expected):
    parent, v, child = variant_of(shared_hand(hand), tmp_path / f"{hand}__{key}", edits)
    assert counts(child) == expected
    assert child.virtual_root is not None            # the root pose convention survives
    opts = yaml.safe_load((tmp_path / f"{hand}__{key}" / "hand.yaml").read_text())
    assert opts["parent"]["name"] == hand
    assert opts["edits"] == [dict(e) for e in v.log]


def test_counts_of_generated_hand_variants(five_dir, tmp_path):
    # five_finger: 17 DOF / 21 joints / 21 links; four fingers of abduct, flex1, flex2, flex3
    # (flex3 = 0.7·flex2, a mimic) and a thumb of oppose, abduct, flex1, flex2, flex3.
    parent = load_hand(five_dir)
    assert counts(parent) == (17, 21, 21)
    fingers = find_fingers(parent.robot, "palm")
    assert [len(f.moving) for f in fingers] == [4, 4, 4, 4, 5]
    # shorten: each finger loses link2 and flex3 (a mimic on the four fingers: −1 joint,
    # −0 DOF; independent on the thumb: −1 DOF) → 16 DOF, 16 joints, 16 links
    assert counts(variant_of(five_dir, tmp_path / "s", VariantEdits(shorten=True))[2]) == \
        (16, 16, 16)
    # lengthen: each finger gets a copy of link2 and of flex2 (independent): +5 DOF, +5 joints
    assert counts(variant_of(five_dir, tmp_path / "l", VariantEdits(lengthen=True))[2]) == \
        (22, 26, 26)
    # remove finger1: −3 DOF (its flex3 is a mimic), −4 joints, −4 links
    assert counts(variant_of(five_dir, tmp_path / "r",
                             VariantEdits(remove_fingers=("finger1_abduct_link",)))[2]) == \
        (14, 17, 17)


# --------------------------------------------------------------------------- FK of what is left


@needs_shared
def test_untouched_fingers_keep_their_fk(shared_hand, tmp_path):
    src = shared_hand("allegro")
    parent, _, child = variant_of(src, tmp_path / "no_middle",
                                  VariantEdits(remove_fingers=("link_4.0",)))
    assert_untouched(parent, child, list(child.token_links))
    parent, v, child = variant_of(src, tmp_path / "kt",
                                  VariantEdits(shorten=True, keep_thumb=True))
    thumb = list(find_fingers(parent.robot, "base_link")[3].links)
    assert v.thumb == "link_12.0" == thumb[0]
    # the thumb untouched, and the links above each shortened segment
    assert_untouched(parent, child, thumb + ["base_link", "link_0.0", "link_1.0", "link_4.0",
                                             "link_5.0", "link_8.0", "link_9.0"])
    parent, _, child = variant_of(shared_hand("barrett"), tmp_path / "b_long",
                                  VariantEdits(lengthen=True))
    assert_untouched(parent, child, ["base_link", "finger_1_prox_link", "finger_1_med_liink",
                                     "finger_2_prox_link", "finger_2_med_link",
                                     "finger_3_med_link"])


def test_untouched_fingers_keep_their_fk_generated(five_dir, tmp_path):
    parent, _, child = variant_of(five_dir, tmp_path / "r",
                                  VariantEdits(remove_fingers=("finger1_abduct_link",)))
    assert_untouched(parent, child, list(child.token_links))
    parent, _, child = variant_of(five_dir, tmp_path / "kt",
                                  VariantEdits(lengthen=True, keep_thumb=True))
    assert_untouched(parent, child, [n for n in parent.token_links if n.startswith("thumb")])


def _tip_from_origins(parent: HandModel, tip: str, q: dict[str, np.ndarray], *,
                      shortened: tuple[str, ...] = (), repeat: tuple[str, str, np.ndarray] | None
                      = None, q_rep: np.ndarray | None = None) -> np.ndarray:
    """The pose (n, 4, 4) of ``tip`` multiplied out of the parent's joint origins: joints in
    ``shortened`` (the removed segment's fixed joints and its last moving joint) contribute
    their rotation only; ``repeat`` = (j_M, the joint after which the copy sits, t_seg): after
    that joint, ``[I, t_seg] · Rot(a_M, q_rep)``."""
    n = len(next(iter(q.values())))
    out = np.zeros((n, 4, 4))
    for k in range(n):
        T = np.eye(4)
        for j in path_joints(parent.robot, parent.root_link, tip):
            if j.name in shortened:
                T = T @ rot_only(j.origin)
                continue
            T = T @ j.origin
            if j.type != "fixed":
                T = T @ axis_rotation(j.axis, q[j.name][k])
            if repeat is not None and j.name == repeat[1]:
                jm = parent.robot.joint_map[repeat[0]]
                shift = np.eye(4)
                shift[:3, 3] = repeat[2]
                T = T @ shift @ axis_rotation(jm.axis, q_rep[k])
        out[k] = T
    return out


def test_shortened_tip_is_where_the_composed_origins_put_it(small_dir, tmp_path):
    parent, v, child = variant_of(small_dir, tmp_path / "short",
                                  VariantEdits(shorten=True, fingers=("a3",)))
    # a2 and a2_pad are gone, jA3 with them; a3 hangs from a1 by jA2
    assert "a2" not in child.token_links and "a2_pad" not in child.token_links
    # parent: 6 DOF / 10 joints / 13 links; jA3 (independent) and two links go
    assert counts(load_hand(small_dir)) == (6, 10, 13)
    assert counts(child) == (5, 9, 11)
    q = random_q(child, 16, 3)
    assert_tip(child, "a3_tip", q,
               _tip_from_origins(parent, "a3_tip", q, shortened=("jA2_pad", "jA3")))
    # and the tip really moved in: the removed segment's length is gone
    q0 = {n: np.zeros(1) for n in parent.joint_names}
    full = _tip_from_origins(parent, "a3_tip", q0)[0, :3, 3]
    short = poses(child, {n: np.zeros(1) for n in child.joint_names})["a3_tip"][0, :3, 3]
    seg = np.linalg.norm((parent.robot.joint_map["jA2_pad"].origin
                          @ parent.robot.joint_map["jA3"].origin)[:3, 3])
    assert np.linalg.norm(full - short) > 0.5 * seg


@needs_shared
def test_shortened_tip_shared_hands(shared_hand, tmp_path):
    for hand, tip, gone in (("allegro", "link_3.0_tip", ("joint_3.0",)),
                            ("barrett", "finger_1_dist_link", ("finger_1_dist_joint",))):
        parent, _, child = variant_of(shared_hand(hand), tmp_path / hand,
                                      VariantEdits(shorten=True))
        q = random_q(child, 16, 5)
        assert_tip(child, tip, q, _tip_from_origins(parent, tip, q, shortened=gone))


def test_lengthened_tip_is_where_the_repeated_origins_put_it(small_dir, tmp_path):
    parent, v, child = variant_of(small_dir, tmp_path / "long",
                                  VariantEdits(lengthen=True, fingers=("a3",)))
    assert v.link_copies == {"a2_rep": "a2", "a2_pad_rep": "a2_pad"}
    assert v.joint_copies == {"jA2_rep": "jA2", "jA2_pad_rep": "jA2_pad"}
    # the repeated joint mimics jA1 as jA2 does: DOF unchanged, one joint and two links more
    assert counts(child) == (6, 11, 15)
    assert child.mimic["jA2_rep"] == ("jA1", 0.5, 0.05)
    q = random_q(child, 16, 7)
    seg = (parent.robot.joint_map["jA2_pad"].origin @ parent.robot.joint_map["jA3"].origin)
    want = _tip_from_origins(parent, "a3_tip", q, repeat=("jA2", "jA2", seg[:3, 3]),
                             q_rep=q["jA2_rep"])
    # after the copy the path goes through the copied pad joint (the parent's jA2_pad origin)
    assert_tip(child, "a3_tip", q, want)
    np.testing.assert_allclose(q["jA2_rep"], 0.5 * q["jA1"] + 0.05, atol=1e-12)


@needs_shared
def test_lengthened_allegro_tip(shared_hand, tmp_path):
    parent, _, child = variant_of(shared_hand("allegro"), tmp_path / "long",
                                  VariantEdits(lengthen=True))
    q = random_q(child, 8, 9)
    t_seg = parent.robot.joint_map["joint_3.0"].origin[:3, 3]
    want = _tip_from_origins(parent, "link_3.0_tip", q, repeat=("joint_2.0", "joint_2.0", t_seg),
                             q_rep=q["joint_2.0_rep"])
    assert_tip(child, "link_3.0_tip", q, want)


# --------------------------------------------------------------------------- mimic joints


def test_removed_leaders_leave_consistent_mimics(small_dir, tmp_path):
    parent = load_hand(small_dir)
    # the thumb removed: jB1 = −jC1 and jB2 = 2·(0.5·jC1) + 0.1 = jC1 + 0.1 lose their leader
    # chain; jB1 (first) leads, jB2 = −jB1 + 0.1
    _, _, child = variant_of(small_dir, tmp_path / "no_thumb", VariantEdits(remove_fingers=("c0",)))
    assert "jB1" in child.dof_names
    k, b = child.mimic["jB2"][1:]
    assert child.mimic["jB2"][0] == "jB1" and np.isclose(k, -1.0) and np.isclose(b, 0.1)
    q = random_q(parent, 16, 11)
    np.testing.assert_allclose(-q["jB1"] + 0.1, q["jB2"], atol=1e-12)   # what the parent had
    # only c2 removed: jB2 followed jC2 = 0.5·jC1 → now jC1 directly, jB2 = jC1 + 0.1
    _, _, child = variant_of(small_dir, tmp_path / "no_c2", VariantEdits(remove_fingers=("c2",)))
    lead, k, b = child.mimic["jB2"]
    assert lead == "jC1" and np.isclose(k, 1.0) and np.isclose(b, 0.1)
    assert child.mimic["jB1"] == ("jC1", -1.0, 0.0)


@needs_shared
def test_removed_leader_of_a_shared_gripper(shared_hand, tmp_path):
    # cmap_barrett: the second spread joint mimics the first (bh_j21 = bh_j11); removing the
    # first finger makes it independent
    parent, _, child = variant_of(shared_hand("cmap_barrett"), tmp_path / "no_f1",
                                  VariantEdits(remove_fingers=("bh_finger_11_link",)))
    assert "bh_j21_joint" in parent.mimic and "bh_j21_joint" in child.dof_names
    assert counts(child) == (3, 5, 7)
    assert_untouched(parent, child, [n for n in child.token_links if "11" not in n])


# --------------------------------------------------------------------------- the written folder


def test_written_urdf_is_the_edited_structure(small_dir, tmp_path):
    hand = load_hand(small_dir)
    v = make_variant(hand, parse_urdf(hand.source.urdf_path),
                     VariantEdits(remove_fingers=("b1",), lengthen=True, scale=1.5,
                                  fingers=("a0",)))
    urdf = write_variant(hand, v, tmp_path / "v")
    back = parse_urdf(urdf)
    assert [l.name for l in back.links] == [l.name for l in v.robot.links]
    assert [j.name for j in back.joints] == [j.name for j in v.robot.joints]
    for a, b in zip(back.joints, v.robot.joints):
        assert (a.parent, a.child, a.type, a.mimic) == (b.parent, b.child, b.type, b.mimic)
        assert (a.lower, a.upper) == pytest.approx((b.lower, b.upper), rel=1e-12)
        np.testing.assert_allclose(a.origin, b.origin, atol=1e-12)
        np.testing.assert_allclose(a.axis, b.axis, atol=1e-12)
    for a, b in zip(back.links, v.robot.links):
        for sa, sb in zip(a.visuals + a.collisions, b.visuals + b.collisions):
            assert sa.geometry.kind == sb.geometry.kind
            np.testing.assert_allclose(sa.geometry.size, sb.geometry.size, rtol=1e-12)
            np.testing.assert_allclose(sa.origin, sb.origin, atol=1e-12)
        if a.inertial is not None:
            assert np.isclose(a.inertial.mass, b.inertial.mass, rtol=1e-12)
    # finger A scaled 1.5 (its repeated links too): box sizes, inertia, joint lengths
    assert np.allclose(back.link_map["a2_rep"].visuals[0].geometry.size, (0.018, 0.018, 0.03))
    assert np.isclose(back.link_map["a1"].inertial.mass, 0.02 * 1.5 ** 3)
    assert np.allclose(back.joint_map["jA1"].origin[:3, 3], (0, 0, 0.045))
    assert np.allclose(back.joint_map["jA0"].origin[:3, 3], (0.03, 0, 0.05))   # its base joint
    text = urdf.read_text()
    assert 'reference="a1"' in text            # unknown elements of kept links stay
    assert 'reference="b2"' not in text and 'name="tB1"' not in text   # of removed ones go
    assert not list(tmp_path.glob(".v.tmp-*"))


def test_scaled_links_scale_the_fk_about_the_base(small_dir, tmp_path):
    parent, _, child = variant_of(small_dir, tmp_path / "s", VariantEdits(scale=0.8,
                                                                          fingers=("a0",)))
    q = random_q(parent, 8, 13)
    written = parse_urdf(child.source.urdf_path)
    a0, b0 = (fk_by_hand(r, "palm", "a0", q) for r in (parent.robot, written))
    for n in ("a1", "a2", "a3", "a3_tip"):
        a, b = fk_by_hand(parent.robot, "palm", n, q), fk_by_hand(written, "palm", n, q)
        np.testing.assert_allclose(b[:, :3, 3] - b0[:, :3, 3], 0.8 * (a[:, :3, 3] - a0[:, :3, 3]),
                                   atol=1e-12)
        np.testing.assert_allclose(b[:, :3, :3], a[:, :3, :3], atol=1e-12)
    assert_untouched(parent, child, ["palm", "a0", "b0", "b1", "b2", "c0", "c1", "c2"])


# --------------------------------------------------------------------------- the stages


def _grasps_in_front_of_the_palm(sh, obj, n: int, seed: int):
    """n grasps: the hand half closed, the object's centroid where its leaf links meet, a
    random rotation about that point."""
    kin = HandKinematics(sh.kinematic_spec())
    q = 0.5 * (sh.arrays["q_open"] + sh.arrays["q_closed"])
    T = kin.link_poses(torch.as_tensor(q[None], dtype=torch.float32))[0].double().numpy()
    pts = sh.arrays["link_points"][..., :3].astype(np.float64)
    world = np.einsum("lij,lpj->lpi", T[:, :3, :3], pts) + T[:, None, :3, 3]
    leaves = [i for i in range(len(world)) if i not in set(sh.arrays["token_parent"].tolist())]
    grip = world[leaves].reshape(-1, 3).mean(0)
    R = Rotation.random(n, random_state=np.random.default_rng(seed)).as_matrix()
    roots = np.tile(np.eye(4), (n, 1, 1))
    roots[:, :3, :3] = R
    roots[:, :3, 3] = np.asarray(obj.attrs["centroid"]) - R @ grip
    return roots, np.tile(q, (n, 1))


@needs_shared
def test_variants_survive_check_prior_and_filter(shared_hand, five_dir, tmp_path, monkeypatch):
    root = tmp_path / "proj"
    hands = root / "data" / "hands"
    hands.mkdir(parents=True)
    text = (REPO / "params.yaml").read_text()
    text = text.replace("grasp_time: 1.0 ", "grasp_time: 0.5 ").replace(
        "push_time: 1.0 ", "push_time: 0.25")
    (root / "params.yaml").write_text(text)
    shutil.copytree(REPO / "data" / "objects" / "somo" / "box_8cm",
                    root / "data" / "objects" / "somo" / "box_8cm")
    monkeypatch.delenv("SOMO_ROOT", raising=False)
    monkeypatch.chdir(root)
    made = {
        "allegro__short_keep_thumb": (shared_hand("allegro"),
                                      ["--shorten-fingers", "--keep-thumb"]),
        "barrett__long": (shared_hand("barrett"), ["--lengthen-fingers"]),
        "cmap_barrett__no_f1": (shared_hand("cmap_barrett"),
                                ["--remove-finger", "bh_finger_11_link"]),
        "gen_five__short": (five_dir, ["--shorten-fingers", "--scale-links", "1.1"]),
    }
    for name, (src, args) in made.items():
        out = assert_ok(run("hands", "variant", src, "--out", f"data/hands/{name}", *args))
        assert f"wrote {hands / name}" in out and "DOF" in out
        report = assert_ok(run("hands", "check", f"data/hands/{name}", "--n-points", "64"))
        assert f"variant of {load_hand(src).name}" in report
        assert "error" not in report
    assert_ok(run("hands", "build", "--n-points", "64"))
    assert_ok(run("objects", "build", "--n-points", "4096"))
    out = assert_ok(run("prior", "--n", "256"))
    for name in made:
        assert f"prior {name}: 256 samples" in out
        assert (root / "artifacts" / "prior" / f"{name}.zarr").is_dir()
    store = root / "artifacts" / "hands.zarr"
    obj = read_object(root / "artifacts" / "objects.zarr", "somo+box_8cm")
    tables, metas = [], {}
    for i, name in enumerate(made):
        sh = read_hand(store, name)
        T, q = _grasps_in_front_of_the_palm(sh, obj, 2, seed=i)
        tables.append(grasp_table(name, "somo+box_8cm", T, q, source="test",
                                  source_format="synth", version="test"))
        metas[name] = hand_meta(sh)
    src = root / "variants.parquet"
    write_grasps(pa.concat_tables(tables), src, metas)
    out_p = root / "artifacts" / "filter" / "variants.parquet"
    assert_ok(run("filter", "--grasps", src, "--workers", "2", "--out", out_p))
    t = pq.read_table(out_p)
    assert t.num_rows == 2 * len(made)
    assert t.column("sim_status").to_pylist() == ["ok"] * t.num_rows, \
        t.column("sim_message").to_pylist()
    assert np.isfinite(np.asarray(t.column("displacement").to_pylist())).all()


# --------------------------------------------------------------------------- bad edits


@pytest.fixture
def project(tmp_path, monkeypatch) -> Path:
    root = tmp_path / "p"
    root.mkdir()
    shutil.copy(REPO / "params.yaml", root / "params.yaml")
    monkeypatch.delenv("SOMO_ROOT", raising=False)
    monkeypatch.chdir(root)
    return root


def test_bad_edits_exit_2_with_one_line(project, small_dir):
    jaw = REPO / "data" / "hands" / "gen_parallel_jaw"
    jaw_urdf = jaw / "gen_parallel_jaw.urdf"
    small_urdf = small_dir / "small.urdf"
    cases = [
        # a finger that does not exist
        ((small_dir, "--remove-finger", "d0"), small_urdf, "no link 'd0'"),
        ((small_dir, "--shorten-fingers", "--finger", "d0"), small_urdf, "no finger"),
        # the palm is not a finger
        ((small_dir, "--remove-finger", "palm"), small_urdf, "palm"),
        # an edit that would leave no moving joint
        ((jaw, "--remove-finger", "finger0_link1", "--remove-finger", "finger1_link1"),
         jaw_urdf, "without a moving joint"),
        # a chain too short to shorten (or to lengthen)
        ((jaw, "--shorten-fingers"), jaw_urdf, "too short to shorten"),
        ((small_dir, "--lengthen-fingers", "--finger", "b2", "--remove-finger", "b2"),
         small_urdf, "no finger"),
        ((small_dir, "--remove-finger", "c1", "--lengthen-fingers", "--finger", "c0"),
         small_urdf, "too short to lengthen"),
        # contradictory or empty edits
        ((small_dir, "--shorten-fingers", "--lengthen-fingers"), small_urdf, "together"),
        ((small_dir,), small_urdf, "no edit"),
        ((small_dir, "--scale-links", "-1"), small_urdf, "positive"),
        ((small_dir, "--keep-thumb"), small_urdf, "--keep-thumb"),
        # no thumb on a two-finger gripper
        ((jaw, "--scale-links", "1.2", "--keep-thumb"), jaw_urdf, "thumb"),
    ]
    for args, names, what in cases:
        line = assert_one_error(run("hands", "variant", *args, "--out", project / "v"), names,
                                require_fix=True)
        assert what in line, (args, line)
        assert not (project / "v").exists()
    # an existing folder is not replaced without --overwrite
    (project / "v").mkdir()
    (project / "v" / "keep.txt").write_text("x")
    line = assert_one_error(run("hands", "variant", small_dir, "--shorten-fingers", "--out",
                                project / "v"), project / "v", require_fix=True)
    assert "--overwrite" in line and (project / "v" / "keep.txt").exists()
    # nor a folder inside the hand it is made from
    assert_one_error(run("hands", "variant", small_dir, "--shorten-fingers", "--out",
                         small_dir / "inner"), small_dir / "inner")


def test_help_states_the_rules(project):
    r = run("hands", "variant", "--help")
    text = " ".join(r.stdout.split())
    assert r.exit_code == 0
    for words in ("farthest from the others", "chain from the palm", "--keep-thumb",
                  "--scale-links", "hand.yaml"):
        assert words in text, words
    assert os.fspath("--remove-finger") in text



def test_scaling_a_finger_scales_its_inner_prismatic_limits_not_its_base_joint(tmp_path):
    # two telescoping fingers on a palm: a revolute base joint, then a prismatic slide
    d = tmp_path / "tele"
    d.mkdir()
    (d / "tele.urdf").write_text("\n".join([
        '<robot name="tele">', _link("palm"), _link("p0"), _link("p1"), _link("q0"), _link("q1"),
        _joint("jp0", "palm", "p0", "0.02 0 0.05"),
        _joint("jp1", "p0", "p1", "0 0 0.03", axis="0 0 1", kind="prismatic"),
        _joint("jq0", "palm", "q0", "-0.02 0 0.05"),
        _joint("jq1", "q0", "q1", "0 0 0.03", axis="0 0 1", kind="prismatic"), "</robot>"]))
    parent, _, child = variant_of(d, tmp_path / "big", VariantEdits(scale=1.5, fingers=("p1",)))
    lo, hi = dict(zip(child.joint_names, child.lower)), dict(zip(child.joint_names, child.upper))
    assert (lo["jp1"], hi["jp1"]) == pytest.approx((-0.75, 2.25))       # inside: × 1.5
    assert (lo["jp0"], hi["jp0"]) == (-0.5, 1.5)                         # the base joint: not
    assert (lo["jq1"], hi["jq1"]) == (-0.5, 1.5)                         # the other finger: not
    written = parse_urdf(child.source.urdf_path)
    assert (written.joint_map["jp1"].lower, written.joint_map["jp1"].upper) == \
        pytest.approx((-0.75, 2.25))
    np.testing.assert_allclose(written.joint_map["jp1"].origin[:3, 3], (0, 0, 0.045))
    np.testing.assert_allclose(written.joint_map["jp0"].origin[:3, 3], (0.02, 0, 0.05))
