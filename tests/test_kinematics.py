"""Tests for pipeline.hands.kinematics, pipeline.geometry.rotations and pipeline.hands.prior on the real hands of
``../shared/assets/hands``, checked against independent libraries (yourdfpy, pybullet,
pytorch_kinematics on the original URDF, scipy). Seeded, no mocks."""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import pybullet as p
import pytest
import pytorch_kinematics as pk
import torch
import yourdfpy
from lxml import etree
from reference_urdf import original_urdf_fixed
from scipy import stats
from scipy.spatial.transform import Rotation

from pipeline.geometry import rotations as rt
from pipeline.hands.kinematics import HandKinematics
from pipeline.hands.mesh_paths import MeshResolver
from pipeline.hands.model import HandModel, load_hand
from pipeline.hands.prior import PriorConfig, sample_prior, sample_root_rotations
from pipeline.hands.urdf import to_urdf_string

HANDS = ["cmap_allegro", "cmap_barrett", "cmap_ezgripper", "cmap_robotiq_3finger",
         "cmap_shadowhand", "allegro", "barrett", "shadow"]
# (independent DOF, stored joints), from assets.md §1
COUNTS = {"cmap_allegro": (16, 16), "cmap_barrett": (4, 8), "cmap_ezgripper": (2, 4),
          "cmap_robotiq_3finger": (11, 11), "cmap_shadowhand": (24, 24), "allegro": (16, 16),
          "barrett": (8, 8), "shadow": (22, 22)}
K_BARRETT = 0.344262295082
# mimic joint -> (leader, multiplier), as written in the cmap_barrett URDF (assets.md §1)
BARRETT_MIMIC = {"bh_j33_joint": ("bh_j32_joint", K_BARRETT),
                 "bh_j13_joint": ("bh_j12_joint", K_BARRETT),
                 "bh_j23_joint": ("bh_j22_joint", K_BARRETT),
                 "bh_j21_joint": ("bh_j11_joint", 1.0)}
TOL_T = 1e-5    # m
TOL_R = 1e-4    # rad
N_CFG = 8


# --------------------------------------------------------------------------- helpers


@lru_cache(maxsize=None)
def _load(path: str) -> tuple[HandModel, HandKinematics]:
    hand = load_hand(path)
    return hand, HandKinematics(hand.kinematic_spec(), dtype=torch.float64)


def hand_and_kin(shared_hand, name: str) -> tuple[HandModel, HandKinematics]:
    """The real hand ``name`` and its float64 FK (cached); skips when ../shared is absent."""
    return _load(str(shared_hand(name)))


def random_configs(hand: HandModel, kin: HandKinematics, n: int, seed: int) -> np.ndarray:
    """(n, J) mimic-consistent joint vectors, independent joints uniform within limits."""
    lo, hi = hand.finite_limits()
    dof = kin.dof_index.numpy()
    rng = np.random.default_rng(seed)
    q_dof = rng.uniform(lo[dof], hi[dof], size=(n, len(dof)))
    return kin.expand(torch.as_tensor(q_dof)).numpy()


def our_poses(kin: HandKinematics, q: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return kin.link_poses(torch.as_tensor(q, dtype=torch.float64)).numpy()


def rot_angle(R1: np.ndarray, R2: np.ndarray) -> float:
    """Angle (rad) of R1ᵀ R2."""
    return float(np.linalg.norm(Rotation.from_matrix(R1.T @ R2).as_rotvec()))


def assert_pose_close(T_ours: np.ndarray, T_ref: np.ndarray, what: str) -> None:
    dt = float(np.linalg.norm(T_ours[:3, 3] - T_ref[:3, 3]))
    dr = rot_angle(T_ours[:3, :3], T_ref[:3, :3])
    assert dt <= TOL_T and dr <= TOL_R, \
        f"{what}: translation error {dt:.3g} m, rotation {dr:.3g} rad"


def random_rigid(n: int, seed: int) -> torch.Tensor:
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    T[:, :3, 3] = np.random.default_rng(seed).normal(scale=0.3, size=(n, 3))
    return torch.as_tensor(T)


# --------------------------------------------------------------------------- counts


@pytest.mark.parametrize("name", HANDS)
@pytest.mark.shared
def test_dof_and_joint_counts(shared_hand, name):
    hand, _ = hand_and_kin(shared_hand, name)
    assert (hand.n_dof, hand.n_joints) == COUNTS[name]
    assert len(hand.dof_names) == hand.n_dof
    assert len(set(hand.joint_names)) == hand.n_joints


# --------------------------------------------------------------------------- FK vs yourdfpy


@pytest.mark.parametrize("name", HANDS)
@pytest.mark.shared
def test_fk_matches_yourdfpy(shared_hand, name):
    hand, kin = hand_and_kin(shared_hand, name)
    text = to_urdf_string(hand.robot, geometry=False)  # keeps <mimic>: yourdfpy computes them
    model = yourdfpy.URDF(robot=yourdfpy.URDF._parse_robot(etree.fromstring(text.encode())),
                          build_scene_graph=True, load_meshes=False)
    # yourdfpy's independent joints are exactly our dof joints (mimic detection agrees)
    assert set(model.actuated_joint_names) == set(hand.dof_names)
    q = random_configs(hand, kin, N_CFG, seed=1)
    ours = our_poses(kin, q)
    idx = {n: i for i, n in enumerate(hand.joint_names)}
    for b in range(N_CFG):
        model.update_cfg({n: float(q[b, idx[n]]) for n in hand.dof_names})
        for l, link in enumerate(hand.token_links):
            ref = model.get_transform(link, hand.root_link)
            assert_pose_close(ours[b, l], ref, f"{name} cfg {b} link {link}")


# --------------------------------------------------------------------------- FK vs pybullet


def _mat(pos, quat_xyzw) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(quat_xyzw).as_matrix()
    T[:3, 3] = pos
    return T


@pytest.mark.parametrize("name", HANDS)
@pytest.mark.shared
def test_fk_matches_pybullet(shared_hand, name, tmp_path):
    hand, kin = hand_and_kin(shared_hand, name)
    res = MeshResolver(hand.source.hand_dir, hand.source.urdf_path)
    fns = {s.geometry.filename for l in hand.robot.links for s in l.visuals + l.collisions
           if s.geometry.filename}
    text = to_urdf_string(hand.robot, geometry=True,
                          mesh_paths={fn: str(res.resolve(fn)) for fn in fns})
    path = tmp_path / f"{name}.urdf"
    path.write_text(text)
    q = random_configs(hand, kin, N_CFG, seed=2)
    ours = our_poses(kin, q)
    idx = {n: i for i, n in enumerate(hand.joint_names)}
    cid = p.connect(p.DIRECT)
    try:
        body = p.loadURDF(str(path), [0, 0, 0], [0, 0, 0, 1], useFixedBase=True,
                          physicsClientId=cid)
        link_index, movable = {}, {}
        for i in range(p.getNumJoints(body, physicsClientId=cid)):
            info = p.getJointInfo(body, i, physicsClientId=cid)
            link_index[info[12].decode()] = i
            if info[2] != p.JOINT_FIXED:
                movable[info[1].decode()] = i
        assert set(movable) == set(hand.joint_names)  # every stored joint, mimic included
        assert hand.root_link not in link_index       # the pybullet base is the root frame
        dyn = p.getDynamicsInfo(body, -1, physicsClientId=cid)
        base_inertial = _mat(dyn[3], dyn[4])
        for b in range(N_CFG):
            for jn, ji in movable.items():
                p.resetJointState(body, ji, float(q[b, idx[jn]]), physicsClientId=cid)
            for l, link in enumerate(hand.token_links):
                if link == hand.root_link:
                    pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=cid)
                    ref = _mat(pos, orn) @ np.linalg.inv(base_inertial)
                else:
                    st = p.getLinkState(body, link_index[link], computeForwardKinematics=True,
                                        physicsClientId=cid)
                    ref = _mat(st[4], st[5])
                assert_pose_close(ours[b, l], ref, f"{name} cfg {b} link {link}")
    finally:
        p.disconnect(cid)


# --------------------------------------------------------------------------- gradients


@pytest.mark.shared
def test_gradients_match_finite_differences(shared_hand):
    hand, kin = hand_and_kin(shared_hand, "cmap_barrett")
    q0 = torch.as_tensor(random_configs(hand, kin, 2, seed=3))
    root0 = random_rigid(2, seed=3)
    L = len(hand.token_links)
    W = torch.as_tensor(np.random.default_rng(3).normal(size=(2, L, 4, 4)))

    def f(q, root):
        return (kin.link_poses(q, root) * W).sum()

    q = q0.clone().requires_grad_(True)
    root = root0.clone().requires_grad_(True)
    f(q, root).backward()
    gq, groot = q.grad.numpy(), root.grad.numpy()

    h = 1e-6
    fd_q = np.zeros_like(gq)
    with torch.no_grad():
        for b in range(2):
            for j in range(hand.n_joints):
                e = torch.zeros_like(q0)
                e[b, j] = h
                fd_q[b, j] = (f(q0 + e, root0) - f(q0 - e, root0)).item() / (2 * h)
        fd_r = np.zeros_like(groot)
        for b in range(2):
            for i in range(4):
                for k in range(4):
                    e = torch.zeros_like(root0)
                    e[b, i, k] = h
                    fd_r[b, i, k] = (f(q0, root0 + e) - f(q0, root0 - e)).item() / (2 * h)
    np.testing.assert_allclose(gq, fd_q, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(groot, fd_r, rtol=1e-6, atol=1e-7)
    # mimic entries are recomputed from their leaders, so they get no gradient; leaders do
    mim = [hand.joint_names.index(n) for n in hand.mimic]
    lead = [hand.joint_names.index(v[0]) for v in hand.mimic.values()]
    assert np.all(gq[:, mim] == 0)
    assert np.all(np.abs(gq[:, lead]) > 1e-6)


# --------------------------------------------------------------------------- mimic


@pytest.mark.shared
def test_mimic_handling_barrett(shared_hand):
    hand, kin = hand_and_kin(shared_hand, "cmap_barrett")
    assert {n: v[0] for n, v in hand.mimic.items()} == {n: v[0] for n, v in BARRETT_MIMIC.items()}
    for n, (_, k) in BARRETT_MIMIC.items():
        assert hand.mimic[n][1:] == pytest.approx((k, 0.0), abs=1e-12)
    rng = np.random.default_rng(4)
    lo, hi = hand.finite_limits()
    dof = [hand.joint_names.index(n) for n in hand.dof_names]
    q_dof = torch.as_tensor(rng.uniform(lo[dof], hi[dof], size=(5, len(dof))))
    q = kin.expand(q_dof)
    # expand: dof entries as given, mimic entries = multiplier × leader
    np.testing.assert_array_equal(q[:, dof].numpy(), q_dof.numpy())
    for n, (leader, k) in BARRETT_MIMIC.items():
        np.testing.assert_allclose(q[:, hand.joint_names.index(n)].numpy(),
                                   k * q[:, hand.joint_names.index(leader)].numpy(), rtol=1e-15)
    mim = [hand.joint_names.index(n) for n in hand.mimic]
    q_bad = q.clone()
    q_bad[:, mim] += torch.as_tensor(rng.uniform(0.2, 0.5, size=(5, len(mim))))
    with torch.no_grad():
        ref = kin.link_poses(q, mimic=True)
        # mimic=True ignores the stored mimic entries
        torch.testing.assert_close(kin.link_poses(q_bad, mimic=True), ref, rtol=0, atol=1e-14)
        # mimic=False uses them: same result for a consistent q, different for the tampered one
        torch.testing.assert_close(kin.link_poses(q, mimic=False), ref, rtol=0, atol=1e-14)
        moved = (kin.link_poses(q_bad, mimic=False) - ref).abs().amax(dim=(0, 2, 3))
    followers = {hand.robot.joint_map[n].child for n in hand.mimic}
    for l, link in enumerate(hand.token_links):
        if link in followers:  # the child link of a mimic joint moves when its value changes
            assert moved[l] > 1e-3, link
    assert moved[hand.token_links.index("bh_base_link")] == 0


# --------------------------------------------------------------------------- root pose


@pytest.mark.parametrize("name", ["cmap_shadowhand", "shadow"])
@pytest.mark.shared
def test_root_pose_composes(shared_hand, name):
    hand, kin = hand_and_kin(shared_hand, name)
    q = torch.as_tensor(random_configs(hand, kin, 3, seed=5))
    root = random_rigid(3, seed=5)
    with torch.no_grad():
        a = kin.link_poses(q, root)
        b = root[:, None] @ kin.link_poses(q)
    assert a.shape == (3, len(hand.token_links), 4, 4)
    torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
    assert not torch.allclose(a, kin.link_poses(q))  # the root pose is not ignored


# --------------------------------------------------------------------------- joint order


CMAP_ALLEGRO_ORDER = tuple(f"joint_{i}.0" for i in [8, 9, 10, 11, 4, 5, 6, 7, 0, 1, 2, 3,
                                                   12, 13, 14, 15])
CMAP_BARRETT_ORDER = tuple(f"bh_j{j}_joint" for j in [32, 33, 11, 12, 13, 21, 22, 23])


@pytest.mark.parametrize("name", HANDS)
@pytest.mark.shared
def test_joint_order_matches_pytorch_kinematics(shared_hand, name):
    hand, kin = hand_and_kin(shared_hand, name)
    chain = pk.build_chain_from_urdf(original_urdf_fixed(hand.source.urdf_path))
    names = tuple(chain.get_joint_parameter_names())
    assert hand.virtual_root is not None
    assert names[:6] == hand.virtual_root.joint_names
    assert names[6:] == hand.joint_names
    if name == "cmap_allegro":
        assert hand.joint_names == CMAP_ALLEGRO_ORDER
    if name == "cmap_barrett":
        assert hand.joint_names == CMAP_BARRETT_ORDER


# --------------------------------------------------------------------------- rotations


def _random_rotvecs(rng, angles: np.ndarray) -> np.ndarray:
    axis = rng.normal(size=(len(angles), 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    return axis * angles[:, None]


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-9), (torch.float32, 1e-5)])
@pytest.mark.parametrize("regime", ["random", "tiny", "near_pi"])
def test_axis_angle_round_trip(regime, dtype, tol):
    rng = np.random.default_rng(6)
    n = 2000
    if regime == "random":
        angles = rng.uniform(0, math.pi, n)
    elif regime == "tiny":
        angles = np.full(n, 1e-7)
    else:
        angles = math.pi - rng.uniform(0, 1e-6, n)
    r = _random_rotvecs(rng, angles)
    R = Rotation.from_rotvec(r).as_matrix()                      # float64 truth
    # axis_angle_to_matrix agrees with scipy (Rodrigues)
    R_ours = rt.axis_angle_to_matrix(torch.as_tensor(r, dtype=dtype)).double().numpy()
    np.testing.assert_allclose(R_ours, R, rtol=0, atol=tol)
    out = rt.matrix_to_axis_angle(torch.as_tensor(R, dtype=dtype)).double().numpy()
    assert out.shape == (n, 3)
    assert np.all(np.linalg.norm(out, axis=1) <= math.pi + tol)
    sc = Rotation.from_matrix(R).as_rotvec()
    # near π, r and −r are the same rotation: compare up to that ambiguity
    amb = np.abs(angles - math.pi) < 1e-3
    err_in = np.abs(out - r).max(1)
    err_sc = np.abs(out - sc).max(1)
    err_in[amb] = np.minimum(err_in[amb], np.abs(out + r).max(1)[amb])
    err_sc[amb] = np.minimum(err_sc[amb], np.abs(out + sc).max(1)[amb])
    assert err_in.max() <= tol, f"max error vs input {err_in.max():.3g}"
    assert err_sc.max() <= tol, f"max error vs scipy {err_sc.max():.3g}"
    # and back: the recovered axis-angle gives the same rotation
    back = rt.axis_angle_to_matrix(torch.as_tensor(out, dtype=torch.float64)).numpy()
    np.testing.assert_allclose(back, R, rtol=0, atol=10 * tol)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_rot6d_round_trip(dtype):
    R = torch.as_tensor(Rotation.random(500, random_state=7).as_matrix(), dtype=dtype)
    d6 = rt.matrix_to_rot6d(R)
    assert d6.shape == (500, 6)
    torch.testing.assert_close(d6[:, :3], R[:, :, 0])   # column convention
    torch.testing.assert_close(d6[:, 3:], R[:, :, 1])
    eps = 1e-12 if dtype == torch.float64 else 1e-5
    torch.testing.assert_close(rt.rot6d_to_matrix(d6), R, rtol=0, atol=eps)
    # a non-orthonormal 6d vector still gives a rotation
    noisy = d6 + 0.1 * torch.randn(d6.shape, generator=torch.Generator().manual_seed(7),
                                   dtype=dtype)
    M = rt.rot6d_to_matrix(noisy)
    I = torch.eye(3, dtype=dtype).expand(500, 3, 3)
    torch.testing.assert_close(M.transpose(-1, -2) @ M, I, rtol=0, atol=10 * eps)
    assert torch.all(torch.linalg.det(M) > 0)


def test_euler_xyz_matches_scipy():
    e = np.random.default_rng(8).uniform(-math.pi, math.pi, size=(500, 3))
    ours = rt.euler_xyz_to_matrix(torch.as_tensor(e)).numpy()
    np.testing.assert_allclose(ours, Rotation.from_euler("XYZ", e).as_matrix(), rtol=0, atol=1e-12)
    # intrinsic XYZ = Rx(a) · Ry(b) · Rz(c)
    a, b, c = e[0]
    Rx = Rotation.from_euler("x", a).as_matrix()
    Ry = Rotation.from_euler("y", b).as_matrix()
    Rz = Rotation.from_euler("z", c).as_matrix()
    np.testing.assert_allclose(ours[0], Rx @ Ry @ Rz, rtol=0, atol=1e-12)


# --------------------------------------------------------------------------- prior


@pytest.mark.parametrize("name", HANDS)
@pytest.mark.shared
def test_prior_shapes_and_limits(shared_hand, name):
    hand, kin = hand_and_kin(shared_hand, name)
    n = 128
    poses, q = sample_prior(kin, n, PriorConfig(), torch.Generator().manual_seed(9))
    L = len(hand.token_links)
    assert poses.shape == (n, L, 6) and q.shape == (n, hand.n_joints)
    assert torch.isfinite(poses).all() and torch.isfinite(q).all()
    lo, hi = hand.finite_limits()
    qn = q.numpy()
    assert np.all(qn >= lo - 1e-12) and np.all(qn <= hi + 1e-12)
    # root at the origin with some rotation: distances of link origins from the root are FK's
    with torch.no_grad():
        T = kin.link_poses(q)
    np.testing.assert_allclose(poses[..., :3].norm(dim=-1).numpy(),
                               T[..., :3, 3].norm(dim=-1).numpy(), rtol=0, atol=1e-10)
    assert np.all(poses[..., 3:].norm(dim=-1).numpy() <= math.pi + 1e-9)


@pytest.mark.shared
def test_prior_mimic_consistent_and_seeded(shared_hand):
    hand, kin = hand_and_kin(shared_hand, "cmap_ezgripper")
    cfg = PriorConfig()
    poses, q = sample_prior(kin, 256, cfg, torch.Generator().manual_seed(10))
    for n, (leader, k, off) in hand.mimic.items():
        torch.testing.assert_close(q[:, hand.joint_names.index(n)],
                                   k * q[:, hand.joint_names.index(leader)] + off,
                                   rtol=0, atol=1e-15)
    # the two leaders vary independently across samples (not all equal)
    assert q.std(dim=0).min() > 0.05
    poses2, q2 = sample_prior(kin, 256, cfg, torch.Generator().manual_seed(10))
    assert torch.equal(poses, poses2) and torch.equal(q, q2)
    poses3, q3 = sample_prior(kin, 256, cfg, torch.Generator().manual_seed(11))
    assert not torch.allclose(q, q3) and not torch.allclose(poses, poses3)


def _haar_cdf(theta):
    """CDF of the rotation angle of a Haar-random rotation: density (1 − cos θ)/π on [0, π]."""
    return (theta - np.sin(theta)) / np.pi


@pytest.mark.shared
def test_prior_root_rotations_haar(shared_hand):
    # Haar: E[cos θ] = −1/2 (since E[R] = 0, trace = 1 + 2 cos θ), E[cos² θ] = 1/2
    R = sample_root_rotations(4000, PriorConfig(root_rotation="uniform"),
                              torch.Generator().manual_seed(12), dtype=torch.float64,
                              device=torch.device("cpu"))
    I = torch.eye(3, dtype=torch.float64).expand(4000, 3, 3)
    torch.testing.assert_close(R.transpose(-1, -2) @ R, I, rtol=0, atol=1e-12)
    assert torch.all(torch.linalg.det(R) > 0)
    cos = ((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1).numpy()
    assert abs(cos.mean() + 0.5) < 0.05
    assert abs((cos ** 2).mean() - 0.5) < 0.05
    assert stats.kstest(np.arccos(cos), _haar_cdf).pvalue > 0.01

    # the same through the prior's poses: cmap_barrett's first token link is its root frame
    hand, kin = hand_and_kin(shared_hand, "cmap_barrett")
    assert hand.token_links[0] == hand.root_link
    poses, _ = sample_prior(kin, 4000, PriorConfig(root_rotation="uniform"),
                            torch.Generator().manual_seed(13))
    assert poses[:, 0, :3].abs().max() < 1e-12                    # root at the origin
    theta = poses[:, 0, 3:].norm(dim=-1).numpy()
    assert abs(np.cos(theta).mean() + 0.5) < 0.05
    assert stats.kstest(theta, _haar_cdf).pvalue > 0.01

    # "euler" (uniform angles) is documented as not uniform on SO(3): the test can tell
    Re = sample_root_rotations(20000, PriorConfig(root_rotation="euler"),
                               torch.Generator().manual_seed(14), dtype=torch.float64,
                               device=torch.device("cpu"))
    ce = ((Re.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1).numpy()
    assert stats.kstest(np.arccos(ce), _haar_cdf).pvalue < 1e-4
