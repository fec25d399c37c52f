"""Batched, differentiable forward kinematics of a hand on pytorch-kinematics.

pytorch-kinematics ignores ``<mimic>``; this wrapper applies it (``q_m = k · q_leader + b``) so
FK, sampling and optimisation see the hand's real coupling, while vectors stay full-length
(J joints, canonical order, mimic included).

Frames: link poses are returned in the frame of ``root_pose`` (the object frame in grasp data):
``T_link = root_pose @ T_root_link(q)``; without ``root_pose`` they are in the hand's root frame.
Units: metres, radians.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytorch_kinematics as pk
import torch

from pipeline.core.errors import SchemaError


@dataclass(frozen=True)
class KinematicSpec:
    """What FK needs, from a :class:`~pipeline.hands.model.HandModel` (``.kinematic_spec()``) or
    from the hands store (``StoredHand.kinematic_spec()``).

    urdf: the hand below its root frame (no geometry, no mimic); joint_names (J,), canonical;
    token_links (L,); mimic: joint → (leader, multiplier, offset); lower/upper: (J,) finite.
    """

    name: str
    urdf: str
    joint_names: tuple[str, ...]
    token_links: tuple[str, ...]
    mimic: dict[str, tuple[str, float, float]]
    lower: np.ndarray
    upper: np.ndarray

    @property
    def dof_names(self) -> tuple[str, ...]:
        return tuple(n for n in self.joint_names if n not in self.mimic)

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)


class HandKinematics:
    """FK for one hand on one device/dtype. Build once, call many times.

    Args:
        spec: the hand's :class:`KinematicSpec`.
        device: ``"cpu"`` (default) or ``"cuda"``.
        dtype: float32 (default) or float64.
    """

    def __init__(self, spec: KinematicSpec, device: str | torch.device = "cpu",
                 dtype: torch.dtype = torch.float32) -> None:
        self.spec = spec
        self.device = torch.device(device)
        self.dtype = dtype
        self.chain = pk.build_chain_from_urdf(spec.urdf).to(dtype=dtype, device=self.device)
        names = tuple(self.chain.get_joint_parameter_names())
        if names != spec.joint_names:  # the canonical order is defined to be pk's DFS order
            raise SchemaError(f"hand {spec.name!r}: joint order {spec.joint_names} differs from "
                              f"pytorch_kinematics' {names}",
                              fix="rebuild the hands store with this version of somo-data")
        self.frame_index = self.chain.get_frame_indices(*spec.token_links).to(self.device)
        idx = {n: i for i, n in enumerate(spec.joint_names)}
        m = sorted(spec.mimic.items(), key=lambda kv: idx[kv[0]])
        self.mimic_index = torch.tensor([idx[n] for n, _ in m], dtype=torch.long,
                                        device=self.device)
        self.leader_index = torch.tensor([idx[v[0]] for _, v in m], dtype=torch.long,
                                         device=self.device)
        self.mimic_mult = torch.tensor([v[1] for _, v in m], dtype=dtype, device=self.device)
        self.mimic_offset = torch.tensor([v[2] for _, v in m], dtype=dtype, device=self.device)
        self.dof_index = torch.tensor([idx[n] for n in spec.dof_names], dtype=torch.long,
                                      device=self.device)
        self.lower = torch.as_tensor(spec.lower, dtype=dtype, device=self.device)  # (J,)
        self.upper = torch.as_tensor(spec.upper, dtype=dtype, device=self.device)  # (J,)

    # ---- joint vectors ----------------------------------------------------------------------

    def apply_mimic(self, q: torch.Tensor) -> torch.Tensor:
        """q: (B, J) → (B, J) with every mimic entry recomputed from its leader."""
        if self.mimic_index.numel() == 0:
            return q
        vals = q[:, self.leader_index] * self.mimic_mult + self.mimic_offset
        return q.index_copy(1, self.mimic_index, vals)

    def expand(self, q_dof: torch.Tensor) -> torch.Tensor:
        """q_dof: (B, D) independent joints (``spec.dof_names`` order) → q: (B, J)."""
        q = torch.zeros(q_dof.shape[0], self.spec.n_joints, dtype=q_dof.dtype,
                        device=q_dof.device)
        q = q.index_copy(1, self.dof_index, q_dof)
        return self.apply_mimic(q)

    # ---- poses ------------------------------------------------------------------------------

    def link_poses(self, q: torch.Tensor, root_pose: torch.Tensor | None = None, *,
                   mimic: bool = True) -> torch.Tensor:
        """Token-link poses.

        Args:
            q: (B, J) joint values, canonical order.
            root_pose: (B, 4, 4) root-frame pose (object frame), or None for the root frame.
            mimic: recompute mimic joints from their leaders (True); False uses q as stored
                (how CMap-era tools, which ignore mimic, computed their poses).

        Returns:
            (B, L, 4, 4) poses of ``spec.token_links``. Differentiable in q and root_pose.
        """
        if q.ndim != 2 or q.shape[1] != self.spec.n_joints:
            raise ValueError(f"q must be (B, {self.spec.n_joints}), got {tuple(q.shape)}")
        if mimic:
            q = self.apply_mimic(q)
        T = self.chain.forward_kinematics_tensor(q)          # (F, B, 4, 4)
        T = T.index_select(0, self.frame_index).transpose(0, 1)  # (B, L, 4, 4)
        if root_pose is not None:
            T = root_pose[:, None] @ T
        return T
