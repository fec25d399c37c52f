"""Grasp diversity as SOMO reports it (Div.): per independent joint the standard deviation of
its value over a set of grasps, averaged over the hand's revolute joints (rad); prismatic joints
(m) apart."""

from __future__ import annotations

import numpy as np


def diversity(q: np.ndarray, joint_types: list[str], dof: list[int]) -> tuple[float, float]:
    """q (n, J) successful grasps → (mean std of the independent revolute joints, rad; of the
    prismatic ones, m). NaN with fewer than 2 grasps or no such joint."""
    if len(q) < 2:
        return float("nan"), float("nan")
    std = q[:, dof].std(axis=0)
    kinds = np.array([joint_types[j] for j in dof])
    rev = std[kinds != "prismatic"]
    pri = std[kinds == "prismatic"]
    return (float(rev.mean()) if len(rev) else float("nan"),
            float(pri.mean()) if len(pri) else float("nan"))
