"""Rigid transforms applied to point sets."""

from __future__ import annotations

import torch


def transform_link_points(poses: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Per-link points into the frame the poses are given in.

    Args:
        poses: (B, L, 4, 4) link frames (e.g. root or object frame).
        points: (L, P, 3) points of each link, link frame.

    Returns:
        (B, L, P, 3) the points in the poses' frame.
    """
    return torch.einsum("blij,lpj->blpi", poses[..., :3, :3], points) + poses[:, :, None, :3, 3]
