"""Grasp energy terms of the DexGraspNet / DFC family: pure torch, batched, differentiable.

Shapes: B grasps, K chosen contacts, P penetration points, S hand spheres, O object points,
J joints. Everything is in the **object frame**, metres; the object's signed distance is
positive outside, negative inside (:class:`pipeline.objects.sdf.SDFGrid`). Each term returns
``(B,)`` and :func:`total_energy` weights them (the reference's weights: ``E_fc + 100 E_dis +
100 E_pen + 10 E_spen + E_joints``):

- ``fc``: force closure ``‖G vec(n)‖²`` over the contacts (DFC), torques about the centroid;
- ``li``: DFC's linear-independence term on ``G Gᵀ``;
- ``align``: the hand's outward normal opposite the object's at each contact (DFC's E_align);
- ``dis``: ``Σ |sdf|`` at the contacts;
- ``pen``: ``Σ relu(−sdf)`` over the hand's penetration points (hand into object);
- ``opn``: object surface samples inside the hand's spheres (object into hand);
- ``spen``: overlap of spheres on non-adjacent links (self-penetration);
- ``joints``: joint-limit hinge.

:func:`grasp_terms` computes them all from FK link poses; the optimiser's cheap paths
(row-culled penetration, coarse look-ups for contact proposals) give the same values.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import torch

from pipeline.synthesis.contact_candidates import HandGeometry

SDF = Callable[[torch.Tensor], torch.Tensor]


TERMS = ("fc", "li", "align", "dis", "pen", "opn", "spen", "joints")


def coarse_sdf(sdf: SDF, points: torch.Tensor) -> torch.Tensor:
    """A cheap lower-accuracy query: for an :class:`~pipeline.objects.sdf.SDFGrid`, the value
    at the nearest grid point plus the distance to the grid's box (the field is about
    1-Lipschitz, so the error is below one grid spacing: ≤ √3/2 spacing plus the grid's own
    non-Lipschitz slack); any other callable is evaluated exactly. points: (..., 3) → (...)."""
    values = getattr(sdf, "values", None)
    if values is None:
        return sdf(points)
    R = torch.tensor(values.shape, device=points.device)
    rel = (points - sdf.origin) / sdf.spacing
    idx = torch.minimum(torch.maximum(torch.round(rel).long(), torch.zeros_like(R)), R - 1)
    outside = (rel - rel.clamp(min=0).minimum((R - 1).to(rel.dtype))).norm(dim=-1)
    flat = (idx[..., 0] * R[1] + idx[..., 1]) * R[2] + idx[..., 2]
    return values.reshape(-1)[flat] + outside * sdf.spacing


def _rows(link: torch.Tensor, L: int, width: int) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Lay points out in rows of ``width`` points of one link each (a big link takes several
    rows). link: (P,) → (slot (P,) of each point in the flattened rows, row_link (R,), R)."""
    order = torch.argsort(link, stable=True)
    sl = link[order]
    counts = torch.bincount(sl, minlength=L)
    start = torch.cumsum(counts, 0) - counts
    rank = torch.arange(link.numel(), device=link.device) - start[sl]   # position in its link
    rows_per = (counts + width - 1) // width
    row0 = torch.cumsum(rows_per, 0) - rows_per
    slot = torch.empty_like(link)
    slot[order] = (row0[sl] + rank // width) * width + rank % width
    row_link = torch.repeat_interleave(torch.arange(L, device=link.device), rows_per)
    return slot, row_link, int(rows_per.sum())


def transform_rows(pose: torch.Tensor, rows: torch.Tensor, translate: bool = True
                   ) -> torch.Tensor:
    """pose: (B, R, 3, 4) one link pose per row; rows: (R, W, 3) link frame → (B, R, W, 3).

    One ``bmm`` per row over the whole batch (R products of (3B × 3)·(3 × W)): 3–4× faster on
    the CPU than R·B tiny 3×3 products, forward and backward."""
    B, R = pose.shape[:2]
    rot = pose[..., :3].permute(1, 0, 2, 3).reshape(R, B * 3, 3)
    w = torch.bmm(rot, rows.transpose(1, 2)).reshape(R, B, 3, -1).permute(1, 0, 3, 2)
    return w + pose[:, :, None, :, 3] if translate else w


def link_points(link_pose: torch.Tensor, link: torch.Tensor, points: torch.Tensor,
                width: int = 16, translate: bool = True) -> torch.Tensor:
    """link_pose: (B, L, 4, 4) object frame; link: (P,) token index; points: (P, 3) link frame
    → (B, P, 3) object frame (``translate=False``: rotated only, for normals)."""
    B, L = link_pose.shape[:2]
    slot, row_link, R = _rows(link, L, width)
    pad = points.new_zeros(R * width, 3).index_copy(0, slot, points).reshape(R, width, 3)
    world = transform_rows(link_pose[:, :, :3].index_select(1, row_link), pad, translate)
    return world.reshape(B, R * width, 3).index_select(1, slot)


def row_penetration(link_pose: torch.Tensor, geom: HandGeometry, sdf: SDF,
                    margin: float = 0.005) -> torch.Tensor:
    """:func:`penetration` of the hand's penetration points, evaluated only on rows
    (``geom.pen_rows``: near neighbours on one link) whose bounding sphere reaches the object
    (``coarse_sdf(centre) < bound + margin``); the others contribute 0 because a distance field
    is 1-Lipschitz (``margin`` m must cover :func:`coarse_sdf`'s error, below one grid spacing;
    :func:`grasp_terms` uses two).

    link_pose: (B, L, 4, 4) object frame → (B,) ``Σ relu(−sdf(p))``, m.
    """
    B = link_pose.shape[0]
    T = link_pose[:, :, :3].index_select(1, geom.pen_row_link)      # (B, R, 3, 4)
    with torch.no_grad():
        c = (T[..., :3] @ geom.pen_row_centre[None, :, :, None])[..., 0] + T[..., 3]
        near = coarse_sdf(sdf, c) < geom.pen_row_bound + margin      # (B, R)
    b, r = torch.nonzero(near, as_tuple=True)                        # active (grasp, row)
    out = link_pose.new_zeros(B)
    if b.numel() == 0:
        return out + 0.0 * link_pose.sum()                           # keep the graph
    A = T[b, r]                                                      # (A, 3, 4)
    w = A[:, :, :3] @ geom.pen_rows[r].transpose(1, 2) + A[:, :, 3:]  # (A, 3, W)
    d = sdf(w.transpose(1, 2))                                       # (A, W)
    return out.index_add(0, b, (torch.relu(-d) * geom.pen_row_valid[r]).sum(-1))


def contact_points(link_pose: torch.Tensor, link: torch.Tensor, points: torch.Tensor,
                   normals: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-grasp points: link_pose (B, L, 4, 4); link (B, K) token index; points, normals
    (B, K, 3) link frame → (points (B, K, 3), normals (B, K, 3)), object frame."""
    B, L = link_pose.shape[:2]
    T = torch.gather(link_pose[:, :, :3].reshape(B, L, 12), 1,
                     link[..., None].expand(-1, -1, 12)).reshape(B, -1, 3, 4)
    R = T[..., :3]
    return (R @ points[..., None])[..., 0] + T[..., 3], (R @ normals[..., None])[..., 0]


def sdf_normals(sdf: SDF, x: torch.Tensor, h: float) -> torch.Tensor:
    """Outward unit normals of the object at x: (..., 3) m → (..., 3), the central-difference
    gradient of the SDF with step ``h`` m (differentiable in x)."""
    e = torch.eye(3, dtype=x.dtype, device=x.device) * h            # (3, 3)
    probe = torch.cat([x[..., None, :] + e, x[..., None, :] - e], dim=-2)   # (..., 6, 3)
    d = sdf(probe)                                                   # (..., 6)
    g = d[..., :3] - d[..., 3:]
    return g / g.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def _simplex_projection(v: torch.Tensor, total: float) -> torch.Tensor:
    """Euclidean projection of rows of v (B, K) onto ``{μ ≥ 0, Σ μ = total}`` (sort-based)."""
    u, _ = torch.sort(v, dim=-1, descending=True)
    css = u.cumsum(-1) - total
    k = torch.arange(1, v.shape[-1] + 1, device=v.device, dtype=v.dtype)
    rho = ((u - css / k) > 0).to(v.dtype).cumsum(-1).argmax(-1, keepdim=True)
    theta = css.gather(-1, rho) / (rho + 1).to(v.dtype)
    return (v - theta).clamp_min(0.0)


def contact_forces(w: torch.Tensor, force_min: float, iters: int = 10) -> torch.Tensor:
    """Force magnitudes that best balance contact wrenches: ``argmin_λ ‖Σ λᵢ wᵢ‖²`` subject to
    ``mean λ = 1`` and ``λᵢ ≥ force_min``, by ``iters`` accelerated projected-gradient (FISTA)
    steps from equal forces (10 steps: within 2 % of the optimum's residual for K ≤ 5).

    w: (B, K, 6) → λ (B, K), no gradient (by the envelope theorem the gradient of the minimum
    is that of ``‖Σ λ*ᵢ wᵢ‖²`` with λ* held fixed).
    """
    with torch.no_grad():
        B, K, _ = w.shape
        M = w @ w.transpose(1, 2)                                    # (B, K, K)
        step = 0.5 / torch.diagonal(M, dim1=1, dim2=2).sum(-1, keepdim=True).clamp_min(1e-12)
        total = K * (1.0 - force_min)                                # Σ (λ − force_min)
        offset = M.sum(-1) * force_min                               # M · (force_min 1)
        mu = torch.full((B, K), total / K, dtype=w.dtype, device=w.device)
        y, t = mu, 1.0
        for _ in range(iters):
            grad = 2.0 * ((M @ y[..., None])[..., 0] + offset)
            nxt = _simplex_projection(y - step * grad, total)
            t_next = 0.5 * (1.0 + (1.0 + 4.0 * t * t) ** 0.5)
            y = nxt + ((t - 1.0) / t_next) * (nxt - mu)
            mu, t = nxt, t_next
        return mu + force_min


def force_closure(x: torch.Tensor, n: torch.Tensor, centre: torch.Tensor,
                  force_min: float = 1.0) -> torch.Tensor:
    """DFC force closure ``‖G vec(λ n)‖² = ‖Σ λᵢ nᵢ‖² + ‖Σ λᵢ (xᵢ − c) × nᵢ‖²`` (torques about
    ``centre``). ``force_min = 1``: unit forces, DFC's energy exactly; below 1 the contact
    forces λ (mean 1, each ≥ force_min) are chosen to balance best (:func:`contact_forces`), so
    that e.g. a thumb may push as hard as three fingers opposite it.

    x: (B, K, 3) contacts, m; n: (B, K, 3) unit normals; centre: (3,) m → (B,).
    """
    torque = torch.cross(x - centre, n, dim=-1)
    if force_min < 1.0:
        lam = contact_forces(torch.cat([n, torque], dim=-1), force_min)[..., None]
        n, torque = lam * n, lam * torque
    force = n.sum(dim=1)
    torque = torque.sum(dim=1)
    return (force * force).sum(-1) + (torque * torque).sum(-1)


def alignment(n_hand: torch.Tensor, n_obj: torch.Tensor) -> torch.Tensor:
    """Hand surface facing the object at the contacts: ``Σ (1 + n_hand,i · n_obj,i)``, 0 when
    each contact's outward hand normal is opposite the object's outward normal (the finger
    presses squarely), up to 2 per contact. n_hand, n_obj: (B, K, 3) unit → (B,)."""
    return (1.0 + (n_hand * n_obj).sum(-1)).sum(-1)


def linear_independence(x: torch.Tensor, centre: torch.Tensor, eps: float = 0.01
                        ) -> torch.Tensor:
    """DFC's rank term ``Σ relu(eps − eig(G Gᵀ))²`` with ``G = [I … I; [x₁]× … [x_K]×]``.

    x: (B, K, 3) m; centre: (3,) m → (B,).
    """
    r = x - centre
    B, K, _ = r.shape
    z = torch.zeros_like(r[..., 0])
    skew = torch.stack([z, -r[..., 2], r[..., 1], r[..., 2], z, -r[..., 0],
                        -r[..., 1], r[..., 0], z], dim=-1).reshape(B, K, 3, 3)
    eye = torch.eye(3, dtype=x.dtype, device=x.device).expand(B, K, 3, 3)
    G = torch.cat([eye, skew], dim=-2)                               # (B, K, 6, 3)
    GG = (G @ G.transpose(-1, -2)).sum(dim=1)                        # (B, 6, 6)
    lam = torch.linalg.eigvalsh(GG)
    return torch.relu(eps - lam).square().sum(-1)


def contact_distance(d: torch.Tensor) -> torch.Tensor:
    """d: (B, K) signed distances of the chosen contacts, m → (B,) ``Σ |dᵢ|``."""
    return d.abs().sum(-1)


def penetration(d: torch.Tensor) -> torch.Tensor:
    """d: (B, P) signed distances of hand surface points, m → (B,) ``Σ relu(−d)`` (depth of the
    hand inside the object)."""
    return torch.relu(-d).sum(-1)


def object_penetration(obj_points: torch.Tensor, centres: torch.Tensor, radii: torch.Tensor
                       ) -> torch.Tensor:
    """Object surface points inside the hand's spheres.

    obj_points: (O, 3) object frame, m; centres: (B, S, 3); radii: (S,) m →
    (B,) ``Σ_o max_s relu(r_s − ‖o − c_s‖)``.
    """
    dist = torch.cdist(obj_points[None].expand(centres.shape[0], -1, -1), centres)  # (B, O, S)
    return torch.relu(radii - dist).amax(dim=-1).sum(-1)


def self_penetration(centres: torch.Tensor, radii: torch.Tensor, pairs: torch.Tensor
                     ) -> torch.Tensor:
    """Overlap of hand spheres on non-adjacent links.

    centres: (B, S, 3) m; radii: (S,) m; pairs: (M, 2) sphere indices →
    (B,) ``Σ_pairs relu(rᵢ + rⱼ − ‖cᵢ − cⱼ‖)``.
    """
    if pairs.numel() == 0:
        return centres.new_zeros(centres.shape[0])
    a, b = pairs[:, 0], pairs[:, 1]
    gap = (centres.index_select(1, a) - centres.index_select(1, b)).norm(dim=-1) \
        - (radii[a] + radii[b])
    return torch.relu(-gap).sum(-1)


def joint_limits(q: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor) -> torch.Tensor:
    """q: (B, J); lower/upper: (J,) rad or m → (B,) ``Σ relu(q − upper) + relu(lower − q)``."""
    return (torch.relu(q - upper) + torch.relu(lower - q)).sum(-1)


def total_energy(terms: Mapping[str, torch.Tensor], weights: Mapping[str, float]
                 ) -> torch.Tensor:
    """Weighted sum ``Σ w_name · term_name`` over the terms present → (B,). Zero weights
    contribute nothing."""
    out = None
    for name, w in weights.items():
        if w != 0.0 and name in terms:
            out = w * terms[name] if out is None else out + w * terms[name]
    if out is None:
        raise ValueError("no weighted term present")
    return out


def grasp_terms(link_pose: torch.Tensor, q: torch.Tensor, contact_index: torch.Tensor,
                geom: HandGeometry, sdf: SDF, *,
                centre: torch.Tensor, normal_step: float,
                lower: torch.Tensor, upper: torch.Tensor, obj_points: torch.Tensor | None = None,
                li_eps: float = 0.01, fc_force_min: float = 1.0,
                need: frozenset[str] = frozenset(TERMS)
                ) -> dict[str, torch.Tensor]:
    """Every term for a batch of posed hands.

    Args:
        link_pose: (B, L, 4, 4) token-link poses, object frame (``kin.link_poses``).
        q: (B, J) joints (mimic applied).
        contact_index: (B, K) long indices into the candidates.
        geom: the hand's point sets. sdf: the object's signed distance, (..., 3) → (...).
        centre: (3,) torque reference (object centroid), m. normal_step: SDF difference step, m.
        lower/upper: (J,) joint limits. obj_points: (O, 3) object surface samples for ``opn``.
        fc_force_min: see :func:`force_closure` (1: DFC's unit forces).
        need: the terms to compute (``fc`` and ``dis`` always are).

    Returns:
        terms name → (B,).
    """
    x, n_hand = contact_points(link_pose, geom.contact_link[contact_index],
                               geom.contact_points[contact_index],
                               geom.contact_normals[contact_index])  # (B, K, 3) each
    d_c = sdf(x)
    n = sdf_normals(sdf, x, normal_step)
    terms = {"fc": force_closure(x, n, centre, fc_force_min), "dis": contact_distance(d_c)}
    if "align" in need:
        terms["align"] = alignment(n_hand, n)
    if "li" in need:
        terms["li"] = linear_independence(x, centre, li_eps)
    if "pen" in need:
        terms["pen"] = row_penetration(link_pose, geom, sdf, margin=2 * normal_step)
    if "spen" in need or "opn" in need:
        sc = link_points(link_pose, geom.sphere_link, geom.sphere_centres)
        if "spen" in need:
            terms["spen"] = self_penetration(sc, geom.sphere_radii, geom.sphere_pairs)
        if "opn" in need and obj_points is not None:
            terms["opn"] = object_penetration(obj_points, sc, geom.sphere_radii)
    if "joints" in need:
        terms["joints"] = joint_limits(q, lower, upper)
    return terms
