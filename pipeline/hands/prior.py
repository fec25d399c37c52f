"""The morphology prior (SOMO §3.3): hand configurations from forward-kinematic exploration.

Per sample: one blend factor α ~ U(α_lo, α_hi) shared by all independent joints,
``q_base = lower + α · (upper − lower)``; per-joint Gaussian noise with standard deviation
``σ · (upper − lower)``; clamp to the limits; mimic joints follow their leaders. The root frame
sits at the origin with a random orientation: ``uniform`` draws rotations uniformly on SO(3)
(Haar measure; our default, so no orientation is over-represented), ``euler`` draws intrinsic XYZ
angles uniformly in [−π, π]³ as the paper states (not uniform on SO(3)). FK then gives each
token link's pose ``[t (3) m, axis-angle r (3) rad]``, root-at-origin frame.

Continuous joints use the range ``[−π, π]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from pipeline.geometry.rotations import (
    euler_xyz_to_matrix,
    matrix_to_axis_angle,
    random_rotations,
)
from pipeline.hands.kinematics import HandKinematics

ROOT_ROTATIONS = ("uniform", "euler")


@dataclass(frozen=True)
class PriorConfig:
    alpha_low: float = 0.1
    alpha_high: float = 0.9
    sigma: float = 0.1          # fraction of each joint's range
    root_rotation: str = "uniform"

    def __post_init__(self) -> None:
        if not 0.0 <= self.alpha_low <= self.alpha_high <= 1.0:
            raise ValueError("need 0 <= alpha_low <= alpha_high <= 1")
        if self.sigma < 0:
            raise ValueError("sigma must be >= 0")
        if self.root_rotation not in ROOT_ROTATIONS:
            raise ValueError(f"root_rotation must be one of {ROOT_ROTATIONS}")


def sample_joints(kin: HandKinematics, n: int, cfg: PriorConfig, generator: torch.Generator
                  ) -> torch.Tensor:
    """(n, J) joint vectors, canonical order, mimic applied, within limits."""
    dof = kin.dof_index
    lo, hi = kin.lower[dof], kin.upper[dof]                        # (D,)
    rng = hi - lo
    dt = kin.dtype
    alpha = cfg.alpha_low + (cfg.alpha_high - cfg.alpha_low) * torch.rand(
        (n, 1), generator=generator, dtype=dt)
    noise = torch.randn((n, dof.numel()), generator=generator, dtype=dt)
    alpha, noise = alpha.to(kin.device), noise.to(kin.device)
    q_dof = torch.clamp(lo + alpha * rng + cfg.sigma * rng * noise, lo, hi)
    return kin.expand(q_dof)


def sample_root_rotations(n: int, cfg: PriorConfig, generator: torch.Generator, *,
                          dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """(n, 3, 3) root orientations."""
    if cfg.root_rotation == "uniform":
        return random_rotations(n, generator, dtype=dtype, device=device)
    e = (torch.rand((n, 3), generator=generator, dtype=dtype) * 2 - 1) * math.pi
    return euler_xyz_to_matrix(e.to(device))


def sample_prior(kin: HandKinematics, n: int, cfg: PriorConfig, generator: torch.Generator
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """Draw ``n`` prior samples.

    Returns:
        poses: (n, L, 6) ``[t, axis-angle]`` of the token links, root at the origin.
        q: (n, J) joint vectors, canonical order.
    """
    q = sample_joints(kin, n, cfg, generator)
    R = sample_root_rotations(n, cfg, generator, dtype=kin.dtype, device=kin.device)
    with torch.no_grad():
        # hot path: pk's frames (F, n, 4, 4) → token rows [R_l | t_l] (L, n, 3, 4), rotated by
        # the root (its translation is 0) in one product; q is already mimic-consistent
        F = kin.chain.forward_kinematics_tensor(q)
        top = F[:, :, :3, :].index_select(0, kin.frame_index)
        M = torch.einsum("bij,lbjk->blik", R, top)                 # (n, L, 3, 4)
        poses = torch.cat([M[..., 3], matrix_to_axis_angle(M[..., :3])], dim=-1)
    return poses, q
