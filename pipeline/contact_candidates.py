"""Per-hand point sets for grasp synthesis, derived from the stored link surface points alone
(no per-hand table; nothing depends on a hand's name).

From the hands store (``link_points (L, K, 6)`` xyz + unit normal in each link's frame,
``token_parent``, ``q_open``/``q_closed``, ``link_radius``) and the hand's kinematics:

- **Palm**: the token link where the kinematic tree first branches into two or more sub-trees
  holding moving joints (walking down from the root frame, a wrist chain skipped); a
  geometry-less branching link gives its nearest token ancestor, else the first token link.
- **Half-closed pose** ``q_half = q_open + ½ (q_closed − q_open)`` (mimic-consistent: the mimic
  map is affine). **Moving links**: token links whose points move, in the palm frame, when the
  hand closes. **Fingertips**: moving links with no token child.
- **Palm normal** (root frame): unit vector from the palm's surface centroid to the mean of the
  fingertip centroids at ``q_half``. **Reach**: the largest palm-centroid → fingertip-point
  distance at ``q_open`` (m).
- **Contact candidates**: on a moving link, the points whose outward normal faces the way the
  point moves when the hand closes (``n · v̂ ≥ contact_cos`` with ``v = ∂p/∂α`` at ``q_half``, palm
  frame), farthest-point sampled to a count that grows with the link's depth below the palm
  (``contacts_min`` proximal … ``contacts_max`` at the deepest link); the palm keeps
  ``contacts_palm`` points whose normal faces along the palm normal. Links that neither move
  nor are the palm get none.
- **Penetration points**: farthest-point samples of every link's points, the count scaled with
  the link's area (``(radius / median radius)²``) between ``pen_min`` and ``pen_max``.
- **Self-collision spheres**: per link up to ``spheres_per_link`` spheres of one radius inside
  the link's oriented bounding box (:func:`link_spheres`). Pairs are tested between
  different links that are not parent–child in the token tree and whose spheres do not
  already overlap at ``q_open`` (overlap at rest is geometry, not a collision to avoid).

All points are in link frames, metres; tensors live on the device given to
:func:`hand_geometry`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields

import numpy as np
import torch

from pipeline.errors import InputError
from pipeline.kinematics import HandKinematics
from pipeline.urdf_model import parse_urdf_text

_MOVE_EPS = 1e-6        # m per unit α: below this a link does not move when the hand closes


@dataclass(frozen=True)
class HandGeometry:
    """The point sets synthesis evaluates, all in link frames (m).

    C contact candidates, P penetration points, S spheres, M sphere pairs, L token links.
    """

    contact_link: torch.Tensor      # (C,) long, token-link index of each candidate
    contact_points: torch.Tensor    # (C, 3) link frame
    contact_normals: torch.Tensor   # (C, 3) link frame, outward unit normals
    pen_link: torch.Tensor          # (P,) long
    pen_points: torch.Tensor        # (P, 3) link frame
    link_centre: torch.Tensor       # (L, 3) link frame, centre of the link's bounding sphere
    link_bound: torch.Tensor        # (L,) m, its radius (covers every stored point)
    sphere_link: torch.Tensor       # (S,) long
    sphere_centres: torch.Tensor    # (S, 3) link frame
    sphere_radii: torch.Tensor      # (S,) m
    sphere_pairs: torch.Tensor      # (M, 2) long, sphere indices, links not adjacent
    palm: int                       # token-link index of the palm
    fingertips: tuple[int, ...]     # token-link indices
    palm_centroid: torch.Tensor     # (3,) root frame at q_half
    palm_normal: torch.Tensor       # (3,) root frame unit vector at q_half
    reach: float                    # m, palm centroid → farthest fingertip point at q_open
    q_open: torch.Tensor            # (J,)
    q_closed: torch.Tensor          # (J,)

    def to(self, device: str | torch.device, dtype: torch.dtype = torch.float32
           ) -> "HandGeometry":
        """A copy on ``device``; floating tensors cast to ``dtype``."""
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, torch.Tensor):
                v = v.to(device=device, dtype=dtype if v.is_floating_point() else v.dtype)
            out[f.name] = v
        return HandGeometry(**out)


def fps(points: np.ndarray, k: int) -> np.ndarray:
    """Farthest-point sampling. points: (N, 3) → (min(k, N),) indices, deterministic (starts
    from the point farthest from the centroid)."""
    n = len(points)
    if k >= n:
        return np.arange(n)
    out = np.empty(k, dtype=np.int64)
    out[0] = int(np.argmax(((points - points.mean(0)) ** 2).sum(1)))
    d = ((points - points[out[0]]) ** 2).sum(1)
    for i in range(1, k):
        out[i] = int(np.argmax(d))
        d = np.minimum(d, ((points - points[out[i]]) ** 2).sum(1))
    return out


def palm_index(kin: HandKinematics) -> int:
    """Token index of the palm: the first link below the root frame where the tree branches
    into ≥ 2 sub-trees holding moving joints (see the module docstring)."""
    robot = parse_urdf_text(kin.spec.urdf)
    tokens = {n: i for i, n in enumerate(kin.spec.token_links)}
    moving: dict[str, bool] = {}

    def has_moving(link: str) -> bool:
        if link not in moving:
            moving[link] = any(j.type != "fixed" or has_moving(j.child)
                               for j in robot.child_joints(link))
        return moving[link]

    parent = {j.child: j.parent for j in robot.joints}
    link = robot.root
    while True:
        branches = [j for j in robot.child_joints(link) if j.type != "fixed" or has_moving(j.child)]
        if len(branches) != 1:
            break
        link = branches[0].child
    while link is not None and link not in tokens:
        link = parent.get(link)
    return tokens[link] if link is not None else 0


def _link_depths(token_parent: np.ndarray, moving: np.ndarray) -> np.ndarray:
    """(L,) number of moving token links on the path from each link up to (and including)
    itself."""
    depth = np.zeros(len(token_parent), dtype=np.int64)
    for i in range(len(token_parent)):            # parents precede children (depth-first order)
        p = token_parent[i]
        depth[i] = (depth[p] if p >= 0 else 0) + int(moving[i])
    return depth


def _world(T: torch.Tensor, pts: torch.Tensor) -> torch.Tensor:
    """T: (L, 4, 4), pts: (L, K, 3) link frame → (L, K, 3) in T's frame."""
    return torch.einsum("lij,lkj->lki", T[:, :3, :3], pts) + T[:, None, :3, 3]


def link_spheres(pts: np.ndarray, k: int, shrink: float = 0.9) -> tuple[np.ndarray, np.ndarray]:
    """Spheres inside one link. pts: (K, 3) link-frame surface samples → centres (n, 3), radii
    (n,), n ≤ k, m.

    The link's principal axes give an oriented box (robust 2–98 % extents, so stray interior or
    outlier samples do not inflate it); every sphere has radius ``r = shrink`` × the box's
    smallest half-extent, and the centres are farthest-point samples of the surface samples
    clamped into the box inset by ``r`` (a capsule's lie on its axis, a plate's on its
    mid-plane), as many as cover that inner box at a spacing of about ``r``
    (``Π (1 + inner half-extent / r)``, at most k: a sphere link gets one).
    """
    c = pts.mean(0)
    _, _, vt = np.linalg.svd(pts - c, full_matrices=False)           # rows: principal axes
    local = (pts - c) @ vt.T                                          # (K, 3)
    lo, hi = np.percentile(local, 2, axis=0), np.percentile(local, 98, axis=0)
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    r = shrink * float(half.min())
    inner = np.maximum(half - r, 0.0)
    n = int(min(k, np.ceil(np.prod(1.0 + inner / max(r, 1e-9)))))
    core = np.clip(local, mid - inner, mid + inner)
    core = core[fps(core, max(n, 1))]
    return core @ vt + c, np.full(len(core), r)


def hand_geometry(kin: HandKinematics, arrays: Mapping[str, np.ndarray], *,
                  contacts_min: int = 4, contacts_max: int = 12, contacts_palm: int = 6,
                  contact_cos: float = 0.4, pen_min: int = 32, pen_max: int = 128,
                  spheres_per_link: int = 8, device: str | torch.device = "cpu",
                  dtype: torch.dtype = torch.float32) -> HandGeometry:
    """Derive contact candidates, penetration points and self-collision spheres.

    Args:
        kin: the hand's kinematics (any device; evaluated in float64 on the CPU here).
        arrays: the hand's stored arrays (``StoredHand.arrays``): ``link_points (L, K, 6)`` link
            frame, ``link_radius (L,)`` m, ``token_parent (L,)``, ``q_open``/``q_closed (J,)``.
        contacts_min/contacts_max: candidates on the shallowest/deepest moving link.
        contacts_palm: candidates kept on the palm. contact_cos: minimum cosine between a
            candidate's normal and its closing motion (palm: the palm normal).
        pen_min/pen_max: penetration points per link (scaled with link area).
        spheres_per_link: self-collision spheres per link.

    Returns:
        :class:`HandGeometry` on ``device``.
    """
    lp = np.asarray(arrays["link_points"], dtype=np.float64)         # (L, K, 6)
    L = lp.shape[0]
    if L != len(kin.spec.token_links):
        raise InputError(f"link_points has {L} links but the kinematics has "
                         f"{len(kin.spec.token_links)} token links",
                         fix="pass the arrays and kinematics of the same stored hand")
    pts, nrm = lp[..., :3], lp[..., 3:]
    parent = np.asarray(arrays["token_parent"], dtype=np.int64)
    q_open = torch.as_tensor(np.asarray(arrays["q_open"]), dtype=torch.float64)
    q_closed = torch.as_tensor(np.asarray(arrays["q_closed"]), dtype=torch.float64)
    spec = kin.spec
    k64 = HandKinematics(spec, device="cpu", dtype=torch.float64)
    palm = palm_index(kin)

    eps = 1e-2
    alphas = torch.tensor([0.5, 0.5 - eps, 0.5 + eps, 0.0], dtype=torch.float64)
    q = q_open + alphas[:, None] * (q_closed - q_open)               # (4, J)
    with torch.no_grad():
        T = k64.link_poses(q)                                        # (4, L, 4, 4) root frame
    P = torch.as_tensor(pts)
    N = torch.as_tensor(nrm)
    Tp_inv = torch.linalg.inv(T[:, palm])                             # palm frame per pose
    in_palm = Tp_inv[:, None] @ T                                     # (4, L, 4, 4)
    w = [_world(in_palm[i], P).numpy() for i in range(3)]
    v = (w[2] - w[1]) / (2 * eps)                                    # (L, K, 3) palm frame
    n_half = torch.einsum("lij,lkj->lki", in_palm[0, :, :3, :3], N).numpy()
    speed = np.linalg.norm(v, axis=-1)                               # (L, K)
    moving = speed.max(axis=1) > _MOVE_EPS
    moving[palm] = False
    has_child = np.zeros(L, dtype=bool)
    has_child[parent[parent >= 0]] = True
    tips = tuple(int(i) for i in np.flatnonzero(moving & ~has_child))
    if not tips:
        raise InputError(f"hand {spec.name!r}: no link moves when the hand closes (closing_sign "
                         "is 0 for every joint), so it has no fingers to grasp with",
                         fix="give the hand joints that close, or rebuild the hands store")

    root_half = _world(T[0], P).numpy()                              # (L, K, 3) root frame
    root_open = _world(T[3], P).numpy()
    palm_c = root_half[palm].mean(0)
    tip_c = np.stack([root_half[i].mean(0) for i in tips]).mean(0)
    pn = tip_c - palm_c
    if np.linalg.norm(pn) < 1e-9:
        raise InputError(f"hand {spec.name!r}: the fingertips' centroid coincides with the palm's",
                         fix="check the hand's geometry (hands check)")
    pn /= np.linalg.norm(pn)
    palm_open_c = root_open[palm].mean(0)
    reach = float(max(np.linalg.norm(root_open[i] - palm_open_c, axis=1).max() for i in tips))
    pn_palm = (Tp_inv[0, :3, :3].numpy() @ pn)                       # palm normal, palm frame

    depth = _link_depths(parent, moving)
    dmax = max(int(depth.max()), 1)
    c_link, c_idx, p_link, p_idx, s_link, s_c, s_r = [], [], [], [], [], [], []
    med_r = float(np.median(arrays["link_radius"]))
    for l in range(L):
        if l == palm:
            score = n_half[l] @ pn_palm
            count = contacts_palm
        elif moving[l]:
            score = (n_half[l] * v[l]).sum(-1) / np.maximum(speed[l], 1e-12)
            frac = (depth[l] - 1) / max(dmax - 1, 1)
            count = int(round(contacts_min + frac * (contacts_max - contacts_min)))
        else:
            count = 0
        if count > 0:
            keep = np.flatnonzero(score >= contact_cos)
            if len(keep) < count:
                keep = np.argsort(-score)[:count]
            sel = keep[fps(pts[l, keep], count)]
            c_link.append(np.full(len(sel), l))
            c_idx.append(sel)
        r_l = float(arrays["link_radius"][l])
        n_pen = int(np.clip(round(pen_min * (r_l / max(med_r, 1e-9)) ** 2), pen_min, pen_max))
        sel = fps(pts[l], n_pen)
        p_link.append(np.full(len(sel), l))
        p_idx.append(sel)
        c, r = link_spheres(pts[l], spheres_per_link)
        s_link.append(np.full(len(c), l))
        s_c.append(c)
        s_r.append(r)
    c_link_a, c_idx_a = np.concatenate(c_link), np.concatenate(c_idx)
    p_link_a, p_idx_a = np.concatenate(p_link), np.concatenate(p_idx)
    s_link_a, s_c_a, s_r_a = np.concatenate(s_link), np.concatenate(s_c), np.concatenate(s_r)

    # sphere pairs: different, non-adjacent links, not overlapping at the open pose
    Ts = T[3][torch.as_tensor(s_link_a)]                             # (S, 4, 4)
    c_open = (torch.einsum("sij,sj->si", Ts[:, :3, :3], torch.as_tensor(s_c_a))
              + Ts[:, :3, 3]).numpy()
    li, lj = s_link_a[:, None], s_link_a[None, :]
    adjacent = (parent[li] == lj) | (parent[lj] == li)
    gap = np.linalg.norm(c_open[:, None] - c_open[None], axis=-1) - (s_r_a[:, None] + s_r_a[None])
    overlap = np.zeros((L, L), dtype=bool)
    a, b = np.nonzero(gap < 0)
    overlap[s_link_a[a], s_link_a[b]] = True
    ok = (li < lj) & ~adjacent & ~overlap[li, lj]
    pairs = np.argwhere(ok)

    centre = 0.5 * (pts.min(axis=1) + pts.max(axis=1))               # (L, 3)
    bound = np.linalg.norm(pts - centre[:, None], axis=-1).max(axis=1)

    def t(x: np.ndarray, long: bool = False) -> torch.Tensor:
        return torch.as_tensor(x, dtype=torch.long if long else dtype, device=device)

    return HandGeometry(
        contact_link=t(c_link_a, True), contact_points=t(pts[c_link_a, c_idx_a]),
        contact_normals=t(nrm[c_link_a, c_idx_a]),
        pen_link=t(p_link_a, True), pen_points=t(pts[p_link_a, p_idx_a]),
        link_centre=t(centre), link_bound=t(bound),
        sphere_link=t(s_link_a, True), sphere_centres=t(s_c_a), sphere_radii=t(s_r_a),
        sphere_pairs=t(pairs, True), palm=palm, fingertips=tips,
        palm_centroid=t(palm_c), palm_normal=t(pn), reach=reach,
        q_open=t(q_open.numpy()), q_closed=t(q_closed.numpy()))
