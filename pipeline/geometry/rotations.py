"""Rotation conversions used across somo-data (batched torch, any leading shape ``...``).

Conventions (stated once, used everywhere):

- Rotation matrices act on column vectors: ``p_parent = R @ p_child``.
- Quaternions are ``wxyz`` (real part first), standardised to ``w ≥ 0``.
- Axis-angle ``r`` (3,): unit axis × angle, angle in [0, π] (radians).
- rot6d (6,): the first two **columns** of R, ``[R00, R10, R20, R01, R11, R21]`` (CMap/MultiDex).
  This is *not* pytorch3d's row convention.
- Euler ``xyz`` (intrinsic): ``R = Rx(a) · Ry(b) · Rz(c)``, what six virtual root joints compute.

Axis-angle and quaternion maths come from ``pytorch_kinematics.transforms`` (pytorch3d's
well-tested code); this module fixes the conventions on top.
"""

from __future__ import annotations

import torch
from pytorch_kinematics.transforms import rotation_conversions as rc


def matrix_to_quaternion(R: torch.Tensor) -> torch.Tensor:
    """R: (..., 3, 3) → q: (..., 4) wxyz with w ≥ 0."""
    return rc.standardize_quaternion(rc.matrix_to_quaternion(R))


def quaternion_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """q: (..., 4) wxyz (normalised here) → R: (..., 3, 3)."""
    return rc.quaternion_to_matrix(q / q.norm(dim=-1, keepdim=True))


def matrix_to_axis_angle(R: torch.Tensor) -> torch.Tensor:
    """R: (..., 3, 3) → r: (..., 3), angle in [0, π] (the SO(3) logarithm).

    Closed form rather than through quaternions (about 3× faster on the prior's hot path, and
    works on strided views without copying them): the skew part gives ``2 sin θ · axis``; near
    θ = π, where that vanishes, the axis comes from the symmetric part
    ``(R + Rᵀ)/2 − cos θ · I = (1 − cos θ) · axis axisᵀ``.
    """
    v0 = R[..., 2, 1] - R[..., 1, 2]
    v1 = R[..., 0, 2] - R[..., 2, 0]
    v2 = R[..., 1, 0] - R[..., 0, 1]                                 # v = 2 sin θ · axis
    cos = ((R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0) * 0.5).clamp_(-1.0, 1.0)
    sin = 0.5 * torch.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    theta = torch.atan2(sin, cos)
    # r = v · θ / (2 sin θ), with the series θ/(2 sin θ) ≈ 1/2 + θ²/12 near 0
    scale = torch.where(theta < 1e-4, 0.5 + theta * theta / 12.0,
                        theta / (2.0 * sin.clamp_min(1e-30)))
    r = torch.stack([v0 * scale, v1 * scale, v2 * scale], dim=-1)
    near = cos < -0.9999
    if bool(near.any()):  # near π: these rows are few, handle them apart
        Rs = R[near]                                                  # (n, 3, 3)
        c = cos[near]
        S = 0.5 * (Rs + Rs.transpose(-1, -2))
        k = torch.diagonal(Rs, dim1=-2, dim2=-1).argmax(dim=-1)
        col = S[torch.arange(len(k), device=R.device), :, k]          # (n, 3)
        col = col - torch.nn.functional.one_hot(k, 3).to(R.dtype) * c[:, None]
        axis = col / col.norm(dim=-1, keepdim=True).clamp_min(1e-30)
        vs = r[near]
        sgn = torch.where((axis * vs).sum(-1) < 0, -1.0, 1.0).to(R.dtype)
        r[near] = axis * (sgn * theta[near])[:, None]
    return r


def axis_angle_to_matrix(r: torch.Tensor) -> torch.Tensor:
    """r: (..., 3) → R: (..., 3, 3) (Rodrigues)."""
    angle = r.norm(dim=-1, keepdim=True)
    axis = r / angle.clamp_min(1e-12)
    return rc.axis_and_angle_to_matrix_33(axis, angle[..., 0])


def euler_xyz_to_matrix(e: torch.Tensor) -> torch.Tensor:
    """e: (..., 3) intrinsic XYZ (roll, pitch, yaw) → R: (..., 3, 3) = Rx·Ry·Rz."""
    return rc.euler_angles_to_matrix(e, "XYZ")


def matrix_to_euler_xyz(R: torch.Tensor) -> torch.Tensor:
    """R: (..., 3, 3) → e: (..., 3) intrinsic XYZ. Singular at pitch = ±π/2."""
    return rc.matrix_to_euler_angles(R, "XYZ")


def matrix_to_rot6d(R: torch.Tensor) -> torch.Tensor:
    """R: (..., 3, 3) → (..., 6): first two columns, column-major."""
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


def rot6d_to_matrix(d6: torch.Tensor) -> torch.Tensor:
    """(..., 6) → R: (..., 3, 3), the symmetric ("robust") Gram–Schmidt of the CMap code.

    Exact inverse of :func:`matrix_to_rot6d` for a valid rotation.
    """
    def unit(v: torch.Tensor) -> torch.Tensor:
        return v / v.norm(dim=-1, keepdim=True).clamp_min(1e-12)

    a, b = unit(d6[..., 0:3]), unit(d6[..., 3:6])
    m, d = unit(a + b), unit(a - b)
    x, y = unit(m + d), unit(m - d)
    z = torch.cross(x, y, dim=-1)
    return torch.stack([x, y, z], dim=-1)


def random_rotations(n: int, generator: torch.Generator, *, dtype: torch.dtype = torch.float32,
                     device: torch.device | str = "cpu") -> torch.Tensor:
    """(n, 3, 3) rotations uniform on SO(3) (normalised Gaussian quaternions), seeded."""
    q = torch.randn((n, 4), generator=generator, dtype=dtype, device="cpu").to(device)
    return quaternion_to_matrix(q)


def pose_to_vec(T: torch.Tensor) -> torch.Tensor:
    """T: (..., 4, 4) → (..., 6) ``[t (3) m, axis-angle r (3) rad]`` (the SOMO link pose)."""
    return torch.cat([T[..., :3, 3], matrix_to_axis_angle(T[..., :3, :3])], dim=-1)


def vec_to_pose(v: torch.Tensor) -> torch.Tensor:
    """(..., 6) ``[t, r]`` → T: (..., 4, 4)."""
    T = torch.zeros(v.shape[:-1] + (4, 4), dtype=v.dtype, device=v.device)
    T[..., :3, :3] = axis_angle_to_matrix(v[..., 3:])
    T[..., :3, 3] = v[..., :3]
    T[..., 3, 3] = 1.0
    return T
