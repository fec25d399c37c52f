"""Which way each joint closes the hand, derived from geometry (no per-hand table).

For each independent joint, starting from the *neutral* configuration (every joint at 0 clipped
into its limits, mimic joints following), move that joint alone to its lower and to its upper
limit. The token links that move (its subtree, and its mimic followers' subtrees) are compared with
the links that stay: the limit at which the moving links' surface points lie closer (mean squared
distance, root frame) to the centroid of the resting links' points closes the hand — fingers curl
towards the palm, jaws meet, a thumb swings across. If nothing stays (a joint that carries the
whole hand), the whole hand's spread about its own centroid is used instead. Joints whose motion
changes the measure by less than 1e-4 of its neutral value get sign 0.

Canonical vectors: ``q_closed`` puts every joint at its closing limit; ``q_open`` keeps the
neutral value unless that already is the closing limit, in which case it takes the other limit.
Mimic joints follow their leaders in both.
"""

from __future__ import annotations

import numpy as np
import torch

from pipeline.kinematics import HandKinematics

_REL_TOL = 1e-4


def _world_points(kin: HandKinematics, q: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """q: (B, J), points: (L, P, 3) link frame → (B, L, P, 3) root frame."""
    T = kin.link_poses(q)                                           # (B, L, 4, 4)
    return torch.einsum("blij,lpj->blpi", T[..., :3, :3], points) + T[:, :, None, :3, 3]


def _closing_measure(p: torch.Tensor, moved: torch.Tensor) -> torch.Tensor:
    """p: (B, L, P, 3), moved: (L,) bool → (B,) the quantity that closing decreases."""
    if moved.all() or not moved.any():
        flat = p.reshape(p.shape[0], -1, 3)
        return ((flat - flat.mean(dim=1, keepdim=True)) ** 2).sum(-1).mean(-1)
    rest = p[:, ~moved].reshape(p.shape[0], -1, 3).mean(dim=1)       # (B, 3)
    mov = p[:, moved].reshape(p.shape[0], -1, 3)
    return ((mov - rest[:, None]) ** 2).sum(-1).mean(-1)


def closing_directions(kin: HandKinematics, points: np.ndarray, *, max_sweeps: int = 6
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """points: (L, P, 3) link-frame samples of the token links.

    Returns (closing_sign (J,) int8, q_open (J,) float32, q_closed (J,) float32).
    """
    hand = kin.spec
    lo, hi = kin.lower, kin.upper                                    # (J,)
    neutral = kin.apply_mimic(torch.clamp(torch.zeros_like(lo), lo, hi)[None])[0]
    dof = kin.dof_index
    D = dof.numel()
    pts = torch.as_tensor(points, dtype=kin.dtype, device=kin.device)
    sign_dof = torch.zeros(D, dtype=torch.int8)
    current = neutral.clone()
    with torch.no_grad():
        for _ in range(max_sweeps):
            changed = False
            for i in range(D):
                j = dof[i]
                q = current.repeat(3, 1)
                q[0, j], q[1, j], q[2, j] = lo[j], hi[j], neutral[j]
                p = _world_points(kin, kin.apply_mimic(q), pts)          # (3, L, P, 3)
                moved = (p[0] - p[1]).abs().amax(dim=(1, 2)) > 1e-9     # (L,)
                m = _closing_measure(p, moved)
                new = 0
                if torch.abs(m[1] - m[0]) > _REL_TOL * m[2]:
                    new = 1 if m[1] < m[0] else -1
                if new != int(sign_dof[i]):
                    sign_dof[i] = new
                    changed = True
                current[j] = hi[j] if new > 0 else lo[j] if new < 0 else neutral[j]
                current = kin.apply_mimic(current[None])[0]
            if not changed:
                break
    closed_dof = current[dof]
    n = neutral[dof]
    at_closed = torch.isclose(n, closed_dof) & (sign_dof != 0)
    other = torch.where(sign_dof > 0, lo[dof], hi[dof])
    open_dof = torch.where(at_closed, other, n)
    q_closed = kin.expand(closed_dof[None])[0]
    q_open = kin.expand(open_dof[None])[0]
    sign = np.zeros(hand.n_joints, dtype=np.int8)
    sign[dof.cpu().numpy()] = sign_dof.numpy()
    for name, (leader, k, _) in hand.mimic.items():
        i, l = hand.joint_names.index(name), hand.joint_names.index(leader)
        sign[i] = int(np.sign(k)) * sign[l]
    return sign, q_open.cpu().numpy().astype(np.float32), q_closed.cpu().numpy().astype(np.float32)
