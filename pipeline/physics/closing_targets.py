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

from pipeline.hands.kinematics import HandKinematics
from pipeline.objects.sdf import SDFGrid


def _world_points(kin: HandKinematics, q: torch.Tensor, root_pose: torch.Tensor,
                  points: torch.Tensor) -> torch.Tensor:
    """q (B, J) as stored, root_pose (B, 4, 4) object frame, points (L, P, 3) link frame →
    (B, L, P, 3) object frame."""
    T = kin.link_poses(q, root_pose, mimic=False)
    return torch.einsum("blij,lpj->blpi", T[..., :3, :3], points) + T[:, :, None, :3, 3]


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
        p = torch.einsum("blij,lpj->blpi", TL[..., :3, :3], geom.points) + TL[:, :, None, :3, 3]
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
            d = sdf(_world_points(kin, qt, rt, pts))                          # (b, L, P)
            out[i:i + batch] = (-d.flatten(1).min(dim=1).values).clamp_min(0).numpy()
    return out
