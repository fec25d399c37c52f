"""Which way each joint closes the hand, derived from geometry (no per-hand table).

For each independent joint, move it alone to its lower and to its upper limit and compare how
close its *moving* token links (its subtree and its mimic followers' subtrees) come to the
**palm** (:func:`pipeline.hands.model.palm_link`, the link where the hand branches into fingers):
the limit at which the moving links' surface points lie closer to the palm's surface centroid
(mean squared distance, root frame) closes the hand — fingers curl in front of the palm, jaws
meet above it, a thumb swings across it. For joints that move the palm itself (a wrist), the
moving points are compared with the centroid of the links that stay instead, and if nothing
stays, the whole hand's spread is used. Joints whose motion changes the measure by less than
1e-4 of its value get sign 0.

Every joint is tested from the *neutral* configuration (every joint at 0 clipped into its
limits, mimic joints following), independently of the others. (Sweeping again with the others
curled was tried: it fixes some proximal joints and breaks distal ones, which then "close" by
lifting the fingertip off a fist.) This is a kinematic heuristic; stages that have an object
(filter, synthesis) derive directions towards the object's surface instead.

Canonical vectors: ``q_closed`` puts every joint at its closing limit; ``q_open`` keeps the
neutral value unless that already is the closing limit, in which case it takes the other limit.
Mimic joints follow their leaders in both.
"""

from __future__ import annotations

import numpy as np
import torch

from pipeline.geometry.transforms import transform_link_points
from pipeline.hands.kinematics import HandKinematics

_REL_TOL = 1e-4


def _closing_measure(p: torch.Tensor, moved: torch.Tensor, palm: int | None) -> torch.Tensor:
    """p: (B, L, P, 3), moved: (L,) bool → (B,) the quantity that closing decreases."""
    if palm is not None and not moved[palm] and moved.any():
        ref = p[:, palm].mean(dim=1)                                   # (B, 3)
        mov = p[:, moved].reshape(p.shape[0], -1, 3)
        return ((mov - ref[:, None]) ** 2).sum(-1).mean(-1)
    if moved.all() or not moved.any():
        flat = p.reshape(p.shape[0], -1, 3)
        return ((flat - flat.mean(dim=1, keepdim=True)) ** 2).sum(-1).mean(-1)
    rest = p[:, ~moved].reshape(p.shape[0], -1, 3).mean(dim=1)       # (B, 3)
    mov = p[:, moved].reshape(p.shape[0], -1, 3)
    return ((mov - rest[:, None]) ** 2).sum(-1).mean(-1)


def closing_directions(kin: HandKinematics, points: np.ndarray, palm: int | None = None
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """points: (L, P, 3) link-frame samples of the token links; palm: token index of the palm
    (None: compare with the resting links only).

    Returns (closing_sign (J,) int8, q_open (J,) float32, q_closed (J,) float32).
    """
    hand = kin.spec
    lo, hi = kin.lower, kin.upper                                    # (J,)
    neutral = kin.apply_mimic(torch.clamp(torch.zeros_like(lo), lo, hi)[None])[0]
    dof = kin.dof_index
    D = dof.numel()
    pts = torch.as_tensor(points, dtype=kin.dtype, device=kin.device)
    q = neutral.repeat(2 * D + 1, 1)
    ar = torch.arange(D)
    q[2 * ar, dof], q[2 * ar + 1, dof] = lo[dof], hi[dof]
    with torch.no_grad():
        p = transform_link_points(kin.link_poses(kin.apply_mimic(q)), pts)              # (2D+1, L, P, 3)
    sign_dof = torch.zeros(D, dtype=torch.int8)
    for i in range(D):
        moved = (p[2 * i] - p[2 * i + 1]).abs().amax(dim=(1, 2)) > 1e-9   # (L,)
        m = _closing_measure(p[[2 * i, 2 * i + 1, 2 * D]], moved, palm)
        if torch.abs(m[1] - m[0]) > _REL_TOL * m[2]:
            sign_dof[i] = 1 if m[1] < m[0] else -1
    n = neutral[dof]
    closed_dof = torch.where(sign_dof > 0, hi[dof], torch.where(sign_dof < 0, lo[dof], n))
    at_closed = torch.isclose(n, closed_dof) & (sign_dof != 0)
    open_dof = torch.where(at_closed, torch.where(sign_dof > 0, lo[dof], hi[dof]), n)
    q_closed = kin.expand(closed_dof[None])[0]
    q_open = kin.expand(open_dof[None])[0]
    sign = np.zeros(hand.n_joints, dtype=np.int8)
    sign[dof.cpu().numpy()] = sign_dof.numpy()
    for name, (leader, k, _) in hand.mimic.items():
        i, l = hand.joint_names.index(name), hand.joint_names.index(leader)
        sign[i] = int(np.sign(k)) * sign[l]
    return sign, q_open.cpu().numpy().astype(np.float32), q_closed.cpu().numpy().astype(np.float32)
