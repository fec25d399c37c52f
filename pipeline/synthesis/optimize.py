"""Grasp synthesis for any hand: initialise around an object, optimise the DexGraspNet/DFC
energy (:mod:`pipeline.synthesis.energy`) in batches, or perturb existing grasps and re-optimise
("from seeds", MultiDex-style growth). Every number is a field of :class:`SynthesisConfig`.

State per grasp: root translation ``t`` (3, m, object frame), root rotation as rot6d (6, column
convention, :mod:`pipeline.geometry.rotations`) and the D independent joints (mimic joints follow via
``kin.expand``), plus K contact indices into the hand's automatic candidates
(:mod:`pipeline.synthesis.contact_candidates`): one per finger (``contact_mode = finger``: every finger
is pulled onto the object, which the squeeze of the stability test needs) or ``n_contacts``
anywhere (``any``, DexGraspNet's choice).

**Initialisation** (DexGraspNet ``initialize_convex_hull`` without per-hand constants): a point
``p`` area-uniform on the object's convex hull with outward normal ``n``; the hand's palm
normal (derived per hand) is turned onto ``−n``, tilted by ``U(−init_tilt, init_tilt)`` towards
a random azimuth and rolled uniformly about it; the palm centroid is put on the tilted axis
through ``p`` at the fingertips' depth in front of the palm plus ``U(init_distance_low,
init_distance_high)`` m, so the fingertips start just off the hull. Joints: ``q_open + α
(q_closed − q_open)``, ``α ~ U(init_alpha_low, init_alpha_high)`` per grasp, plus Gaussian noise
``init_joint_sigma · range``, clipped to the limits. Contacts: uniform within each slot.
With ``starts_per_grasp = k`` each grasp asked for is the best (lowest total energy) of ``k``
optimised starts: the final energy predicts the stability test (measured on the default data:
the lowest-energy quarter of each pair's grasps is stable 1.1–2.1× as often as all of them), and
an optimiser batch of ``k·n`` costs far less than ``k`` batches of ``n``.

**Optimiser** (DexGraspNet's annealing, shortened to a few hundred steps): each step computes FK
once and the energy with its gradient, then

1. *contact move* (no extra FK): each contact index is redrawn with probability
   ``resample_prob`` among its slot's candidates, weighted ``exp(−|sdf| / contact_tau)`` (the
   ones near the surface), and the new set is kept by a Metropolis test on the contact part of
   the energy (fc, dis, align, li) at temperature ``T``;
2. *gradient step*: Adam per grasp and coordinate (``optimizer = adam``, the default: each grasp
   moves at its own pace) or DexGraspNet's RMS step normalised by the batch (``rms``); start
   steps ``step_translation`` m, ``step_rotation``, ``step_joints`` × each joint's range;
   joints are clipped to their limits, the rotation re-orthonormalised.

``T`` and the steps decay geometrically from ``temp_start`` to ``temp_end`` and from the start
steps to ``step_end`` × them over the run. Each grasp's lowest-energy state is returned, with
every term at the start and at the result. Randomness comes from one ``torch.Generator`` seeded
per call and drawn on the CPU, so a seed gives the same grasps on any device up to float
rounding. Batches of a few hundred run fastest with torch on one thread per process.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields, replace

import numpy as np
import torch
from scipy.spatial import ConvexHull

from pipeline.core.errors import InputError
from pipeline.geometry.rotations import (
    axis_angle_to_matrix,
    matrix_to_rot6d,
    rot6d_to_matrix,
)
from pipeline.geometry.sampling import farthest_point_indices
from pipeline.hands.kinematics import HandKinematics
from pipeline.objects.sdf import SDFGrid
from pipeline.synthesis.contact_candidates import HandGeometry, hand_geometry
from pipeline.synthesis.energy import (
    TERMS,
    alignment,
    coarse_sdf,
    contact_points,
    force_closure,
    grasp_terms,
    linear_independence,
    link_points,
    sdf_normals,
    total_energy,
)

Progress = Callable[[int], None]


@dataclass(frozen=True)
class SynthesisConfig:
    """Every weight, schedule and sampling parameter of synthesis (units in the comments)."""

    batch_size: int = 256          # grasps optimised together (memory bound)
    n_steps: int = 200             # optimiser steps per batch
    contact_mode: str = "finger"   # finger: one contact per finger | any: n_contacts anywhere
    n_contacts: int = 4            # K contacts per grasp in mode any (DexGraspNet: 4)
    # energy weights (DexGraspNet: fc 1, dis 100, pen 100, spen 10, joints 1)
    w_fc: float = 1.0
    w_li: float = 0.0              # DFC linear-independence term (off in DexGraspNet)
    w_align: float = 1.0           # hand normal opposite the object normal at the contacts
    w_dis: float = 100.0
    w_pen: float = 1000.0          # DexGraspNet 100 (Allegro: 18 % of grasps ≥ 2 mm deep; 6 %)
    w_opn: float = 0.0             # object surface points inside the hand's spheres
    w_spen: float = 10.0
    w_joints: float = 1.0
    li_eps: float = 0.01           # eigenvalue floor of G Gᵀ (m², DFC)
    fc_force_min: float = 1.0      # smallest contact force / mean in fc; 1: DFC unit forces
    # optimiser schedule
    step_translation: float = 0.005   # m per step at the start
    step_rotation: float = 0.02       # rot6d units (≈ rad) per step at the start
    step_joints: float = 0.02         # fraction of each joint's range per step at the start
    step_end: float = 0.2             # last step size / first (geometric decay)
    ema_mu: float = 0.98              # weight of the current batch's squared gradient (rms)
    optimizer: str = "adam"           # adam (per grasp) | rms (DexGraspNet, batch-normalised)
    adam_beta1: float = 0.9
    adam_beta2: float = 0.9           # short memory: a penetration spike must not stall steps
    temp_start: float = 18.0          # Metropolis temperature (DexGraspNet's T₀)
    temp_end: float = 1e-3
    resample_prob: float = 0.5        # per contact and step (DexGraspNet: 0.5)
    contact_tau: float = 0.01         # m, proposal weight exp(−|sdf| / tau)
    # initialisation
    init_distance_low: float = 0.0    # m, fingertips in front of the hull point
    init_distance_high: float = 0.02
    init_tilt: float = math.pi / 6    # rad, max tilt of the approach axis
    init_alpha_low: float = 0.1       # open → closed blend of the joints
    init_alpha_high: float = 0.4
    init_joint_sigma: float = 0.1     # joint noise, fraction of the range
    starts_per_grasp: int = 1         # from scratch: optimise n x this many starts, keep the n of
                                      # lowest total energy (1: every start is a grasp)
    # contact candidates and hand point sets (pipeline.synthesis.contact_candidates.hand_geometry)
    contacts_min: int = 4
    contacts_max: int = 12
    contacts_palm: int = 6
    contact_cos: float = 0.4
    pen_min: int = 32
    pen_max: int = 128
    spheres_per_link: int = 8
    n_object_points: int = 256        # object samples for ``opn``
    # from seeds (perturb, then re-optimise on a shorter, cooler schedule)
    seed_steps: int = 150
    seed_translation_sigma: float = 0.005  # m
    seed_rotation_sigma: float = 0.1       # rad, about the palm centroid
    seed_joint_sigma: float = 0.05         # fraction of the range
    seed_temp_start: float = 0.1
    seed_step_scale: float = 0.5           # start steps relative to from-scratch

    def weights(self) -> dict[str, float]:
        """Term name → weight (the keys of :data:`pipeline.synthesis.energy.TERMS`)."""
        return {"fc": self.w_fc, "li": self.w_li, "align": self.w_align, "dis": self.w_dis,
                "pen": self.w_pen, "opn": self.w_opn, "spen": self.w_spen,
                "joints": self.w_joints}

    def check(self) -> None:
        """Raise :class:`InputError` for values that cannot work."""
        if self.contact_mode not in ("finger", "any"):
            raise InputError(f"synthesis config contact_mode = {self.contact_mode!r} is unknown",
                             fix="use finger or any")
        if self.optimizer not in ("rms", "adam"):
            raise InputError(f"synthesis config optimizer = {self.optimizer!r} is unknown",
                             fix="use rms or adam")
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, str):
                continue
            if v < 0 or (f.name in ("batch_size", "n_contacts", "n_steps", "starts_per_grasp")
                         and v < 1):
                raise InputError(f"synthesis config {f.name} = {v} is out of range",
                                 fix="use a positive value (counts ≥ 1)")
        if self.init_alpha_low > self.init_alpha_high or \
                self.init_distance_low > self.init_distance_high:
            raise InputError("synthesis config: a *_low above its *_high", fix="swap them")

    def geometry(self, kin: HandKinematics, arrays: Mapping[str, np.ndarray],
                 device: str | torch.device) -> HandGeometry:
        """The hand's point sets with this config's counts."""
        return hand_geometry(kin, arrays, contacts_min=self.contacts_min,
                             contacts_max=self.contacts_max, contacts_palm=self.contacts_palm,
                             contact_cos=self.contact_cos, pen_min=self.pen_min,
                             pen_max=self.pen_max, spheres_per_link=self.spheres_per_link,
                             device=device)


@dataclass(frozen=True)
class ObjectTarget:
    """The object as synthesis sees it (object frame, m)."""

    sdf: SDFGrid                  # signed distance, + outside
    normal_step: float            # m, SDF central-difference step (the grid spacing)
    centre: torch.Tensor          # (3,) surface centroid, torque reference
    hull_triangles: torch.Tensor  # (F, 3, 3) convex hull
    hull_normals: torch.Tensor    # (F, 3) outward unit normals
    hull_areas: torch.Tensor      # (F,) m²
    surface: torch.Tensor         # (O, 3) farthest-point surface samples


def object_target(surface: np.ndarray, sdf: SDFGrid, *, hull_points: np.ndarray | None = None,
                  n_points: int = 256, device: str | torch.device = "cpu") -> ObjectTarget:
    """surface: (N, 6) object-frame samples + outward normals (``StoredObject.arrays
    ["surface"]``); sdf: the object's grid; hull_points: (V, 3) points whose convex hull is
    the object's (default: the surface samples)."""
    surface = np.asarray(surface, dtype=np.float64)
    if surface.ndim != 2 or surface.shape[1] < 3 or len(surface) < 4:
        raise InputError(f"object surface must be (N ≥ 4, 6), got {surface.shape}",
                         fix="pass StoredObject.arrays['surface']")
    hp = surface[:, :3] if hull_points is None or len(hull_points) < 4 else \
        np.asarray(hull_points, dtype=np.float64)
    hull = ConvexHull(hp)
    tri = hull.points[hull.simplices]                                # (F, 3, 3)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    sub = surface[:: max(1, len(surface) // 4096), :3]
    sdf = SDFGrid(sdf.values.to(device), sdf.origin.to(device), sdf.spacing)

    def t(x: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(x, dtype=torch.float32, device=device)

    return ObjectTarget(sdf, float(sdf.spacing), t(surface[:, :3].mean(0)), t(tri),
                        t(hull.equations[:, :3]), t(area), t(sub[farthest_point_indices(sub, n_points)]))


def stored_object_target(obj, n_points: int = 256, device: str | torch.device = "cpu"
                         ) -> ObjectTarget:
    """:func:`object_target` for a :class:`~pipeline.objects.store.StoredObject`."""
    return object_target(obj.arrays["surface"], obj.sdf(device),
                         hull_points=obj.arrays.get("hull_vertices"), n_points=n_points,
                         device=device)


@dataclass(frozen=True)
class SynthesisResult:
    """N grasps. root_pose: (N, 4, 4) float64, hand root frame in the object frame; q: (N, J)
    float32, canonical order, mimic applied; energy / init_energy: term → (N,) float32 (plus
    ``total``) at the result and at the start of optimisation; contact_index: (N, K) int64 into
    the hand's candidates; seed_index: (N,) int64, the source grasp (from seeds) or -1."""

    root_pose: np.ndarray
    q: np.ndarray
    energy: dict[str, np.ndarray]
    init_energy: dict[str, np.ndarray]
    contact_index: np.ndarray
    seed_index: np.ndarray

    def __len__(self) -> int:
        return len(self.q)


# ---- state -----------------------------------------------------------------------------------


def _root_pose(x: torch.Tensor) -> torch.Tensor:
    """x: (B, 9 + D) → (B, 4, 4)."""
    T = torch.zeros(x.shape[0], 4, 4, dtype=x.dtype, device=x.device)
    T[:, :3, :3] = rot6d_to_matrix(x[:, 3:9])
    T[:, :3, 3] = x[:, :3]
    T[:, 3, 3] = 1.0
    return T


def _state(root_pose: torch.Tensor, q_dof: torch.Tensor) -> torch.Tensor:
    return torch.cat([root_pose[:, :3, 3], matrix_to_rot6d(root_pose[:, :3, :3]), q_dof], dim=1)


def _rotation_to(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Smallest rotations taking unit vectors a (..., 3) to b (..., 3) → (..., 3, 3)."""
    v = torch.cross(a, b, dim=-1)
    c = (a * b).sum(-1)
    # antiparallel: rotate by π about any axis perpendicular to a
    perp = torch.cross(a, torch.tensor([1.0, 0.0, 0.0], dtype=a.dtype, device=a.device)
                       .expand_as(a), dim=-1)
    alt = torch.cross(a, torch.tensor([0.0, 1.0, 0.0], dtype=a.dtype, device=a.device)
                      .expand_as(a), dim=-1)
    perp = torch.where(perp.norm(dim=-1, keepdim=True) < 1e-3, alt, perp)
    perp = perp / perp.norm(dim=-1, keepdim=True)
    z = torch.zeros_like(c)
    K = torch.stack([z, -v[..., 2], v[..., 1], v[..., 2], z, -v[..., 0], -v[..., 1], v[..., 0], z],
                    dim=-1).reshape(*v.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=a.dtype, device=a.device).expand(K.shape)
    R = eye + K + K @ K / (1.0 + c).clamp_min(1e-9)[..., None, None]
    flip = 2.0 * perp[..., :, None] * perp[..., None, :] - eye
    return torch.where((c < -1.0 + 1e-6)[..., None, None], flip, R)


def _uniform(gen: torch.Generator, shape: tuple[int, ...], lo: float, hi: float,
             device: torch.device) -> torch.Tensor:
    return (lo + (hi - lo) * torch.rand(shape, generator=gen, dtype=torch.float32)).to(device)


def _normal(gen: torch.Generator, shape: tuple[int, ...], device: torch.device) -> torch.Tensor:
    return torch.randn(shape, generator=gen, dtype=torch.float32).to(device)


def initial_state(kin: HandKinematics, geom: HandGeometry, target: ObjectTarget, n: int,
                  config: SynthesisConfig, gen: torch.Generator) -> torch.Tensor:
    """(n, 9 + D) initial states ``[t (3) m, rot6d (6), q_dof (D)]`` around the object (object
    frame); see the module docstring."""
    dev = kin.device
    cfg = config
    lo, hi = kin.lower, kin.upper
    alpha = _uniform(gen, (n, 1), cfg.init_alpha_low, cfg.init_alpha_high, dev)
    q = geom.q_open + alpha * (geom.q_closed - geom.q_open)
    q = q + _normal(gen, (n, kin.spec.n_joints), dev) * cfg.init_joint_sigma * (hi - lo)
    q = kin.apply_mimic(torch.minimum(torch.maximum(q, lo), hi))
    q_dof = q[:, kin.dof_index]
    # hull point and normal
    face = torch.multinomial(target.hull_areas.cpu(), n, replacement=True, generator=gen).to(dev)
    w = torch.rand((n, 2), generator=gen).to(dev)
    flip = w.sum(-1, keepdim=True) > 1
    w = torch.where(flip, 1 - w, w)
    tri = target.hull_triangles[face]
    p = tri[:, 0] + w[:, :1] * (tri[:, 1] - tri[:, 0]) + w[:, 1:] * (tri[:, 2] - tri[:, 0])
    nrm = target.hull_normals[face]
    # rotation: palm normal → ẑ, roll about ẑ, tilt, ẑ → −n
    zhat = torch.tensor([0.0, 0.0, 1.0], device=dev)
    R_align = _rotation_to(geom.palm_normal[None], zhat[None])[0]
    roll = _uniform(gen, (n,), 0.0, 2 * math.pi, dev)
    azim = _uniform(gen, (n,), 0.0, 2 * math.pi, dev)
    tilt = _uniform(gen, (n,), -cfg.init_tilt, cfg.init_tilt, dev)
    tilt_axis = torch.stack([torch.cos(azim), torch.sin(azim), torch.zeros_like(azim)], -1)
    R_local = axis_angle_to_matrix(tilt_axis * tilt[:, None]) @ \
        axis_angle_to_matrix(zhat * roll[:, None])
    R = _rotation_to(zhat.expand(n, 3), -nrm) @ R_local @ R_align
    axis = (R @ geom.palm_normal)                                    # (n, 3) into the object
    # palm centroid on the axis, the fingertips' depth in front of it plus a gap off the hull
    with torch.no_grad():
        T = kin.link_poses(q)                                        # root frame
    tips = torch.as_tensor(geom.fingertips, device=dev)
    tip_c = T[:, tips, :3, 3].mean(1)                                # link origins (B, 3)
    depth = ((tip_c - geom.palm_centroid) @ geom.palm_normal).clamp_min(0.0)
    gap = _uniform(gen, (n,), cfg.init_distance_low, cfg.init_distance_high, dev)
    palm_w = p - axis * (depth + gap)[:, None]
    t = palm_w - (R @ geom.palm_centroid)
    root = torch.zeros(n, 4, 4, device=dev)
    root[:, :3, :3], root[:, :3, 3], root[:, 3, 3] = R, t, 1.0
    return _state(root, q_dof)


# ---- optimiser -------------------------------------------------------------------------------


_CONTACT_TERMS = ("fc", "dis", "align", "li")


def _contact_energy(link_pose: torch.Tensor, geom: HandGeometry, c: torch.Tensor,
                    target: ObjectTarget, cfg: SynthesisConfig) -> torch.Tensor:
    """The contact part of E (fc, dis, align, li) for contacts c (B, K) at poses link_pose
    (B, L, 4, 4) → (B,)."""
    x, n_hand = contact_points(link_pose, geom.contact_link[c], geom.contact_points[c],
                               geom.contact_normals[c])
    n = sdf_normals(target.sdf, x, target.normal_step)
    e = cfg.w_fc * force_closure(x, n, target.centre, cfg.fc_force_min) \
        + cfg.w_dis * target.sdf(x).abs().sum(-1)
    if cfg.w_align:
        e = e + cfg.w_align * alignment(n_hand, n)
    if cfg.w_li:
        e = e + cfg.w_li * linear_independence(x, target.centre, cfg.li_eps)
    return e


def contact_slots(geom: HandGeometry, config: SynthesisConfig) -> torch.Tensor:
    """(K, C) bool: the candidates each contact slot may use — one slot per finger
    (``contact_mode = finger``) or ``n_contacts`` slots over every candidate (``any``)."""
    C = geom.contact_link.numel()
    if config.contact_mode == "finger" and geom.n_fingers > 0:
        f = geom.contact_finger
        return torch.arange(geom.n_fingers, device=f.device)[:, None] == f[None, :]
    return torch.ones(config.n_contacts, C, dtype=torch.bool, device=geom.contact_link.device)


def _sample_slots(logits: torch.Tensor, allowed: torch.Tensor, gen: torch.Generator
                  ) -> torch.Tensor:
    """logits (B, C), allowed (K, C) → (B, K): one candidate per slot, drawn with probability
    ∝ exp(logit) among the slot's allowed candidates (Gumbel-max; noise from ``gen``)."""
    B, C = logits.shape
    K = allowed.shape[0]
    u = torch.rand((B, K, C), generator=gen).to(logits.device).clamp_(1e-12, 1.0)
    score = logits[:, None, :] - torch.log(-torch.log(u))
    score = score.masked_fill(~allowed.to(logits.device)[None], -torch.inf)
    return score.argmax(dim=-1)


def _need(cfg: SynthesisConfig) -> frozenset[str]:
    return frozenset(k for k, w in cfg.weights().items() if w)


def _evaluate(kin: HandKinematics, geom: HandGeometry, target: ObjectTarget, x: torch.Tensor,
              contacts: torch.Tensor, cfg: SynthesisConfig, need: frozenset[str]
              ) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor]:
    """(terms, total energy (B,), link poses (B, L, 4, 4)) at states x with contacts (B, K)."""
    q = kin.expand(x[:, 9:])
    poses = kin.link_poses(q, _root_pose(x))
    terms = grasp_terms(poses, q, contacts, geom, target.sdf, centre=target.centre,
                        normal_step=target.normal_step, lower=kin.lower, upper=kin.upper,
                        obj_points=target.surface, li_eps=cfg.li_eps,
                        fc_force_min=cfg.fc_force_min, need=need)
    return terms, total_energy(terms, cfg.weights()), poses


def contact_move(link_pose: torch.Tensor, contacts: torch.Tensor, e_contacts: torch.Tensor,
                 geom: HandGeometry, target: ObjectTarget, allowed: torch.Tensor,
                 temperature: float, config: SynthesisConfig, gen: torch.Generator
                 ) -> torch.Tensor:
    """One Metropolis move of the contact indices at fixed poses (no FK).

    Each contact is redrawn with probability ``resample_prob`` among its slot's candidates,
    weighted ``exp(−|sdf| / contact_tau)`` (coarse distances); the new set is kept with
    probability ``min(1, exp((E − E') / T))`` on the contact part of the energy.

    link_pose: (B, L, 4, 4) object frame; contacts: (B, K); e_contacts: (B,) their contact
    energy; allowed: (K, C) → (B, K) contacts.
    """
    cfg = config
    B, K = contacts.shape
    dev = contacts.device
    d = coarse_sdf(target.sdf, link_points(link_pose, geom.contact_link, geom.contact_points))
    prop = _sample_slots(-d.abs() / max(cfg.contact_tau, 1e-9), allowed, gen)
    swap = torch.rand((B, K), generator=gen).to(dev) < cfg.resample_prob
    new = torch.where(swap, prop, contacts)
    e_new = _contact_energy(link_pose, geom, new, target, cfg)
    u = torch.rand(B, generator=gen).to(dev)
    accept = u < torch.exp((e_contacts - e_new) / temperature)
    return torch.where(accept[:, None], new, contacts)


def optimise(kin: HandKinematics, geom: HandGeometry, target: ObjectTarget, x0: torch.Tensor,
             config: SynthesisConfig, gen: torch.Generator, *, contacts: torch.Tensor | None = None,
             n_steps: int | None = None, temp_start: float | None = None,
             step_scale: float = 1.0) -> tuple[torch.Tensor, torch.Tensor,
                                               dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """Anneal states x0: (B, 9 + D) (object frame) on the energy.

    contacts: (B, K) initial indices (None: uniform per slot); n_steps / temp_start override
    the config (from seeds); step_scale multiplies the start steps.

    Returns (x (B, 9 + D), contacts (B, K), terms at the start, terms at the result), the result
    being each grasp's lowest-energy state.
    """
    cfg = config
    dev = kin.device
    B = x0.shape[0]
    allowed = contact_slots(geom, cfg)                               # (K, C)
    steps = cfg.n_steps if n_steps is None else n_steps
    t0 = cfg.temp_start if temp_start is None else temp_start
    need = _need(cfg) | {"fc", "dis"}
    w = cfg.weights()
    rng = (kin.upper - kin.lower)[kin.dof_index]
    step0 = torch.cat([torch.full((3,), cfg.step_translation, device=dev),
                       torch.full((6,), cfg.step_rotation, device=dev),
                       cfg.step_joints * rng]) * step_scale
    lo, hi = kin.lower[kin.dof_index], kin.upper[kin.dof_index]
    c = contacts if contacts is not None else \
        _sample_slots(torch.zeros(B, allowed.shape[1], device=dev), allowed, gen)
    x = x0.detach().clone()
    with torch.no_grad():
        init_terms = _report(kin, geom, target, x, c, cfg)
    ema = torch.zeros(x.shape[1], device=dev)
    m1 = torch.zeros_like(x)
    m2 = torch.zeros_like(x)
    best_e = torch.full((B,), math.inf, device=dev)
    best_x, best_c = x.clone(), c.clone()
    for k in range(steps + 1):
        last = k == steps                 # evaluate the final state, no move
        frac = k / max(steps - 1, 1)
        x.requires_grad_(not last)
        with torch.set_grad_enabled(not last):
            terms, e, poses = _evaluate(kin, geom, target, x, c, cfg, need)
        if not last:
            g, = torch.autograd.grad(e.sum(), x)
        with torch.no_grad():
            e = e.detach()
            better = e < best_e
            best_e = torch.where(better, e, best_e)
            best_x = torch.where(better[:, None], x.detach(), best_x)
            best_c = torch.where(better[:, None], c, best_c)
            if last:
                break
            e_c = sum(w[n] * terms[n].detach() for n in _CONTACT_TERMS if w[n] and n in terms)
            c = contact_move(poses.detach(), c, e_c, geom, target, allowed,
                             t0 * (cfg.temp_end / t0) ** frac, cfg, gen)
            s = step0 * cfg.step_end ** frac
            if cfg.optimizer == "adam":
                b1, b2 = cfg.adam_beta1, cfg.adam_beta2
                m1 = b1 * m1 + (1 - b1) * g
                m2 = b2 * m2 + (1 - b2) * g * g
                upd = (m1 / (1 - b1 ** (k + 1))) / ((m2 / (1 - b2 ** (k + 1))).sqrt() + 1e-12)
            else:
                ema = cfg.ema_mu * (g * g).mean(0) + (1 - cfg.ema_mu) * ema
                upd = g / (ema.sqrt() + 1e-6)
            x = x.detach() - s * upd
            x[:, 9:] = torch.minimum(torch.maximum(x[:, 9:], lo), hi)
            x[:, 3:9] = matrix_to_rot6d(rot6d_to_matrix(x[:, 3:9]))
    with torch.no_grad():
        best_terms = _report(kin, geom, target, best_x, best_c, cfg)
    return best_x, best_c, init_terms, best_terms


def _report(kin: HandKinematics, geom: HandGeometry, target: ObjectTarget, x: torch.Tensor,
            contacts: torch.Tensor, cfg: SynthesisConfig) -> dict[str, torch.Tensor]:
    """Every term (weighted or not) and ``total`` at states x with contacts (B, K)."""
    terms, e, _ = _evaluate(kin, geom, target, x, contacts, cfg, frozenset(TERMS))
    return {**terms, "total": e}


# ---- entry points ----------------------------------------------------------------------------


def _prepare(kin: HandKinematics, hand, obj, config: SynthesisConfig,
             device: str | torch.device | None
             ) -> tuple[HandKinematics, HandGeometry, ObjectTarget]:
    config.check()
    dev = torch.device(device) if device is not None else kin.device
    if kin.device != dev or kin.dtype != torch.float32:
        kin = HandKinematics(kin.spec, device=dev, dtype=torch.float32)
    arrays = hand.arrays if hasattr(hand, "arrays") else hand
    geom = config.geometry(kin, arrays, dev)
    if isinstance(obj, ObjectTarget):
        target = obj
    elif hasattr(obj, "sdf") and hasattr(obj, "arrays"):
        target = stored_object_target(obj, config.n_object_points, dev)
    else:
        raise InputError(f"object must be a StoredObject or ObjectTarget, got {type(obj).__name__}",
                         fix="read it with pipeline.objects.store.read_object")
    return kin, geom, target


def _result(kin: HandKinematics, parts: list[tuple[torch.Tensor, torch.Tensor, dict, dict]],
            seed_index: np.ndarray) -> SynthesisResult:
    x = torch.cat([p[0] for p in parts])
    with torch.no_grad():
        q = kin.expand(x[:, 9:])
        root = _root_pose(x.double())
    names = parts[0][3].keys()

    def cat(i: int) -> dict[str, np.ndarray]:
        return {n: torch.cat([p[i][n] for p in parts]).float().cpu().numpy() for n in names}

    return SynthesisResult(root.cpu().numpy(), q.float().cpu().numpy(), cat(3), cat(2),
                           torch.cat([p[1] for p in parts]).cpu().numpy().astype(np.int64),
                           seed_index)


def synthesize(kin: HandKinematics, hand, obj, n: int, config: SynthesisConfig = SynthesisConfig(),
               seed: int = 0, device: str | torch.device | None = None,
               progress: Progress | None = None) -> SynthesisResult:
    """Synthesise n grasps of one hand on one object from scratch.

    Args:
        kin: the hand's kinematics (rebuilt in float32 on ``device`` if needed).
        hand: a :class:`~pipeline.hands.store.StoredHand` or its ``arrays`` mapping.
        obj: a :class:`~pipeline.objects.store.StoredObject` or an :class:`ObjectTarget`.
        n: number of grasps; ``n · config.starts_per_grasp`` starts are optimised,
            ``config.batch_size`` at a time, and the ``n`` of lowest total energy kept.
        seed: seeds the one generator all randomness comes from.
        device: "cpu", "cuda" or None (kin's device).
        progress: called with the number of grasps done after each batch.

    Returns:
        :class:`SynthesisResult` with n grasps (object frame).
    """
    if n < 1:
        raise InputError(f"n = {n}: need at least one grasp", fix="ask for n ≥ 1")
    kin, geom, target = _prepare(kin, hand, obj, config, device)
    gen = torch.Generator().manual_seed(int(seed))
    starts = int(config.starts_per_grasp)
    total = n * starts
    parts = []
    for start in range(0, total, config.batch_size):
        b = min(config.batch_size, total - start)
        x0 = initial_state(kin, geom, target, b, config, gen)
        parts.append(optimise(kin, geom, target, x0, config, gen))
        if progress is not None:
            progress((start + b) // starts)
    result = _result(kin, parts, np.full(total, -1, dtype=np.int64))
    return lowest_energy(result, n) if starts > 1 else result


def lowest_energy(result: SynthesisResult, n: int) -> SynthesisResult:
    """The ``n`` grasps of ``result`` with the lowest total energy (NaN last, ties by index), in
    their original order: DexGraspNet-style ranking of many optimised starts."""
    order = np.argsort(result.energy["total"], kind="stable")[:n]
    keep = np.sort(order)
    return SynthesisResult(result.root_pose[keep], result.q[keep],
                           {k: v[keep] for k, v in result.energy.items()},
                           {k: v[keep] for k, v in result.init_energy.items()},
                           result.contact_index[keep], result.seed_index[keep])


def nearest_contacts(kin: HandKinematics, geom: HandGeometry, target: ObjectTarget,
                     x: torch.Tensor, config: SynthesisConfig) -> torch.Tensor:
    """(B, K) per contact slot the candidate nearest to the surface (smallest |sdf|) at
    states x (B, 9 + D): where a seed grasp already touches."""
    allowed = contact_slots(geom, config)
    with torch.no_grad():
        poses = kin.link_poses(kin.expand(x[:, 9:]), _root_pose(x))
        d = target.sdf(link_points(poses, geom.contact_link, geom.contact_points)).abs()
        return d[:, None, :].masked_fill(~allowed[None], torch.inf).argmin(-1)


def perturb_seeds(kin: HandKinematics, geom: HandGeometry, root_pose: torch.Tensor,
                  q: torch.Tensor, config: SynthesisConfig, gen: torch.Generator
                  ) -> torch.Tensor:
    """States (B, 9 + D) from grasps root_pose (B, 4, 4) object frame, q (B, J): rotation noise
    (axis uniform, angle ~ N(0, seed_rotation_sigma)) about the palm centroid, translation
    noise N(0, seed_translation_sigma²) m, joint noise N(0, (seed_joint_sigma · range)²),
    clipped."""
    cfg = config
    dev = kin.device
    B = root_pose.shape[0]
    axis = _normal(gen, (B, 3), dev)
    axis = axis / axis.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    dR = axis_angle_to_matrix(axis * (_normal(gen, (B,), dev) * cfg.seed_rotation_sigma)[:, None])
    R, t = root_pose[:, :3, :3], root_pose[:, :3, 3]
    c = (R @ geom.palm_centroid) + t
    R2 = dR @ R
    t2 = c + (dR @ (t - c)[..., None])[..., 0] + _normal(gen, (B, 3), dev) * \
        cfg.seed_translation_sigma
    rng = kin.upper - kin.lower
    q2 = q + _normal(gen, tuple(q.shape), dev) * cfg.seed_joint_sigma * rng
    q2 = torch.minimum(torch.maximum(q2, kin.lower), kin.upper)
    root = torch.zeros(B, 4, 4, device=dev)
    root[:, :3, :3], root[:, :3, 3], root[:, 3, 3] = R2, t2, 1.0
    return _state(root, q2[:, kin.dof_index])


def augment_from_seeds(kin: HandKinematics, hand, obj, root_pose: np.ndarray, q: np.ndarray,
                       m: int, config: SynthesisConfig = SynthesisConfig(), seed: int = 0,
                       device: str | torch.device | None = None,
                       progress: Progress | None = None) -> SynthesisResult:
    """MultiDex-style growth: m perturbed copies of each seed grasp, re-optimised.

    Args:
        root_pose: (N, 4, 4) hand root frame in the object frame; q: (N, J) canonical order
            (mimic joints are recomputed from their leaders).
        m: copies per seed; the result holds N·m grasps, seed-major (``seed_index``).
        Others as :func:`synthesize`; ``config.seed_*`` set the noise and the shorter schedule.
    """
    root_pose = np.asarray(root_pose, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    N = len(q)
    if root_pose.shape != (N, 4, 4) or q.ndim != 2 or q.shape[1] != kin.spec.n_joints:
        raise InputError(f"seeds must be root_pose (N, 4, 4) and q (N, {kin.spec.n_joints}), "
                         f"got {root_pose.shape} and {q.shape}",
                         fix="pass the seed grasps of this hand in its canonical joint order")
    if N == 0 or m < 1:
        raise InputError(f"need at least one seed and m ≥ 1 (got {N} seeds, m = {m})",
                         fix="pass seed grasps and a positive number of copies")
    kin, geom, target = _prepare(kin, hand, obj, config, device)
    gen = torch.Generator().manual_seed(int(seed))
    idx = np.repeat(np.arange(N), m)
    dev = kin.device
    parts = []
    for start in range(0, len(idx), config.batch_size):
        sel = idx[start:start + config.batch_size]
        rp = torch.as_tensor(root_pose[sel], dtype=torch.float32, device=dev)
        qq = kin.apply_mimic(torch.as_tensor(q[sel], dtype=torch.float32, device=dev))
        x0 = perturb_seeds(kin, geom, rp, qq, config, gen)
        parts.append(optimise(kin, geom, target, x0, config, gen,
                              contacts=nearest_contacts(kin, geom, target, x0, config),
                              n_steps=config.seed_steps,
                              temp_start=config.seed_temp_start,
                              step_scale=config.seed_step_scale))
        if progress is not None:
            progress(start + len(sel))
    return _result(kin, parts, idx.astype(np.int64))


def refine(kin: HandKinematics, hand, obj, root_pose: np.ndarray, q: np.ndarray, steps: int,
           config: SynthesisConfig = SynthesisConfig(), seed: int = 0,
           device: str | torch.device | None = None) -> SynthesisResult:
    """A short optimisation of given grasps under the synthesis energy, started from each as it
    is: no perturbation, each contact slot at the candidate that already touches
    (:func:`nearest_contacts`), ``steps`` steps of the cool from-seeds schedule
    (``seed_temp_start``, ``seed_step_scale``). Used after a model's IK (``sample.refine``).

    Args:
        root_pose: (N, 4, 4) hand root frame, object frame, m; q: (N, J) canonical order.
        steps: optimiser steps; 0 returns the input grasps unchanged, bit for bit (energies
            evaluated at them).

    Returns:
        :class:`SynthesisResult` of N grasps (``seed_index`` = the input row), each the lowest-
        energy state met — never above its start's energy; joint values within the limits.
    """
    root_in, q_in = np.asarray(root_pose), np.asarray(q)
    root_pose = np.asarray(root_pose, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    N = len(q)
    if root_pose.shape != (N, 4, 4) or q.ndim != 2 or q.shape[1] != kin.spec.n_joints or \
            N == 0:
        raise InputError(f"grasps must be root_pose (N, 4, 4) and q (N, {kin.spec.n_joints}) "
                         f"with N >= 1, got {root_pose.shape} and {q.shape}",
                         fix="pass grasps of this hand in its canonical joint order")
    if steps < 0:
        raise InputError(f"refine steps must be >= 0, got {steps}", fix="pass 0 (off) or more")
    kin, geom, target = _prepare(kin, hand, obj, config, device)
    gen = torch.Generator().manual_seed(int(seed))
    dev = kin.device
    parts = []
    for start in range(0, N, config.batch_size):
        sl = slice(start, start + config.batch_size)
        rp = torch.as_tensor(root_pose[sl], dtype=torch.float32, device=dev)
        qq = kin.apply_mimic(torch.as_tensor(q[sl], dtype=torch.float32, device=dev))
        x0 = _state(rp, qq[:, kin.dof_index])
        parts.append(optimise(kin, geom, target, x0, config, gen,
                              contacts=nearest_contacts(kin, geom, target, x0, config),
                              n_steps=steps, temp_start=config.seed_temp_start,
                              step_scale=config.seed_step_scale))
    res = _result(kin, parts, np.arange(N, dtype=np.int64))
    if steps == 0:                      # the energies of the inputs, the inputs themselves
        res = replace(res, root_pose=root_in.copy(), q=q_in.copy())
    return res
