"""Per-hand point sets for grasp synthesis, derived from the stored link surface points alone
(no per-hand table; nothing depends on a hand's name).

From the hands store (``link_points (L, K, 6)`` xyz + unit normal in each link's frame,
``token_parent``, ``q_open``/``q_closed``, ``link_radius``) and the hand's kinematics:

- **Palm**: the token link where the kinematic tree first branches into two or more sub-trees
  holding moving joints (walking down from the root frame, a wrist chain skipped); a
  geometry-less branching link gives its nearest token ancestor, else the first token link.
- **Half-closed pose** ``q_half = q_open + ½ (q_closed − q_open)`` (mimic-consistent: the mimic
  map is affine). **Actuating joint** of a link: the nearest joint above it with a closing
  direction (``closing_sign ≠ 0``); **moving links** have one whose motion moves them in the
  palm frame. **Fingertips**: moving links with no token child. **Fingers**: the palm's token
  children, each with the links below it.
- **Palm normal** (root frame): unit vector from the palm's surface centroid to the mean of the
  fingertip centroids at ``q_half``.
- **Contact candidates**: on a moving link, the points whose outward normal faces the way they
  move when the link's actuating joint closes (``n · v̂ ≥ contact_cos``, ``v`` the
  finite-difference velocity at ``q_half``, palm frame: the side that presses on an object),
  farthest-point sampled to a count that grows with the link's depth below the palm
  (``contacts_min`` proximal … ``contacts_max`` at the deepest link); the palm keeps
  ``contacts_palm`` points whose normal faces along the palm normal. Links that neither move
  nor are the palm get none.
- **Penetration points**: farthest-point samples of every link's points, the count scaled with
  the link's area (``(radius / median radius)²``) between ``pen_min`` and ``pen_max``, grouped
  into rows of ``row_width`` near neighbours with a bounding sphere each (so the energy can
  skip rows that are away from the object).
- **Self-collision spheres**: per link up to ``spheres_per_link`` spheres of one radius inside
  the link's oriented bounding box (:func:`link_spheres`). Pairs are tested between
  different links that are not parent–child in the token tree, whose spheres do not already
  overlap at ``q_open`` (overlap at rest is geometry, not a collision to avoid) and that come
  close in some random pose (the others can never collide).

All points are in link frames, metres; tensors live on the device given to
:func:`hand_geometry`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import torch

from pipeline.core.errors import InputError
from pipeline.geometry.sampling import farthest_point_indices
from pipeline.hands.kinematics import HandKinematics
from pipeline.hands.urdf import RobotSpec, parse_urdf_text

_MOVE_EPS = 1e-6        # m per unit α: below this a link does not move when the hand closes


@dataclass(frozen=True)
class HandGeometry:
    """The point sets synthesis evaluates, all in link frames (m).

    C contact candidates, P penetration points, S spheres, M sphere pairs, L token links.
    """

    contact_link: torch.Tensor      # (C,) long, token-link index of each candidate
    contact_points: torch.Tensor    # (C, 3) link frame
    contact_normals: torch.Tensor   # (C, 3) link frame, outward unit normals
    contact_finger: torch.Tensor    # (C,) long, finger of each candidate (-1: palm)
    pen_link: torch.Tensor          # (P,) long
    pen_points: torch.Tensor        # (P, 3) link frame
    pen_rows: torch.Tensor          # (R, W, 3) the same points, rows of near neighbours of one
                                    # link (zero padded), link frame
    pen_row_valid: torch.Tensor     # (R, W) 1 for a point, 0 for padding
    pen_row_link: torch.Tensor      # (R,) long
    pen_row_centre: torch.Tensor    # (R, 3) link frame, centre of the row's bounding sphere
    pen_row_bound: torch.Tensor     # (R,) m, its radius
    sphere_link: torch.Tensor       # (S,) long
    sphere_centres: torch.Tensor    # (S, 3) link frame
    sphere_radii: torch.Tensor      # (S,) m
    sphere_pairs: torch.Tensor      # (M, 2) long, sphere indices, links not adjacent
    palm: int                       # token-link index of the palm
    fingertips: tuple[int, ...]     # token-link indices
    n_fingers: int                  # fingers holding candidates (contact_finger 0 … n − 1)
    palm_centroid: torch.Tensor     # (3,) root frame at q_half
    palm_normal: torch.Tensor       # (3,) root frame unit vector at q_half
    q_open: torch.Tensor            # (J,)
    q_closed: torch.Tensor          # (J,)


def palm_index(kin: HandKinematics, robot: RobotSpec | None = None) -> int:
    """Token index of the palm: the first link below the root frame where the tree branches
    into ≥ 2 sub-trees holding moving joints (see the module docstring)."""
    robot = robot or parse_urdf_text(kin.spec.urdf)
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


def actuating_joints(kin: HandKinematics, closing_sign: np.ndarray,
                     robot: RobotSpec | None = None) -> np.ndarray:
    """(L,) per token link the index (canonical order) of the nearest joint above it that has a
    closing direction (``closing_sign ≠ 0``), -1 when none: the joint that presses the link
    onto an object."""
    robot = robot or parse_urdf_text(kin.spec.urdf)
    index = {n: i for i, n in enumerate(kin.spec.joint_names)}
    above = {j.child: j for j in robot.joints}
    out = np.full(len(kin.spec.token_links), -1, dtype=np.int64)
    for l, name in enumerate(kin.spec.token_links):
        j = above.get(name)
        while j is not None:
            if j.name in index and closing_sign[index[j.name]] != 0:
                out[l] = index[j.name]
                break
            j = above.get(j.parent)
    return out


def finger_roots(token_parent: np.ndarray, palm: int) -> np.ndarray:
    """(L,) for each token link the palm's child it hangs from (its finger), -1 for the palm and
    links not below it."""
    out = np.full(len(token_parent), -1, dtype=np.int64)
    for l in range(len(token_parent)):
        a = l
        while a >= 0 and token_parent[a] != palm:
            a = token_parent[a]
        out[l] = a if a >= 0 and l != palm else -1
    return out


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


def spatial_groups(points: np.ndarray, width: int) -> list[np.ndarray]:
    """Split points (n, 3) into groups of ≤ width near neighbours (recursive median split
    along the widest axis) → index arrays."""
    def split(idx: np.ndarray) -> list[np.ndarray]:
        if len(idx) <= width:
            return [idx]
        p = points[idx]
        ax = int(np.argmax(p.max(0) - p.min(0)))
        order = idx[np.argsort(p[:, ax], kind="stable")]
        half = len(order) // 2
        return split(order[:half]) + split(order[half:])
    return split(np.arange(len(points)))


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
    core = core[farthest_point_indices(core, max(n, 1))]
    return core @ vt + c, np.full(len(core), r)


def hand_geometry(kin: HandKinematics, arrays: Mapping[str, np.ndarray], *,
                  contacts_min: int = 4, contacts_max: int = 12, contacts_palm: int = 6,
                  contact_cos: float = 0.4, pen_min: int = 32, pen_max: int = 128,
                  spheres_per_link: int = 8, pair_samples: int = 512,
                  pair_margin: float = 0.005, row_width: int = 16,
                  device: str | torch.device = "cpu",
                  dtype: torch.dtype = torch.float32) -> HandGeometry:
    """Derive contact candidates, penetration points and self-collision spheres.

    Args:
        kin: the hand's kinematics (any device; evaluated in float64 on the CPU here).
        arrays: the hand's stored arrays (``StoredHand.arrays``): ``link_points (L, K, 6)`` link
            frame, ``link_radius (L,)`` m, ``token_parent (L,)``, ``closing_sign (J,)``,
            ``q_open``/``q_closed (J,)``.
        contacts_min/contacts_max: candidates on the shallowest/deepest moving link.
        contacts_palm: candidates kept on the palm. contact_cos: minimum cosine between a
            candidate's normal and its closing motion (palm: the palm normal).
        pen_min/pen_max: penetration points per link (scaled with link area).
        spheres_per_link: self-collision spheres per link.
        row_width: penetration points per row (rows of near neighbours, culled together).
        pair_samples / pair_margin: sphere pairs are kept only if they come within
            ``pair_margin`` m of each other in one of ``pair_samples`` uniformly random poses
            (seeded; pairs that cannot meet cost time and nothing else).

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
    sign = np.asarray(arrays["closing_sign"], dtype=np.int64)
    spec = kin.spec
    k64 = HandKinematics(spec, device="cpu", dtype=torch.float64)
    robot = parse_urdf_text(spec.urdf)
    palm = palm_index(kin, robot)
    act = actuating_joints(kin, sign, robot)                         # (L,)
    q_half = q_open + 0.5 * (q_closed - q_open)
    v, n_palm, R_palm = _closing_motion(k64, pts, nrm, q_half, sign, act, palm)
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
    with torch.no_grad():
        T = k64.link_poses(torch.stack([q_half, q_open]))            # (2, L, 4, 4) root frame
    half = _world(T[0], torch.as_tensor(pts)).numpy()                # (L, K, 3) root frame
    palm_c = half[palm].mean(0)
    pn = np.stack([half[i].mean(0) for i in tips]).mean(0) - palm_c
    if np.linalg.norm(pn) < 1e-9:
        raise InputError(f"hand {spec.name!r}: the fingertips' centroid coincides with the palm's",
                         fix="check the hand's geometry (hands check)")
    pn /= np.linalg.norm(pn)

    depth = _link_depths(parent, moving)
    dmax = max(int(depth.max()), 1)
    c_link, c_idx, p_link, p_idx, s_link, s_c, s_r = [], [], [], [], [], [], []
    med_r = float(np.median(arrays["link_radius"]))
    for l in range(L):
        if l == palm:
            score = n_palm[l] @ (R_palm.T @ pn)                     # facing the palm normal
            count = contacts_palm
        elif moving[l]:
            score = (n_palm[l] * v[l]).sum(-1) / np.maximum(speed[l], 1e-12)
            frac = (depth[l] - 1) / max(dmax - 1, 1)
            count = round(contacts_min + frac * (contacts_max - contacts_min))
        else:
            count = 0
        if count > 0:
            keep = np.flatnonzero(score >= contact_cos)
            if len(keep) < count:
                keep = np.argsort(-score)[:count]
            sel = keep[farthest_point_indices(pts[l, keep], count)]
            c_link.append(np.full(len(sel), l))
            c_idx.append(sel)
        r_l = float(arrays["link_radius"][l])
        n_pen = int(np.clip(round(pen_min * (r_l / max(med_r, 1e-9)) ** 2), pen_min, pen_max))
        sel = farthest_point_indices(pts[l], n_pen)
        for g in spatial_groups(pts[l, sel], row_width):
            p_link.append(l)
            p_idx.append(sel[g])
        c, r = link_spheres(pts[l], spheres_per_link)
        s_link.append(np.full(len(c), l))
        s_c.append(c)
        s_r.append(r)
    c_link_a, c_idx_a = np.concatenate(c_link), np.concatenate(c_idx)
    root_of = finger_roots(parent, palm)                             # (L,)
    roots = sorted({int(root_of[l]) for l in c_link_a if root_of[l] >= 0})
    c_finger = np.array([roots.index(root_of[l]) if root_of[l] >= 0 else -1 for l in c_link_a],
                        dtype=np.int64)
    rows = _point_rows(pts, p_link, p_idx, row_width)
    s_link_a, s_c_a, s_r_a = np.concatenate(s_link), np.concatenate(s_c), np.concatenate(s_r)
    pairs = _sphere_pairs(k64, T[1], s_link_a, s_c_a, s_r_a, parent, pair_samples, pair_margin)
    p_link_a = np.concatenate([np.full(len(i), l) for l, i in zip(p_link, p_idx)])
    p_idx_a = np.concatenate(p_idx)

    def t(x: np.ndarray, long: bool = False) -> torch.Tensor:
        return torch.as_tensor(x, dtype=torch.long if long else dtype, device=device)

    return HandGeometry(
        contact_link=t(c_link_a, True), contact_points=t(pts[c_link_a, c_idx_a]),
        contact_normals=t(nrm[c_link_a, c_idx_a]), contact_finger=t(c_finger, True),
        pen_link=t(p_link_a, True), pen_points=t(pts[p_link_a, p_idx_a]),
        pen_rows=t(rows[0]), pen_row_valid=t(rows[1]), pen_row_link=t(rows[2], True),
        pen_row_centre=t(rows[3]), pen_row_bound=t(rows[4]),
        sphere_link=t(s_link_a, True), sphere_centres=t(s_c_a), sphere_radii=t(s_r_a),
        sphere_pairs=t(pairs, True), palm=palm, fingertips=tips, n_fingers=len(roots),
        palm_centroid=t(palm_c), palm_normal=t(pn),
        q_open=t(q_open.numpy()), q_closed=t(q_closed.numpy()))


def _closing_motion(k64: HandKinematics, pts: np.ndarray, nrm: np.ndarray,
                    q_half: torch.Tensor, sign: np.ndarray, act: np.ndarray, palm: int
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """At q_half (J,), in the palm frame: the velocity (L, K, 3) of every surface point when its
    link's actuating joint ``act`` (L,) closes alone (central differences, mimic ignored; 0 for
    links without one), the normals (L, K, 3), and the palm's rotation (3, 3) in the root
    frame."""
    used = np.unique(act[act >= 0])
    eps = 1e-3
    q = q_half.repeat(2 * len(used) + 1, 1)                          # last row: q_half itself
    for i, j in enumerate(used):
        q[2 * i, j] += eps * sign[j]
        q[2 * i + 1, j] -= eps * sign[j]
    with torch.no_grad():
        T = k64.link_poses(q, mimic=False)                           # (2U + 1, L, 4, 4) root
    in_palm = (torch.linalg.inv(T[:, palm])[:, None] @ T).numpy()
    v = np.zeros_like(pts)
    for l in np.flatnonzero(act >= 0):
        i = int(np.searchsorted(used, act[l]))
        a, b = in_palm[2 * i, l], in_palm[2 * i + 1, l]
        v[l] = ((pts[l] @ a[:3, :3].T + a[:3, 3]) - (pts[l] @ b[:3, :3].T + b[:3, 3])) / (2 * eps)
    n_palm = nrm @ np.transpose(in_palm[-1, :, :3, :3], (0, 2, 1))
    return v, n_palm, T[-1, palm, :3, :3].numpy()


def _point_rows(pts: np.ndarray, link: list[int], idx: list[np.ndarray], width: int
                ) -> tuple[np.ndarray, ...]:
    """Rows of points (one group of ≤ width points of link[r] per row r): padded points
    (R, W, 3), valid (R, W), row link (R,), bounding-sphere centre (R, 3) and radius (R,)."""
    rows = np.zeros((len(idx), width, 3))
    valid = np.zeros((len(idx), width))
    centre = np.zeros((len(idx), 3))
    bound = np.zeros(len(idx))
    for r, (l, i) in enumerate(zip(link, idx)):
        p = pts[l, i]
        rows[r, :len(i)], valid[r, :len(i)] = p, 1.0
        centre[r] = 0.5 * (p.min(0) + p.max(0))
        bound[r] = np.linalg.norm(p - centre[r], axis=1).max()
    return rows, valid, np.asarray(link, dtype=np.int64), centre, bound


def _sphere_pairs(k64: HandKinematics, T_open: torch.Tensor, link: np.ndarray,
                  centre: np.ndarray, radius: np.ndarray, parent: np.ndarray, samples: int,
                  margin: float) -> np.ndarray:
    """(M, 2) sphere pairs to test: different links, not parent–child, not overlapping at the
    open pose (T_open (L, 4, 4)), within ``margin`` m of each other in one of ``samples``
    uniformly random poses (seeded)."""
    L = len(parent)
    c = torch.as_tensor(centre)
    Ts = T_open[torch.as_tensor(link)]                               # (S, 4, 4)
    c_open = (torch.einsum("sij,sj->si", Ts[:, :3, :3], c) + Ts[:, :3, 3]).numpy()
    li, lj = link[:, None], link[None, :]
    rr = radius[:, None] + radius[None]
    adjacent = (parent[li] == lj) | (parent[lj] == li)
    gap = np.linalg.norm(c_open[:, None] - c_open[None], axis=-1) - rr
    overlap = np.zeros((L, L), dtype=bool)
    a, b = np.nonzero(gap < 0)
    overlap[link[a], link[b]] = True
    ok = (li < lj) & ~adjacent & ~overlap[li, lj]
    gen = torch.Generator().manual_seed(0)
    lo, hi = k64.lower, k64.upper
    q = lo + (hi - lo) * torch.rand(samples, len(lo), generator=gen, dtype=torch.float64)
    with torch.no_grad():
        Tr = k64.link_poses(k64.apply_mimic(q))[:, torch.as_tensor(link)]   # (N, S, 4, 4)
    cr = (Tr[..., :3, :3] @ c[None, :, :, None])[..., 0] + Tr[..., :3, 3]
    meet = np.zeros_like(ok)
    for i in range(0, samples, 64):
        meet |= (torch.cdist(cr[i:i + 64], cr[i:i + 64]).numpy() - rr < margin).any(axis=0)
    return np.argwhere(ok & meet)
