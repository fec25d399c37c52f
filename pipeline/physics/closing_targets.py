"""Where the stability test starts and what it squeezes towards, from geometry alone.

:func:`closing_signs` decides per grasp and joint which way the joint closes on the object;
:func:`closing_targets` turns that into D(R,O)'s start (``outer_q``, opened 25 %) and target
(``inner_q``, squeezed 15 %); :func:`penetration_depth` measures how deep the input grasp is
inside the object. Batched torch over grasps; the simulation itself is :mod:`pipeline.physics.stability`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from pipeline.geometry.transforms import transform_link_points
from pipeline.hands.kinematics import HandKinematics
from pipeline.hands.store import StoredHand
from pipeline.objects.sdf import SDFGrid
from pipeline.objects.store import StoredObject

SIGN_POINTS = 32          # surface samples per link for the closing-direction test
TARGET_BATCH = 64         # grasps per batch for closing signs / penetration


@dataclass(frozen=True)
class ClosingGeometry:
    """What :func:`closing_signs` needs of one hand, built once (:func:`closing_geometry`).

    ``child_frame``: (J,) chain-frame index of each joint's child link (= the joint frame);
    ``axis``: (J, 3) joint axes in that frame; ``prismatic``: (J,) bool; ``moves``: (J, L)
    bool, token link l moves when joint j alone moves; ``points``: (L, P, 3) link-frame
    surface samples of the token links.
    """

    kin: HandKinematics
    child_frame: torch.Tensor
    axis: torch.Tensor
    prismatic: torch.Tensor
    moves: torch.Tensor
    points: torch.Tensor


def closing_geometry(kin: HandKinematics, points: np.ndarray, joint_axes: np.ndarray,
                     joint_types: list[str] | tuple[str, ...]) -> ClosingGeometry:
    """points: (L, P, 3) link frame; joint_axes: (J, 3) joint frame; joint_types: (J,)."""
    names = kin.spec.joint_names
    frame_of = {}
    for f in kin.chain.get_frame_names(exclude_fixed=False):
        j = kin.chain.find_frame(f).joint
        if j.joint_type != "fixed":
            frame_of[j.name] = f
    child = kin.chain.get_frame_indices(*[frame_of[n] for n in names])
    # which links move with each joint: perturb each joint alone at a mid configuration
    mid = ((kin.lower + kin.upper) / 2)[None]
    dq = torch.eye(len(names), dtype=kin.dtype, device=kin.device) * 0.1
    with torch.no_grad():
        T0 = kin.link_poses(mid, mimic=False)                                # (1, L, 4, 4)
        T1 = kin.link_poses(mid + dq, mimic=False)                           # (J, L, 4, 4)
    moves = (T1 - T0).abs().flatten(2).amax(-1) > 1e-9                        # (J, L)
    return ClosingGeometry(kin, child, torch.as_tensor(joint_axes, dtype=kin.dtype),
                           torch.tensor([t == "prismatic" for t in joint_types]), moves,
                           torch.as_tensor(points, dtype=kin.dtype))


def closing_signs(geom: ClosingGeometry, q: np.ndarray, root_pose: np.ndarray, sdf: SDFGrid,
                  min_cos: float, reach: float = 0.01) -> np.ndarray:
    """Which way each joint closes the hand on the object, at each grasp (geometry only).

    For joint j, every surface point of the token links it moves gets its velocity ``v`` under
    an increase of q_j alone (``a × (p − o)`` for a revolute joint with world axis ``a`` through
    ``o``, ``a`` for a prismatic one) and the direction ``u = −∇sdf`` towards the object's
    surface (the object's inward normal near it). Points are weighted by
    ``w = exp(−max(sdf, 0) / reach)``, so the links near the object decide.
    ``c_j = Σ w v·u / Σ w ‖v‖`` is the weighted mean cosine between the motion and "into the
    object"; sign = sign(c_j) where ``|c_j| ≥ min_cos``, else 0 (a joint whose motion slides
    along the object, like finger abduction, is held).

    Args:
        q: (B, J) grasps' joint values (as stored); root_pose: (B, 4, 4) object frame.
        sdf: the object's signed distance (positive outside), object frame.

    Returns:
        (B, J) int8 in {-1, 0, +1}.
    """
    kin = geom.kin
    qt = torch.as_tensor(q, dtype=kin.dtype)
    rt = torch.as_tensor(root_pose, dtype=kin.dtype)
    with torch.no_grad():
        F = kin.chain.forward_kinematics_tensor(qt)                          # (Fr, B, 4, 4)
        TL = rt[:, None] @ F.index_select(0, kin.frame_index).transpose(0, 1)  # (B, L, 4, 4)
        TJ = rt[:, None] @ F.index_select(0, geom.child_frame).transpose(0, 1)  # (B, J, 4, 4)
        p = transform_link_points(TL, geom.points)
    x = p.detach().to(sdf.values.dtype).requires_grad_(True)
    d = sdf(x)
    (grad,) = torch.autograd.grad(d.sum(), x)
    with torch.no_grad():
        d, grad = d.to(kin.dtype), grad.to(kin.dtype)
        u = -grad / grad.norm(dim=-1, keepdim=True).clamp_min(1e-9)            # (B, L, P, 3)
        w = torch.exp(-d.clamp_min(0) / reach)                                 # (B, L, P)
        a = (TJ[..., :3, :3] @ geom.axis[:, :, None])[..., 0]                  # (B, J, 3)
        o = TJ[..., :3, 3]                                                     # (B, J, 3)
        rel = p[:, None] - o[:, :, None, None]                                 # (B, J, L, P, 3)
        v = torch.where(geom.prismatic[None, :, None, None, None],
                        a[:, :, None, None].expand_as(rel),
                        torch.cross(a[:, :, None, None].expand_as(rel), rel, dim=-1))
        v = v * geom.moves[None, :, :, None, None]
        along = (w[:, None] * (v * u[:, None]).sum(-1)).flatten(2).sum(-1)      # (B, J)
        speed = (w[:, None] * v.norm(dim=-1)).flatten(2).sum(-1)
        cos = along / speed.clamp_min(1e-12)
    s = torch.sign(cos)
    s[cos.abs() < min_cos] = 0
    return s.to(torch.int8).numpy()


def closing_targets(q: np.ndarray, sign: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                    open_fraction: float, squeeze_fraction: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    """D(R,O)'s start and target: q (B, J), sign (B, J) from :func:`closing_signs`, limits (J,).

    Returns (outer_q, inner_q), each (B, J): open by ``open_fraction`` of the way to the opening
    limit, squeeze ``squeeze_fraction`` of the way to the closing limit; sign 0 keeps q."""
    closing_limit = np.where(sign > 0, upper, lower)
    opening_limit = np.where(sign > 0, lower, upper)
    outer = np.where(sign != 0, q + open_fraction * (opening_limit - q), q)
    inner = np.where(sign != 0, q + squeeze_fraction * (closing_limit - q), q)
    return outer.astype(np.float64), inner.astype(np.float64)


def penetration_depth(kin: HandKinematics, points: np.ndarray, q: np.ndarray,
                      root_pose: np.ndarray, sdf: SDFGrid, batch: int = 256) -> np.ndarray:
    """Deepest point of the hand inside the object at the grasp pose.

    Args:
        points: (L, P, 3) link-frame surface samples; q: (B, J) as stored; root_pose: (B, 4, 4).
        sdf: the object's signed distance (positive outside).

    Returns:
        (B,) float32 m, ``max(0, −min sdf)`` over the hand's surface samples.
    """
    out = np.zeros(len(q), dtype=np.float32)
    pts = torch.as_tensor(points, dtype=torch.float32)
    with torch.no_grad():
        for i in range(0, len(q), batch):
            qt = torch.as_tensor(q[i:i + batch], dtype=torch.float32)
            rt = torch.as_tensor(root_pose[i:i + batch], dtype=torch.float32)
            T = kin.link_poses(qt, rt, mimic=False)                           # (b, L, 4, 4)
            d = sdf(transform_link_points(T, pts))                            # (b, L, P)
            out[i:i + batch] = (-d.flatten(1).min(dim=1).values).clamp_min(0).numpy()
    return out


@dataclass(frozen=True)
class HandCloser:
    """One hand's closing machinery, built once per hand (:func:`hand_closer`): its kinematics,
    its :class:`ClosingGeometry` (``SIGN_POINTS`` samples per link) and every surface sample
    ``points`` (L, K, 3), link frame, for the penetration depth."""

    kin: HandKinematics
    geometry: ClosingGeometry
    points: np.ndarray


def hand_closer(sh: StoredHand) -> HandCloser:
    """The :class:`HandCloser` of a stored hand."""
    kin = HandKinematics(sh.kinematic_spec())
    pts = np.asarray(sh.arrays["link_points"][..., :3], dtype=np.float32)      # (L, K, 3)
    step = max(1, pts.shape[1] // SIGN_POINTS)
    geom = closing_geometry(kin, pts[:, ::step], sh.arrays["joint_axis"], sh.attrs["joint_types"])
    return HandCloser(kin, geom, pts)


def grasp_targets(closer: HandCloser, sh: StoredHand, obj: StoredObject, q: np.ndarray,
                  root_pose: np.ndarray, *, min_cos: float, open_fraction: float,
                  squeeze_fraction: float
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Everything the test of n grasps of one (hand, object) pair starts from.

    Args:
        q: (n, J) joint values as stored; root_pose: (n, 4, 4) root frame in the object frame.
        min_cos, open_fraction, squeeze_fraction: the protocol's values.

    Returns:
        (sign (n, J) int8, penetration (n,) float32 m, outer_q (n, J), inner_q (n, J)).
    """
    sdf = obj.sdf()
    signs, pens = [], []
    for i in range(0, len(q), TARGET_BATCH):
        sl = slice(i, i + TARGET_BATCH)
        signs.append(closing_signs(closer.geometry, q[sl], root_pose[sl], sdf, min_cos))
        pens.append(penetration_depth(closer.kin, closer.points, q[sl], root_pose[sl], sdf))
    sign = np.concatenate(signs) if signs else np.zeros(q.shape, np.int8)
    pen = np.concatenate(pens) if pens else np.zeros(len(q), np.float32)
    outer, inner = closing_targets(q, sign, sh.arrays["joint_lower"], sh.arrays["joint_upper"],
                                   open_fraction, squeeze_fraction)
    return sign, pen, outer, inner
