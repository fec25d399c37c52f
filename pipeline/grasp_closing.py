"""Where the stability test starts and what it squeezes towards, from geometry alone.

:func:`closing_signs` decides per grasp and joint which way the joint closes on the object;
:func:`closing_targets` turns that into D(R,O)'s start (``outer_q``, opened 25 %) and target
(``inner_q``, squeezed 15 %); :func:`penetration_depth` measures how deep the input grasp is
inside the object. Batched torch over grasps; the simulation itself is :mod:`pipeline.stability`.
"""

from __future__ import annotations

import numpy as np
import torch

from pipeline.kinematics import HandKinematics
from pipeline.object_sdf import SDFGrid


def _world_points(kin: HandKinematics, q: torch.Tensor, root_pose: torch.Tensor,
                  points: torch.Tensor) -> torch.Tensor:
    """q (B, J) as stored, root_pose (B, 4, 4) object frame, points (L, P, 3) link frame →
    (B, L, P, 3) object frame."""
    T = kin.link_poses(q, root_pose, mimic=False)
    return torch.einsum("blij,lpj->blpi", T[..., :3, :3], points) + T[:, :, None, :3, 3]


def closing_signs(kin: HandKinematics, points: np.ndarray, q: np.ndarray, root_pose: np.ndarray,
                  sdf: SDFGrid, min_cos: float, eps: float = 1e-3, reach: float = 0.01
                  ) -> np.ndarray:
    """Which way each joint closes the hand on the object, at each grasp (geometry only).

    For joint j, every surface point of the token links it moves gets its velocity ``v`` under a
    small increase of q_j (finite difference, ``eps`` rad or m, mimic joints moved alone) and the
    direction ``u = −∇sdf`` towards the object's surface (the object's inward normal near it).
    Points are weighted by ``w = exp(−max(sdf, 0) / reach)``, so the links near the object
    decide. ``c_j = Σ w v·u / Σ w ‖v‖`` is the weighted mean cosine between the motion and
    "into the object"; sign = sign(c_j) where ``|c_j| ≥ min_cos``, else 0 (a joint whose motion
    slides along the object, like finger abduction, is held).

    Args:
        points: (L, P, 3) link-frame surface samples of the token links.
        q: (B, J) grasps' joint values (as stored); root_pose: (B, 4, 4) object frame.
        sdf: the object's signed distance (positive outside), object frame.

    Returns:
        (B, J) int8 in {-1, 0, +1}.
    """
    B, J = q.shape
    qt = torch.as_tensor(q, dtype=torch.float64)
    rt = torch.as_tensor(root_pose, dtype=torch.float64)
    pts = torch.as_tensor(points, dtype=torch.float64)
    kin64 = kin if kin.dtype == torch.float64 else HandKinematics(kin.spec, dtype=torch.float64)
    with torch.no_grad():
        p0 = _world_points(kin64, qt, rt, pts)                                  # (B, L, P, 3)
    x = p0.detach().to(sdf.values.dtype).requires_grad_(True)
    d = sdf(x)
    (grad,) = torch.autograd.grad(d.sum(), x)
    d, grad = d.detach().to(torch.float64), grad.to(torch.float64)
    u = -grad / grad.norm(dim=-1, keepdim=True).clamp_min(1e-9)                # (B, L, P, 3)
    w = torch.exp(-d.clamp_min(0) / reach)                                     # (B, L, P)
    cos = torch.zeros(B, J, dtype=torch.float64)
    with torch.no_grad():
        for j in range(J):
            q1 = qt.clone()
            q1[:, j] += eps
            v = (_world_points(kin64, q1, rt, pts) - p0) / eps                 # (B, L, P, 3)
            along = (w * (v * u).sum(-1)).flatten(1).sum(1)
            speed = (w * v.norm(dim=-1)).flatten(1).sum(1)
            cos[:, j] = along / speed.clamp_min(1e-12)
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
