"""Grasp energy terms of the DexGraspNet / DFC family: pure torch, batched, differentiable.

Shapes: B grasps, K chosen contacts, P penetration points, S hand spheres, O object points,
J joints. Everything is in the **object frame**, metres; the object's signed distance is
positive outside, negative inside (:class:`pipeline.object_sdf.SDFGrid`). Each term returns
``(B,)``; :func:`total_energy` weights them (the reference's weights: ``E_fc + 100 E_dis +
100 E_pen + 10 E_spen + E_joints``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import torch

from pipeline.contact_candidates import HandGeometry

SDF = Callable[[torch.Tensor], torch.Tensor]


class _PointSDF(torch.autograd.Function):
    """Channel 0 of a (1, 4, X, Y, Z) volume at points inside it (trilinear); the backward
    returns channels 1–3 (the precomputed gradient) instead of differentiating the
    interpolation."""

    @staticmethod
    def forward(ctx, p: torch.Tensor, vol: torch.Tensor, origin: torch.Tensor,
                extent: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        u = (p - origin) / extent * 2 - 1
        grid = u[:, [2, 1, 0]].reshape(1, -1, 1, 1, 3).to(vol.dtype)
        s = torch.nn.functional.grid_sample(vol, grid, mode="bilinear", padding_mode="border",
                                            align_corners=True).reshape(4, -1).to(p.dtype)
        ctx.save_for_backward(s[1:].T)
        return s[0]

    @staticmethod
    def backward(ctx, g: torch.Tensor):  # type: ignore[override]
        grad, = ctx.saved_tensors
        return g[:, None] * grad, None, None, None


class GradientSDF:
    """A signed-distance grid queried like :class:`~pipeline.object_sdf.SDFGrid` (same values:
    trilinear inside the grid, plus the distance to the grid's box outside it; m, object
    frame, + outside), whose gradient is the trilinearly interpolated central-difference
    gradient of the grid, sampled together with the value: one ``grid_sample`` of 4 channels
    and no ``grid_sample`` backward (3–4× cheaper per point on the CPU; the gradient is
    continuous across cells instead of piecewise constant).

    values: (X, Y, Z) [x, y, z] m; origin: (3,) m; spacing: m.
    """

    def __init__(self, values: torch.Tensor, origin: torch.Tensor, spacing: float) -> None:
        gx, gy, gz = torch.gradient(values, spacing=float(spacing))
        self.vol = torch.stack([values, gx, gy, gz])[None].contiguous()   # (1, 4, X, Y, Z)
        self.origin = origin
        self.spacing = float(spacing)
        R = torch.tensor(values.shape, dtype=origin.dtype, device=origin.device)
        self.extent = (R - 1) * self.spacing

    @classmethod
    def from_grid(cls, grid) -> "GradientSDF":
        """From an :class:`~pipeline.object_sdf.SDFGrid`."""
        return cls(grid.values, grid.origin, grid.spacing)

    def __call__(self, points: torch.Tensor) -> torch.Tensor:
        """points: (..., 3) m → (...) signed distance, m."""
        shape = points.shape[:-1]
        p = points.reshape(-1, 3)
        org, ext = self.origin.to(p.dtype), self.extent.to(p.dtype)
        lo = org.expand_as(p)
        clamped = torch.minimum(torch.maximum(p, lo), org + ext)
        outside = (p - clamped).norm(dim=-1)
        inside = _PointSDF.apply(clamped, self.vol, org, ext)
        return (inside + outside).reshape(shape)
TERMS = ("fc", "li", "dis", "pen", "opn", "spen", "joints")


def link_points(link_pose: torch.Tensor, link: torch.Tensor, points: torch.Tensor,
                width: int = 32) -> torch.Tensor:
    """link_pose: (B, L, 4, 4) object frame; link: (P,) token index; points: (P, 3) link frame
    → (B, P, 3) object frame.

    The points are laid out in rows of ``width`` points of one link each (a big link takes
    several rows), so the transform is one batched matmul whose backward needs no scatter over
    B × P 4×4 matrices (5× faster on the CPU than indexing the poses per point).
    """
    B, L = link_pose.shape[:2]
    P = link.numel()
    order = torch.argsort(link, stable=True)
    sl = link[order]
    counts = torch.bincount(sl, minlength=L)
    start = torch.cumsum(counts, 0) - counts
    rank = torch.arange(P, device=link.device) - start[sl]           # position within its link
    rows_per = (counts + width - 1) // width
    row0 = torch.cumsum(rows_per, 0) - rows_per
    row = row0[sl] + rank // width                                   # (P,) sorted order
    n_rows = int(rows_per.sum())
    row_link = torch.repeat_interleave(torch.arange(L, device=link.device), rows_per)
    flat = torch.empty_like(link)
    flat[order] = row * width + rank % width
    pad = points.new_zeros(n_rows * width, 3).index_copy(0, flat, points)
    T = link_pose[:, :, :3].index_select(1, row_link)                # (B, R, 3, 4)
    world = T[..., :3] @ pad.reshape(n_rows, width, 3).transpose(1, 2) + T[..., 3:]
    return world.transpose(2, 3).reshape(B, n_rows * width, 3).index_select(1, flat)


def near_link_penetration(link_pose: torch.Tensor, link: torch.Tensor, points: torch.Tensor,
                          centre: torch.Tensor, bound: torch.Tensor, sdf: SDF,
                          margin: float = 0.005, width: int = 32) -> torch.Tensor:
    """:func:`penetration` of the hand's points, evaluated only on links whose bounding sphere
    reaches the object (``sdf(centre) < bound``); the others contribute exactly 0 because a
    distance field is 1-Lipschitz.

    link_pose: (B, L, 4, 4) object frame; link: (P,); points: (P, 3) link frame; centre: (L, 3)
    link frame; bound: (L,) m → (B,) ``Σ relu(−sdf(p))``, m.
    """
    B, L = link_pose.shape[:2]
    with torch.no_grad():
        c = (link_pose[:, :, :3, :3] @ centre[None, :, :, None])[..., 0] + link_pose[:, :, :3, 3]
        near = sdf(c) < bound + margin                               # (B, L)
    order = torch.argsort(link, stable=True)
    sl = link[order]
    counts = torch.bincount(sl, minlength=L)
    start = torch.cumsum(counts, 0) - counts
    rank = torch.arange(link.numel(), device=link.device) - start[sl]
    rows_per = (counts + width - 1) // width
    row0 = torch.cumsum(rows_per, 0) - rows_per
    n_rows = int(rows_per.sum())
    flat = (row0[sl] + rank // width) * width + rank % width
    pad = points.new_zeros(n_rows * width, 3).index_copy(0, flat, points[order])
    valid = torch.zeros(n_rows * width, dtype=points.dtype, device=points.device)
    valid[flat] = 1.0
    row_link = torch.repeat_interleave(torch.arange(L, device=link.device), rows_per)
    b, r = torch.nonzero(near[:, row_link], as_tuple=True)           # active (grasp, row)
    out = link_pose.new_zeros(B)
    if b.numel() == 0:
        return out + 0.0 * link_pose.sum()                           # keep the graph
    T = link_pose[b, row_link[r], :3]                                # (A, 3, 4)
    w = T[..., :3] @ pad.reshape(n_rows, width, 3)[r].transpose(1, 2) + T[..., 3:]
    d = sdf(w.transpose(1, 2))                                       # (A, width)
    per_row = (torch.relu(-d) * valid.reshape(n_rows, width)[r]).sum(-1)
    return out.index_add(0, b, per_row)


def contact_points(link_pose: torch.Tensor, link: torch.Tensor, points: torch.Tensor
                   ) -> torch.Tensor:
    """Per-grasp points: link_pose (B, L, 4, 4); link (B, K) token index; points (B, K, 3) link
    frame → (B, K, 3) object frame."""
    B, L = link_pose.shape[:2]
    T = torch.gather(link_pose[:, :, :3].reshape(B, L, 12), 1,
                     link[..., None].expand(-1, -1, 12)).reshape(B, -1, 3, 4)
    return (T[..., :3] @ points[..., None])[..., 0] + T[..., 3]


def sdf_normals(sdf: SDF, x: torch.Tensor, h: float) -> torch.Tensor:
    """Outward unit normals of the object at x: (..., 3) m → (..., 3), the central-difference
    gradient of the SDF with step ``h`` m (differentiable in x)."""
    e = torch.eye(3, dtype=x.dtype, device=x.device) * h            # (3, 3)
    probe = torch.cat([x[..., None, :] + e, x[..., None, :] - e], dim=-2)   # (..., 6, 3)
    d = sdf(probe)                                                   # (..., 6)
    g = d[..., :3] - d[..., 3:]
    return g / g.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def force_closure(x: torch.Tensor, n: torch.Tensor, centre: torch.Tensor) -> torch.Tensor:
    """DFC force closure ``‖G vec(n)‖² = ‖Σ nᵢ‖² + ‖Σ (xᵢ − c) × nᵢ‖²`` (unit normals as
    forces, torques about ``centre``).

    x: (B, K, 3) contacts, m; n: (B, K, 3) unit normals; centre: (3,) m → (B,).
    """
    force = n.sum(dim=1)
    torque = torch.cross(x - centre, n, dim=-1).sum(dim=1)
    return (force * force).sum(-1) + (torque * torque).sum(-1)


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
    (B,) ``Σ_pairs relu(rᵢ + rⱼ − ‖cᵢ − cⱼ‖)`` (dense distances, masked: faster than gathering
    the pairs).
    """
    S = centres.shape[1]
    if pairs.numel() == 0:
        return centres.new_zeros(centres.shape[0])
    mask = torch.zeros(S, S, dtype=centres.dtype, device=centres.device)
    mask[pairs[:, 0], pairs[:, 1]] = 1.0
    overlap = torch.relu(radii[:, None] + radii[None, :] - torch.cdist(centres, centres))
    return (overlap * mask).sum(dim=(1, 2))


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


ContactChoice = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def grasp_terms(link_pose: torch.Tensor, q: torch.Tensor,
                contact_index: torch.Tensor | ContactChoice, geom: HandGeometry, sdf: SDF, *,
                centre: torch.Tensor, normal_step: float,
                lower: torch.Tensor, upper: torch.Tensor, obj_points: torch.Tensor | None = None,
                li_eps: float = 0.01, need: frozenset[str] = frozenset(TERMS)
                ) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """Every term for a batch of posed hands.

    Args:
        link_pose: (B, L, 4, 4) token-link poses, object frame (``kin.link_poses``).
        q: (B, J) joints (mimic applied).
        contact_index: (B, K) long indices into the candidates, or a function
            ``(points (B, C, 3), distances (B, C)) -> (B, K)`` that chooses them from the posed
            candidates (given detached; the optimiser's contact moves).
        geom: the hand's point sets. sdf: the object's signed distance, (..., 3) → (...).
        centre: (3,) torque reference (object centroid), m. normal_step: SDF difference step, m.
        lower/upper: (J,) joint limits. obj_points: (O, 3) object surface samples for ``opn``.
        need: the terms to compute (``fc`` and ``dis`` always are).

    Returns:
        (terms name → (B,), the contact indices used (B, K)).
    """
    with torch.no_grad():
        cand = link_points(link_pose.detach(), geom.contact_link, geom.contact_points)
        d_cand = sdf(cand)                                           # (B, C)
    if callable(contact_index):
        contact_index = contact_index(cand, d_cand)
    x = contact_points(link_pose, geom.contact_link[contact_index],
                       geom.contact_points[contact_index])           # (B, K, 3)
    d_c = sdf(x)
    n = sdf_normals(sdf, x, normal_step)
    terms = {"fc": force_closure(x, n, centre), "dis": contact_distance(d_c)}
    if "li" in need:
        terms["li"] = linear_independence(x, centre, li_eps)
    if "pen" in need:
        terms["pen"] = near_link_penetration(link_pose, geom.pen_link, geom.pen_points,
                                             geom.link_centre, geom.link_bound, sdf,
                                             margin=2 * normal_step)
    if "spen" in need or "opn" in need:
        sc = link_points(link_pose, geom.sphere_link, geom.sphere_centres)
        if "spen" in need:
            terms["spen"] = self_penetration(sc, geom.sphere_radii, geom.sphere_pairs)
        if "opn" in need and obj_points is not None:
            terms["opn"] = object_penetration(obj_points, sc, geom.sphere_radii)
    if "joints" in need:
        terms["joints"] = joint_limits(q, lower, upper)
    return terms, contact_index
