"""Batched inverse kinematics for any hand: joint values and root pose from target link poses.

SOMO's post joint optimisation (§3.3): given a pose for every token link, find the hand root pose
``T_root`` (object frame) and the independent joints ``q_dof`` whose forward kinematics match
them, within the URDF joint limits. Solved for B independent problems at once with the
Levenberg–Marquardt method of jaxls / Pyroki (the solver SOMO and T(R,O) use), ported to torch:
no Python loop over problems, CPU or CUDA (the device of the :class:`HandKinematics`).

**Variables** per problem: the root pose, updated on its tangent space — ``R_root ← exp([ω]×)
R_root``, ``t_root ← t_root + v`` (rotation left-multiplied in the object frame, about the root's
origin, so no Euler angles and no gimbal lock) — and the D independent joints; mimic joints
follow through :meth:`HandKinematics.expand` (their Jacobian columns are chained into their
leaders'). Tangent order: ``[v (3) m, ω (3) rad, q_dof (D)]``.

**Residual** per valid token link l (object frame): ``p_l(q) − p̂_l`` (m) and
``w · log(R̂_lᵀ R_l(q))`` (SO(3) logarithm, rad, times ``w = rotation_weight`` m/rad). The cost is
``Σ r²`` (jaxls: no ½). ``w`` converts an angle into an equivalent distance; the default 0.05 m/rad
(1 rad ≈ 5 cm, 2° ≈ 1.7 mm) is about the ratio of the position to the rotation noise of the
acceptance problems (2 mm / 2°, i.e. inverse-variance weighting), and of the alternatives measured
(``bench/ik.py --compare``: 0, 0.02, 0.05, 0.2 m/rad) it lands closest to the noise-free poses
(0.80 mm / 0.82° mean, against 1.11 mm / 3.8° for positions only).

**Jacobian**: analytic, from the pytorch-kinematics frames of one FK pass (every frame of the
tree, root frame), all rotated into the object frame. For joint m with axis ``z_m`` and origin
``o_m`` on the path to link l: revolute ``J_p = z_m × (p_l − o_m)``, ``J_ω = z_m``; prismatic
``J_p = z_m``, ``J_ω = 0``; then ``J_d = Σ_m J_m · ∂q_m/∂q_d`` (mimic chain rule), evaluated only
for the (link, joint) pairs where it can be non-zero. Rotation rows: ``w · Jr⁻¹(e) · R_lᵀ · J_ω``
(``Jr⁻¹`` the inverse right Jacobian of SO(3) at the error ``e``, ``R_l`` the link's rotation).
Root columns: ``[I, −[p_l − t_root]×]`` (position rows), ``[0, w · Jr⁻¹(e) R_lᵀ]`` (rotation
rows). :func:`residual_and_jacobian` exposes both; tested against autograd
(``torch.func.jacrev``).

**Joint limits** are hard: bound-constrained (projected) LM. Before each solve, joints at a limit
whose gradient pushes outwards are fixed for that step (the active set: their step is 0), the
others are solved for, and the new joint vector is projected onto the limits; the step quality ρ
uses the step actually taken. Projection, rather than Pyroki's soft limit penalty, guarantees
``q`` within limits (a penalty leaves violations that must be clipped afterwards, moving the
links away from the optimum); the active set keeps joints pinned at a limit from wasting steps
(a plainly projected step, ``limits="project"``, is not a descent direction in general: same
fits, 5.1 instead of 4.8 steps on average).
Mimic joints' limits restrict their leaders (``lower_m ≤ k·q_leader + b ≤ upper_m``). A revolute
joint whose range spans a full turn and that leads no mimic joint (a continuous joint, stored as
[−π, π]) is wrapped into its range instead of clamped (FK is periodic in it, so no limit binds).

**Stopping** (jaxls defaults, SOMO's settings): at most ``max_iterations`` (64) steps; an accepted
step ends a problem when the relative cost change is below ``cost_tolerance`` (1e-5), or the
projected gradient ``max|Jᵀr|`` over the free variables is below ``gradient_tolerance`` (1e-4, from
step 10 on), or ``‖δ‖ < (‖x‖ + tol)·tol`` with ``parameter_tolerance`` (1e-6; ``x`` = the unit
quaternion, root translation and q_dof, as jaxls flattens an SE(3) variable and a vector).
Damping: ``(JᵀJ + λI) δ = −Jᵀr``, ρ ≥ 1e-3 accepts and halves λ, otherwise λ doubles within
[1e-5, 1e10]. Problems that stop are frozen (no longer computed) while the others go on.

**PF** (SOMO's Pyroki failure) = ``converged`` False: the budget ran out before any tolerance was
met. ``converged`` says the solver stopped, not that the fit is good — an unreachable target can
stop at a poor local minimum (links scattered at random in a 30 cm cube, gen_three_finger: 97 %
stop there, every one with a mean link error above 9 cm, 3 % exhaust the budget); judge fits by
``position_error`` / ``rotation_error``.

**Initialisation**: ``q_dof`` starts at the limits' midpoint (``joint_init="midpoint"``,
Pyroki's default) or at the neutral pose (``"neutral"``: every joint at 0 clipped into its limits,
mimic applied). The root (:func:`initial_root`): from a token link rigidly attached to the root
frame (the root link itself when it is a token link), ``T_root = T̂_l · T_root_l⁻¹``; else a
rigid fit (Kabsch, no scale) of the target link positions to the links' positions at the starting
joint vector. Measured on the noisy prior problems of ``bench/ik.py`` (12 hands, 200 each): from
the neutral pose the mean link error is 5.1 mm (14 mm on the worst hand: fingers flip into the
opposite limit on the first steps), from the midpoint 1.7 mm (0.8 mm from the noise-free poses).
As the root guess of every problem, Kabsch against the neutral pose left gen_three_finger at
6.2 mm mean (local minima), against the starting pose 1.7 mm, like the rigid link on all hands.

**Precision**: the solver runs in ``IKConfig.dtype``, float64 by default, whatever the
kinematics' dtype (a float64 copy of the kinematics is built once per object and cached);
results come back in the kinematics' dtype. float32 reaches the same fits but needs more steps
(4.8 → 5.9 on average, the slowest problem of each hand 20–30 instead of 4–7: its cost is too
coarse for the relative tolerance 1e-5, so near the optimum steps are rejected on rounding) and
was slower on CPU (0.8–1.1 against 0.6–0.7 ms/grasp in ``bench/ik.py --compare``).

Shapes: B problems, L = ``len(spec.token_links)``, J joints (canonical order), D independent
joints, n = 6 + D tangent variables. Units: metres, radians. Frames: targets and ``root_pose`` in
the object frame; joint axes in the hand's root frame.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass

import pytorch_kinematics as pk
import torch

from pipeline.core.errors import InputError
from pipeline.geometry.rotations import axis_angle_to_matrix, matrix_to_axis_angle
from pipeline.hands.kinematics import HandKinematics

LIMIT_MODES = ("active_set", "project")
JOINT_INITS = ("neutral", "midpoint")
_ROTATION_TOL = 1e-3  # max |RᵀR − I| accepted in a target rotation


@dataclass(frozen=True)
class IKConfig:
    """Settings of :func:`solve_ik` (defaults: SOMO's / jaxls', see the module docstring).

    max_iterations: LM steps per problem (accepted or rejected), SOMO's budget 64.
    rotation_weight: m/rad; the rotation residual is ``rotation_weight · angle``. 0 fits positions.
    limits: ``"active_set"`` (projected LM, joints pinned at a limit by the gradient are fixed for
        the step) or ``"project"`` (every joint solved for, then projected).
    joint_init: ``"midpoint"`` of the limits or ``"neutral"`` (0 clipped into the limits).
    lambda_initial, lambda_factor, lambda_min, lambda_max: the damping λ's schedule.
    step_quality_min: accept a step when ρ = actual / predicted cost change ≥ this.
    cost_tolerance: relative cost change; gradient_tolerance: max |Jᵀr| (checked from step
    ``gradient_tolerance_start`` on); parameter_tolerance: relative step size.
    dtype: the solver's precision (float64; float32 stalls more often near the tolerances).
    """

    max_iterations: int = 64
    rotation_weight: float = 0.05
    limits: str = "active_set"
    joint_init: str = "midpoint"
    lambda_initial: float = 5e-4
    lambda_factor: float = 2.0
    lambda_min: float = 1e-5
    lambda_max: float = 1e10
    step_quality_min: float = 1e-3
    cost_tolerance: float = 1e-5
    gradient_tolerance: float = 1e-4
    gradient_tolerance_start: int = 10
    parameter_tolerance: float = 1e-6
    dtype: torch.dtype = torch.float64

    def __post_init__(self) -> None:
        if self.max_iterations < 1:
            raise InputError(f"IKConfig.max_iterations must be >= 1, got {self.max_iterations}",
                             fix="give a positive iteration budget")
        if self.rotation_weight < 0:
            raise InputError(f"IKConfig.rotation_weight must be >= 0, got "
                             f"{self.rotation_weight}", fix="give a weight in m/rad, e.g. 0.05")
        if self.limits not in LIMIT_MODES:
            raise InputError(f"IKConfig.limits must be one of {LIMIT_MODES}, got "
                             f"{self.limits!r}", fix="use 'active_set'")
        if self.joint_init not in JOINT_INITS:
            raise InputError(f"IKConfig.joint_init must be one of {JOINT_INITS}, got "
                             f"{self.joint_init!r}", fix="use 'midpoint'")
        if not 0 < self.lambda_min <= self.lambda_initial <= self.lambda_max:
            raise InputError("IKConfig needs 0 < lambda_min <= lambda_initial <= lambda_max",
                             fix="check the damping settings")
        if self.dtype not in (torch.float32, torch.float64):
            raise InputError(f"IKConfig.dtype must be torch.float32 or torch.float64, got "
                             f"{self.dtype}", fix="use torch.float64")
        if self.lambda_factor <= 1:
            raise InputError(f"IKConfig.lambda_factor must be > 1, got {self.lambda_factor}",
                             fix="use 2.0")


@dataclass
class IKResult:
    """What :func:`solve_ik` found, per problem (on the kinematics' device, floats in its dtype).

    q: (B, J) full joint vectors, canonical order, mimic applied, within limits.
    root_pose: (B, 4, 4) the hand root frame in the object frame.
    converged: (B,) bool, a tolerance was met within the budget (False = SOMO's PF).
    iterations: (B,) int64, LM steps taken (accepted and rejected).
    position_error: (B, L) m, ``‖p_l(q) − p̂_l‖`` per token link; NaN where the mask is False.
    rotation_error: (B, L) rad, angle of ``R̂_lᵀ R_l(q)``; NaN where the mask is False.
    cost: (B,) final ``Σ r²`` (m², rotation terms weighted).
    """

    q: torch.Tensor
    root_pose: torch.Tensor
    converged: torch.Tensor
    iterations: torch.Tensor
    position_error: torch.Tensor
    rotation_error: torch.Tensor
    cost: torch.Tensor


# --------------------------------------------------------------------------- the hand's terms


@dataclass(frozen=True)
class _HandTerms:
    """Per-hand constants of the solve (device and dtype of the kinematics).

    frame_index (L,), joint_frame (J,): pk frame of each token link / joint; axes (J, 3) in the
    joint frame; revolute (J,) bool. The Jacobian's sparsity: the P (link, independent joint)
    pairs where q_dof moves the link, pair_link (P,), pair_dof (P,), each with the K joints that
    carry it there (the joint itself and its mimic followers on the link's path), pair_joint
    (P, K) and pair_weight (P, K) = ∂q_joint/∂q_dof (0 pads). lower/upper (D,) limits of q_dof
    (mimic followers' limits included); wrap (D,) bool, joints wrapped instead of clamped;
    rigid (L,) bool, links fixed to the root frame; start: per ``IKConfig.joint_init`` the
    starting q_dof (D,) and the token-link poses there (L, 4, 4), root frame.
    """

    frame_index: torch.Tensor
    joint_frame: torch.Tensor
    axes: torch.Tensor
    revolute: torch.Tensor
    pair_link: torch.Tensor
    pair_dof: torch.Tensor
    pair_joint: torch.Tensor
    pair_weight: torch.Tensor
    lower: torch.Tensor
    upper: torch.Tensor
    wrap: torch.Tensor
    rigid: torch.Tensor
    start: dict[str, tuple[torch.Tensor, torch.Tensor]]


def _dof_limits(kin: HandKinematics, mimic_jac: torch.Tensor, offset: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """(D,) lower/upper of q_dof such that every joint, mimic followers included, is within its
    limits: ``lower_j ≤ A_jd · q_d + b_j ≤ upper_j`` for the one leader d of each joint j."""
    lo, hi = kin.lower.clone(), kin.upper.clone()                       # (J,)
    lo_d, hi_d = lo[kin.dof_index].clone(), hi[kin.dof_index].clone()  # (D,)
    for j, d in mimic_jac.nonzero().tolist():
        k = float(mimic_jac[j, d])
        a, b = (lo[j] - offset[j]) / k, (hi[j] - offset[j]) / k
        lo_d[d] = torch.maximum(lo_d[d], torch.minimum(a, b))
        hi_d[d] = torch.minimum(hi_d[d], torch.maximum(a, b))
    bad = (lo_d > hi_d).nonzero().flatten().tolist()
    if bad:
        names = [kin.spec.dof_names[d] for d in bad]
        raise InputError(f"hand {kin.spec.name!r}: no value of joint(s) {names} keeps their mimic "
                         "joints within limits", fix="correct the mimic joints' limits in the URDF")
    return lo_d, hi_d


def _jacobian_pairs(chain_rule: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """chain_rule (L, J, D) = ∂q_j/∂q_d where joint j moves link l → pair_link (P,), pair_dof
    (P,), pair_joint (P, K), pair_weight (P, K) (see :class:`_HandTerms`)."""
    pairs = (chain_rule != 0).any(1).nonzero()                                    # (P, 2)
    joints = [chain_rule[link, :, d].nonzero().flatten() for link, d in pairs.tolist()]
    K = max((len(j) for j in joints), default=1)
    pair_joint = torch.zeros(len(joints), K, dtype=torch.long)
    pair_weight = torch.zeros(len(joints), K, dtype=chain_rule.dtype)
    for p, ((link, d), js) in enumerate(zip(pairs.tolist(), joints, strict=True)):
        pair_joint[p, :len(js)] = js
        pair_weight[p, :len(js)] = chain_rule[link, js, d]
    return pairs[:, 0], pairs[:, 1], pair_joint, pair_weight


_TERMS: weakref.WeakKeyDictionary[HandKinematics, _HandTerms] = weakref.WeakKeyDictionary()
_RETYPED: weakref.WeakKeyDictionary[HandKinematics, dict[torch.dtype, HandKinematics]] = \
    weakref.WeakKeyDictionary()


def _solver_kinematics(kin: HandKinematics, dtype: torch.dtype) -> HandKinematics:
    """``kin`` in ``dtype``: itself, or a copy built once per kinematics object and dtype."""
    if kin.dtype == dtype:
        return kin
    copies = _RETYPED.setdefault(kin, {})
    if dtype not in copies:
        copies[dtype] = HandKinematics(kin.spec, kin.device, dtype)
    return copies[dtype]


def _hand_terms(kin: HandKinematics) -> _HandTerms:
    """The constants of :func:`solve_ik` for ``kin``, computed once per kinematics object."""
    if kin not in _TERMS:
        _TERMS[kin] = _build_hand_terms(kin)
    return _TERMS[kin]


def _build_hand_terms(kin: HandKinematics) -> _HandTerms:
    """:func:`_hand_terms` uncached (a few ms: Python loops over links and joints)."""
    chain, dev, dt = kin.chain, kin.device, kin.dtype
    D = kin.dof_index.numel()
    offset = kin.expand(torch.zeros(1, D, dtype=dt, device=dev))[0]             # (J,)
    mimic_jac = (kin.expand(torch.eye(D, dtype=dt, device=dev)) - offset).T    # (J, D)
    joint_frame = torch.empty(kin.spec.n_joints, dtype=torch.long)
    for f, j in enumerate(chain.joint_indices.tolist()):
        if j >= 0:
            joint_frame[j] = f
    revolute_type = pk.frame.Joint.TYPES.index("revolute")
    revolute = chain.joint_type_indices.cpu()[joint_frame] == revolute_type
    frames = kin.frame_index.tolist()
    ancestor = torch.zeros(len(frames), kin.spec.n_joints, dtype=dt)
    for i, f in enumerate(frames):
        path = chain.joint_indices.cpu()[chain.parents_indices[f].cpu()]
        ancestor[i, path[path >= 0]] = 1.0
    lower, upper = _dof_limits(kin, mimic_jac, offset)
    leads = (mimic_jac != 0).sum(0) > 1                                         # (D,)
    full_turn = (upper - lower) >= 2 * math.pi - 1e-6
    wrap = revolute.to(dev)[kin.dof_index] & full_turn & ~leads
    start = {"neutral": torch.clamp(torch.zeros_like(lower), lower, upper),
             "midpoint": 0.5 * (lower + upper)}
    with torch.no_grad():
        start_poses = {k: kin.link_poses(kin.expand(v[None]))[0] for k, v in start.items()}
    pairs = _jacobian_pairs(ancestor[:, :, None] * mimic_jac.cpu()[None])
    pair_link, pair_dof, pair_joint, pair_weight = (t.to(dev) for t in pairs)
    return _HandTerms(
        frame_index=kin.frame_index, joint_frame=joint_frame.to(dev), axes=chain.axes,
        revolute=revolute.to(dev), pair_link=pair_link, pair_dof=pair_dof,
        pair_joint=pair_joint, pair_weight=pair_weight, lower=lower, upper=upper, wrap=wrap,
        rigid=ancestor.sum(1).to(dev) == 0,
        start={k: (start[k], start_poses[k]) for k in JOINT_INITS})


# --------------------------------------------------------------------------- SO(3) helpers


def _skew(v: torch.Tensor) -> torch.Tensor:
    """v: (..., 3) → (..., 3, 3) with ``skew(v) @ x = v × x``."""
    z = torch.zeros_like(v[..., 0])
    x, y, w = v.unbind(-1)
    return torch.stack([z, -w, y, w, z, -x, -y, x, z], dim=-1).reshape(v.shape + (3,))


def _cross(a: torch.Tensor, b: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """a × b along ``dim`` (size 3), broadcasting (faster than torch.linalg.cross here)."""
    a0, a1, a2 = a.unbind(dim)
    b0, b1, b2 = b.unbind(dim)
    return torch.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], dim=dim)


def _right_jacobian_inverse(e: torch.Tensor) -> torch.Tensor:
    """e: (..., 3) rotation vector → (..., 3, 3) ``Jr⁻¹(e)``, with ``log(exp(e) exp(ξ)) ≈ e +
    Jr⁻¹(e) ξ``: ``I + ½[e]× + (1/θ² − (1 + cos θ)/(2θ sin θ)) [e]×²`` (series below θ = 0.1)."""
    th2 = (e * e).sum(-1)
    th = th2.sqrt()
    small = th < 0.1
    ths = torch.where(small, torch.ones_like(th), th)
    sin = torch.sin(ths).clamp_min(1e-12)
    c_big = 1.0 / (ths * ths) - (1.0 + torch.cos(ths)) / (2.0 * ths * sin)
    c_small = 1.0 / 12.0 + th2 / 720.0 + th2 * th2 / 30240.0
    c = torch.where(small, c_small, c_big)
    eye = torch.eye(3, dtype=e.dtype, device=e.device)
    K2 = e[..., :, None] * e[..., None, :] - th2[..., None, None] * eye    # [e]×²
    return eye + 0.5 * _skew(e) + c[..., None, None] * K2


# --------------------------------------------------------------------------- residual, Jacobian


@dataclass
class _Linearisation:
    """The problem linearised at a state: cost (b,), JᵀJ (b, n, n), Jᵀr (b, n)."""

    cost: torch.Tensor
    JtJ: torch.Tensor
    Jtr: torch.Tensor


def _residual_and_jacobian(kin: HandKinematics, h: _HandTerms, R_root: torch.Tensor,
                           t_root: torch.Tensor, q_dof: torch.Tensor, R_hat: torch.Tensor,
                           p_hat: torch.Tensor, valid: torch.Tensor, w: float,
                           out: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Residual and its analytic Jacobian at a state.

    Args:
        R_root: (b, 3, 3), t_root: (b, 3) root pose (object frame); q_dof: (b, D).
        R_hat: (b, L, 3, 3), p_hat: (b, L, 3) targets (object frame); valid: (b, L) float 0/1.
        w: rotation weight, m/rad.
        out: optional workspace (≥ b, n, L, 6), zero when first used, for ``Jt``: only the
            entries that can be non-zero are written, so it is reused without clearing (a fresh
            zeroed Jacobian per call costs more than the rest of the Jacobian).

    Returns:
        r: (b, L, 6) ``[p − p̂ (m), w · log(R̂ᵀR) (m)]`` per link, 0 at invalid links.
        Jt: (b, n, L, 6) the transposed Jacobian, ``Jt[:, i, l, k] = ∂r[:, l, k]/∂x_i`` for the
        tangent ``x = [v, ω, q_dof]`` of the module docstring; 0 at invalid links.
    """
    F = kin.chain.forward_kinematics_tensor(kin.expand(q_dof))        # (frames, b, 4, 4)
    T_l = F.index_select(0, h.frame_index)                             # (L, b, 4, 4) root frame
    T_j = F.index_select(0, h.joint_frame)                             # (J, b, 4, 4)
    # in the object frame, relative to t_root: link poses, joint axes z and origins o
    R = torch.einsum("bij,lbjk->blik", R_root, T_l[..., :3, :3])       # (b, L, 3, 3)
    arm = torch.einsum("bij,lbj->bli", R_root, T_l[..., :3, 3])        # (b, L, 3) p − t_root
    z = torch.einsum("bij,mbjk,mk->bmi", R_root, T_j[..., :3, :3], h.axes)  # (b, J, 3)
    o = torch.einsum("bij,mbj->bmi", R_root, T_j[..., :3, 3])          # (b, J, 3) o − t_root
    e = matrix_to_axis_angle(R_hat.transpose(-1, -2) @ R)              # (b, L, 3)
    # rotation rows w.r.t. an object-frame rotation ω of link l: w · Jr⁻¹(e) Rᵀ
    M = (w * valid)[..., None, None] * (_right_jacobian_inverse(e) @ R.transpose(-1, -2))

    # joint columns, per (link l, independent joint d) pair: Σ over the joints m that carry d
    # onto l's path, weighted by ∂q_m/∂q_d, of revolute J_ω = z_m, J_p = z_m × (p_l − o_m) =
    # z_m × p_l − z_m × o_m, prismatic J_p = z_m (so [z_rev, z_rev × o, z_pri] is summed first)
    rev = h.revolute.to(z.dtype)[:, None]                              # (J, 1)
    zr = z * rev
    X = torch.cat([zr, _cross(zr, o), z * (1 - rev)], dim=-1)          # (b, J, 9)
    G = (X[:, h.pair_joint] * h.pair_weight[..., None]).sum(2)         # (b, P, 9)
    J_ang = G[..., 0:3]
    J_lin = _cross(J_ang, arm[:, h.pair_link]) - G[..., 3:6] + G[..., 6:9]
    J_rot = (M[:, h.pair_link] * J_ang[:, :, None, :]).sum(-1)         # (b, P, 3)

    b, L = arm.shape[:2]
    if out is None:
        out = torch.zeros(b, 6 + h.lower.numel(), L, 6, dtype=R.dtype, device=R.device)
    Jt = out[:b]
    Jt[:, 6 + h.pair_dof, h.pair_link] = torch.cat([J_lin * valid[:, h.pair_link, None], J_rot], -1)
    # root columns [v, ω]: position rows [I, −[p − t_root]×], rotation rows [0, M]
    for i in range(3):
        Jt[:, i, :, i] = valid
    Jt[:, 3:6, :, :3] = (_skew(arm) * -valid[..., None, None]).permute(0, 3, 1, 2)
    Jt[:, 3:6, :, 3:] = M.permute(0, 3, 1, 2)
    r = torch.cat([arm + t_root[:, None] - p_hat, w * e], dim=-1) * valid[..., None]
    return r, Jt


def _linearise(kin: HandKinematics, h: _HandTerms, R_root: torch.Tensor, t_root: torch.Tensor,
               q_dof: torch.Tensor, R_hat: torch.Tensor, p_hat: torch.Tensor,
               valid: torch.Tensor, w: float, out: torch.Tensor) -> _Linearisation:
    """Cost, JᵀJ and Jᵀr at a state (arguments as :func:`_residual_and_jacobian`)."""
    r, Jt = _residual_and_jacobian(kin, h, R_root, t_root, q_dof, R_hat, p_hat, valid, w, out)
    b, n, L = Jt.shape[:3]
    r, Jt = r.reshape(b, 6 * L, 1), Jt.reshape(b, n, 6 * L)
    return _Linearisation((r * r).sum((1, 2)), Jt @ Jt.transpose(1, 2), (Jt @ r)[..., 0])


# --------------------------------------------------------------------------- input checks


def _check_poses(T: torch.Tensor, valid: torch.Tensor, what: str) -> None:
    """T: (..., 4, 4) finite, rotation parts orthonormal with det +1, where ``valid``."""
    T = T[valid]
    if not bool(torch.isfinite(T).all()):
        raise InputError(f"{what} holds NaN or inf values",
                         fix="pass finite poses (links without a target: False in mask)")
    R = T[..., :3, :3].double()
    eye = torch.eye(3, dtype=R.dtype, device=R.device)
    off = (R.transpose(-1, -2) @ R - eye).abs().amax(dim=(-1, -2))
    if bool((off > _ROTATION_TOL).any()) or bool((torch.linalg.det(R) < 0).any()):
        raise InputError(f"{what}: a rotation block is not a rotation matrix "
                         f"(max |RᵀR − I| = {float(off.max()):.3g})",
                         fix="pass homogeneous 4×4 poses with orthonormal rotations "
                             "(pipeline.geometry.rotations.vec_to_pose from [t, axis-angle])")


def _prepare(kin: HandKinematics, target: torch.Tensor, mask: torch.Tensor | None
             ) -> tuple[torch.Tensor, torch.Tensor]:
    """Validate; return target (B, L, 4, 4) in kin's dtype/device, identity at invalid links,
    and mask (B, L) bool."""
    L = len(kin.spec.token_links)
    if not isinstance(target, torch.Tensor) or target.ndim != 4 or target.shape[1:] != (L, 4, 4):
        shape = tuple(target.shape) if isinstance(target, torch.Tensor) else type(target).__name__
        raise InputError(f"IK target for hand {kin.spec.name!r} must be (B, {L}, 4, 4) — one pose "
                         f"per token link — got {shape}",
                         fix=f"pass the poses of {L} token links in spec.token_links order")
    if not target.is_floating_point():
        raise InputError(f"IK target must be a float tensor, got {target.dtype}",
                         fix="convert it with .float() or .double()")
    B = target.shape[0]
    if mask is None:
        mask = torch.ones(B, L, dtype=torch.bool, device=target.device)
    if not isinstance(mask, torch.Tensor) or mask.dtype != torch.bool or mask.shape != (B, L):
        shape = tuple(mask.shape) if isinstance(mask, torch.Tensor) else type(mask).__name__
        raise InputError(f"IK mask must be a (B, L) = ({B}, {L}) bool tensor, got {shape}",
                         fix="pass True for the links with a target, False for padding")
    mask = mask.to(kin.device)
    if B and not bool(mask.any(dim=1).all()):
        raise InputError("IK mask leaves a problem without any valid link",
                         fix="give every problem at least one valid link")
    target = target.to(device=kin.device, dtype=kin.dtype)
    _check_poses(target, mask, "IK target")
    eye = torch.eye(4, dtype=kin.dtype, device=kin.device)
    return torch.where(mask[..., None, None], target, eye), mask


def _checked_root(root: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """A user's root pose (B, 4, 4), validated, in the prepared target's dtype and device."""
    B = target.shape[0]
    if not isinstance(root, torch.Tensor) or root.shape != (B, 4, 4):
        shape = tuple(root.shape) if isinstance(root, torch.Tensor) else type(root).__name__
        raise InputError(f"IK root pose must be (B, 4, 4) = ({B}, 4, 4), got {shape}",
                         fix="pass one root pose per problem")
    if not root.is_floating_point():
        raise InputError(f"IK root pose must be a float tensor, got {root.dtype}",
                         fix="convert it with .float() or .double()")
    root = root.to(device=target.device, dtype=target.dtype)
    _check_poses(root, torch.ones(B, dtype=torch.bool, device=target.device), "IK root pose")
    return root


# --------------------------------------------------------------------------- the residual


def residual_and_jacobian(kin: HandKinematics, target: torch.Tensor, root_pose: torch.Tensor,
                          q_dof: torch.Tensor, *, mask: torch.Tensor | None = None,
                          rotation_weight: float = IKConfig.rotation_weight
                          ) -> tuple[torch.Tensor, torch.Tensor]:
    """The residual :func:`solve_ik` minimises and its analytic Jacobian, at one state per problem.

    Args:
        kin: the hand's kinematics (computed in its dtype, on its device).
        target: (B, L, 4, 4) token-link poses, object frame (m).
        root_pose: (B, 4, 4) root-frame pose, object frame.
        q_dof: (B, D) independent joints (``spec.dof_names`` order); mimic joints follow.
        mask: (B, L) bool, valid links (default: all); invalid links' rows are 0.
        rotation_weight: m/rad.

    Returns:
        r: (B, L, 6) per link ``[p_l − p̂_l (m), w · log(R̂_lᵀ R_l) (m)]``, object frame.
        J: (B, L, 6, 6 + D) ``∂r/∂x`` for the tangent ``x = [v (3), ω (3), δq (D)]`` of the
        update ``R_root ← exp([ω]×) R_root``, ``t_root ← t_root + v``, ``q_dof ← q_dof + δq``.
    """
    target, mask = _prepare(kin, target, mask)
    B = target.shape[0]
    D = kin.dof_index.numel()
    if not isinstance(q_dof, torch.Tensor) or q_dof.shape != (B, D):
        shape = tuple(q_dof.shape) if isinstance(q_dof, torch.Tensor) else type(q_dof).__name__
        raise InputError(f"q_dof must be (B, D) = ({B}, {D}), got {shape}",
                         fix="pass the independent joints in spec.dof_names order")
    root = _checked_root(root_pose, target)
    q_dof = q_dof.to(device=kin.device, dtype=kin.dtype)
    r, Jt = _residual_and_jacobian(kin, _hand_terms(kin), root[:, :3, :3], root[:, :3, 3], q_dof,
                                   target[..., :3, :3], target[..., :3, 3],
                                   mask.to(kin.dtype), rotation_weight)
    return r, Jt.permute(0, 2, 3, 1)


# --------------------------------------------------------------------------- initialisation


def _nearest_rotation(R: torch.Tensor) -> torch.Tensor:
    """(B, 3, 3) → the nearest rotations in the Frobenius norm (the polar factor with det +1)."""
    U, _, Vh = torch.linalg.svd(R)
    d = torch.sign(torch.linalg.det(U @ Vh))
    return U @ torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], -1)) @ Vh


def _kabsch(x: torch.Tensor, y: torch.Tensor, wt: torch.Tensor) -> torch.Tensor:
    """Rigid fit without scale: x, y (B, L, 3), weights wt (B, L) → T (B, 4, 4) minimising
    ``Σ wt ‖R x + t − y‖²``."""
    wn = wt / wt.sum(1, keepdim=True)
    cx, cy = (wn[..., None] * x).sum(1), (wn[..., None] * y).sum(1)        # (B, 3)
    H = (y - cy[:, None]).transpose(1, 2) @ ((x - cx[:, None]) * wn[..., None])  # (B, 3, 3)
    R = _nearest_rotation(H)                               # argmax tr(Rᵀ H), det R = +1
    T = torch.eye(4, dtype=x.dtype, device=x.device).repeat(x.shape[0], 1, 1)
    T[:, :3, :3] = R
    T[:, :3, 3] = cy - (R @ cx[..., None])[..., 0]
    return T


def _initial_root(h: _HandTerms, target: torch.Tensor, mask: torch.Tensor, joint_init: str
                  ) -> torch.Tensor:
    """:func:`initial_root` on prepared inputs."""
    B, L = mask.shape
    poses = h.start[joint_init][1]                                         # (L, 4, 4)
    T = _kabsch(poses[None, :, :3, 3].expand(B, -1, -1), target[..., :3, 3], mask.to(target.dtype))
    usable = mask & h.rigid[None]                                          # (B, L)
    if bool(usable.any()):
        index = torch.arange(L, device=mask.device)
        first = torch.where(usable, index, L).amin(1).clamp_max(L - 1)     # (B,)
        rows = torch.arange(B, device=mask.device)
        T_rigid = target[rows, first] @ torch.linalg.inv(poses[first])
        # pytorch-kinematics builds frame offsets in float32: |RᵀR − I| ≈ 1e-7, removed here
        T_rigid[:, :3, :3] = _nearest_rotation(T_rigid[:, :3, :3])
        T = torch.where(usable.any(1)[:, None, None], T_rigid, T)
    return T


def initial_root(kin: HandKinematics, target: torch.Tensor, mask: torch.Tensor | None = None, *,
                 config: IKConfig = IKConfig()) -> torch.Tensor:
    """Initial guess of the hand root pose from target link poses (what :func:`solve_ik` starts
    from when it is given no ``root_init``).

    Per problem: when a valid token link is rigidly attached to the root frame (no moving joint
    between them — the root link itself when it is a token link), ``T_root = T̂_l · T_root_l⁻¹``
    with the first such link; otherwise the rigid fit (Kabsch, no scale) of the valid links'
    target positions to their positions at the joint vector the solver starts from
    (``config.joint_init``).

    Args:
        kin: the hand's kinematics.
        target: (B, L, 4, 4) token-link poses, object frame (m).
        mask: (B, L) bool, valid links (default: all).
        config: the solver's settings (``joint_init``, ``dtype``).

    Returns:
        (B, 4, 4) root-frame pose in the object frame, kin's device and dtype.
    """
    solver = _solver_kinematics(kin, config.dtype)
    target, mask = _prepare(solver, target, mask)
    return _initial_root(_hand_terms(solver), target, mask, config.joint_init).to(kin.dtype)


# --------------------------------------------------------------------------- the solver


def _project(h: _HandTerms, q: torch.Tensor) -> torch.Tensor:
    """q_dof (b, D) onto the limits: wrapped joints into [lower, lower + 2π), others clamped."""
    wrapped = h.lower + torch.remainder(q - h.lower, 2 * math.pi)
    return torch.where(h.wrap, wrapped, torch.clamp(q, h.lower, h.upper))


def _free(h: _HandTerms, q: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """(b, 6 + D) bool: variables not pinned at a limit by the gradient g = Jᵀr (descent is −g)."""
    at_lo = (q <= h.lower) & (g[:, 6:] > 0)
    at_hi = (q >= h.upper) & (g[:, 6:] < 0)
    pinned = (at_lo | at_hi) & ~h.wrap
    root = torch.ones(pinned.shape[0], 6, dtype=torch.bool, device=pinned.device)
    return torch.cat([root, ~pinned], dim=1)


def _damped_step(lin: _Linearisation, lam: torch.Tensor, free: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """δ (b, n) solving ``(JᵀJ + λI) δ = −Jᵀr`` over the free variables (0 for the others), and
    ok (b,) where the Cholesky factorisation succeeded."""
    f = free.to(lin.JtJ.dtype)
    M = lin.JtJ * (f[:, :, None] * f[:, None, :])
    M.diagonal(dim1=1, dim2=2).add_(lam[:, None] + (1 - f))            # fixed: δ_i = 0
    L, info = torch.linalg.cholesky_ex(M)
    delta = -torch.cholesky_solve((lin.Jtr * f)[..., None], L)[..., 0]
    ok = (info == 0) & torch.isfinite(delta).all(1)
    return torch.where(ok[:, None], delta, torch.zeros_like(delta)), ok


def _pose(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """(B, 3, 3), (B, 3) → (B, 4, 4)."""
    T = torch.eye(4, dtype=R.dtype, device=R.device).repeat(R.shape[0], 1, 1)
    T[:, :3, :3], T[:, :3, 3] = R, t
    return T


@dataclass
class _State:
    """Every problem's accepted state: root R (B, 3, 3), t (B, 3); q_dof (B, D); its
    linearisation; damping λ (B,); steps taken (B,); converged (B,) bool."""

    R: torch.Tensor
    t: torch.Tensor
    q: torch.Tensor
    lin: _Linearisation
    lam: torch.Tensor
    iterations: torch.Tensor
    converged: torch.Tensor


@dataclass
class _Targets:
    """Targets R_hat (B, L, 3, 3), p_hat (B, L, 3), valid (B, L) 0/1, and the Jacobian
    workspace (B, n, L, 6) of :func:`_residual_and_jacobian`."""

    R_hat: torch.Tensor
    p_hat: torch.Tensor
    valid: torch.Tensor
    work: torch.Tensor


def _lm_step(kin: HandKinematics, h: _HandTerms, cfg: IKConfig, s: _State, tg: _Targets,
             a: torch.Tensor, step: int) -> None:
    """One LM step of the problems ``a`` (indices of the active ones), updating ``s`` there."""
    la = _Linearisation(s.lin.cost[a], s.lin.JtJ[a], s.lin.Jtr[a])
    R, t, q, lam = s.R[a], s.t[a], s.q[a], s.lam[a]
    free = (_free(h, q, la.Jtr) if cfg.limits == "active_set"
            else torch.ones_like(la.Jtr, dtype=torch.bool))
    delta, ok = _damped_step(la, lam, free)
    q_new = _project(h, q + delta[:, 6:])
    taken = torch.cat([delta[:, :6], torch.where(h.wrap, delta[:, 6:], q_new - q)], dim=1)
    R_new = axis_angle_to_matrix(taken[:, 3:6]) @ R
    t_new = t + taken[:, :3]
    new = _linearise(kin, h, R_new, t_new, q_new, tg.R_hat[a], tg.p_hat[a], tg.valid[a],
                     cfg.rotation_weight, tg.work)

    # step quality ρ = actual / predicted change, the prediction ‖J δ + r‖² − ‖r‖²
    quad = (taken[:, None] @ la.JtJ @ taken[..., None])[:, 0, 0]
    predicted = 2 * (la.Jtr * taken).sum(1) + quad
    change = new.cost - la.cost
    accept = ok & (change / predicted >= cfg.step_quality_min)

    # jaxls' termination, on accepted steps (or no change at all)
    x_norm = torch.sqrt(1.0 + (t * t).sum(1) + (q * q).sum(1))
    tol = cfg.parameter_tolerance
    done = ((change.abs() < cfg.cost_tolerance * la.cost)
            | (taken.norm(dim=1) < (x_norm + tol) * tol))
    if step >= cfg.gradient_tolerance_start:
        done |= (la.Jtr * free).abs().amax(1) < cfg.gradient_tolerance
    done &= ok & (accept | (change == 0))      # a failed factorisation took no step: not done

    keep = accept[:, None]
    s.R[a] = torch.where(keep[..., None], R_new, R)
    s.t[a] = torch.where(keep, t_new, t)
    s.q[a] = torch.where(keep, q_new, q)
    s.lin.cost[a] = torch.where(accept, new.cost, la.cost)
    s.lin.JtJ[a] = torch.where(keep[..., None], new.JtJ, la.JtJ)
    s.lin.Jtr[a] = torch.where(keep, new.Jtr, la.Jtr)
    s.lam[a] = torch.where(accept, lam / cfg.lambda_factor,
                           (lam * cfg.lambda_factor).clamp(cfg.lambda_min, cfg.lambda_max))
    s.iterations[a] += 1
    s.converged[a] = done


def solve_ik(kin: HandKinematics, target: torch.Tensor, *, mask: torch.Tensor | None = None,
             config: IKConfig = IKConfig(), root_init: torch.Tensor | None = None) -> IKResult:
    """Root pose and joint values whose token-link poses best match ``target``.

    Batched Levenberg–Marquardt (module docstring): analytic Jacobians, joint limits by
    projection, jaxls stopping, problems frozen once stopped; deterministic.

    Args:
        kin: the hand's kinematics; the solve runs on its device, in ``config.dtype``.
        target: (B, L, 4, 4) token-link poses (``kin.spec.token_links`` order), object frame, m;
            any float dtype. Entries at invalid links are ignored (may be anything).
        mask: (B, L) bool, links with a target (default: all). Each problem needs one.
        config: :class:`IKConfig`.
        root_init: (B, 4, 4) initial root pose (object frame); default :func:`initial_root`.

    Returns:
        :class:`IKResult`.

    Raises:
        InputError: a target or mask of the wrong shape or type, NaN/inf or a non-rotation at a
            valid link, a problem without valid links, a bad ``root_init``.
    """
    out_dtype, kin = kin.dtype, _solver_kinematics(kin, config.dtype)
    target, mask = _prepare(kin, target, mask)
    h = _hand_terms(kin)
    root = (_initial_root(h, target, mask, config.joint_init) if root_init is None
            else _checked_root(root_init, target))
    B, L = mask.shape
    dt, dev = kin.dtype, kin.device
    q0 = h.start[config.joint_init][0].expand(B, -1).clone()
    tg = _Targets(target[..., :3, :3], target[..., :3, 3], mask.to(dt),
                  torch.zeros(B, 6 + q0.shape[1], L, 6, dtype=dt, device=dev))
    R0, t0 = root[:, :3, :3].clone(), root[:, :3, 3].clone()
    s = _State(R0, t0, q0,
               _linearise(kin, h, R0, t0, q0, tg.R_hat, tg.p_hat, tg.valid,
                          config.rotation_weight, tg.work),
               lam=torch.full((B,), config.lambda_initial, dtype=dt, device=dev),
               iterations=torch.zeros(B, dtype=torch.long, device=dev),
               converged=torch.zeros(B, dtype=torch.bool, device=dev))
    for step in range(config.max_iterations):
        active = (~s.converged).nonzero().flatten()
        if active.numel() == 0:
            break
        _lm_step(kin, h, config, s, tg, active, step)
    return _result(kin, s, target, mask, out_dtype)


def _result(kin: HandKinematics, s: _State, target: torch.Tensor, mask: torch.Tensor,
            dtype: torch.dtype) -> IKResult:
    """The final state as an :class:`IKResult` in ``dtype`` (errors measured in the solver's
    precision, with FK of the returned q; the clamp only removes rounding of mimic joints)."""
    q = torch.clamp(kin.expand(s.q), kin.lower, kin.upper)
    root = _pose(s.R, s.t)
    with torch.no_grad():
        T = kin.link_poses(q, root, mimic=False)
    pos = (T[..., :3, 3] - target[..., :3, 3]).norm(dim=-1)
    rot = matrix_to_axis_angle(target[..., :3, :3].transpose(-1, -2) @ T[..., :3, :3]).norm(dim=-1)
    nan = torch.tensor(float("nan"), dtype=pos.dtype, device=pos.device)
    return IKResult(q=q.to(dtype), root_pose=root.to(dtype), converged=s.converged,
                    iterations=s.iterations, position_error=torch.where(mask, pos, nan).to(dtype),
                    rotation_error=torch.where(mask, rot, nan).to(dtype),
                    cost=s.lin.cost.to(dtype))
