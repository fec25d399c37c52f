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
    """R: (..., 3, 3) → r: (..., 3), angle in [0, π]."""
    return rc.quaternion_to_axis_angle(matrix_to_quaternion(R))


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
