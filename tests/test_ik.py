"""Tests for pipeline.hands.ik: batched Levenberg–Marquardt IK on the real hands of
``../shared/assets/hands`` and the generated hands of ``data/hands``. Seeded, known answers, no
timing assertions."""

from __future__ import annotations

import dataclasses
import math
from functools import cache

import pytest
import torch
from shared_assets import REPO, needs_shared

from pipeline.core.errors import InputError
from pipeline.geometry.rotations import (
    axis_angle_to_matrix,
    matrix_to_axis_angle,
    random_rotations,
)
from pipeline.hands import ik
from pipeline.hands.ik import IKConfig, initial_root, solve_ik
from pipeline.hands.kinematics import HandKinematics
from pipeline.hands.model import load_hand
from pipeline.hands.prior import PriorConfig, sample_joints

SHARED_HANDS = ["allegro", "barrett", "cmap_allegro", "cmap_barrett", "cmap_ezgripper",
                "cmap_robotiq_3finger", "cmap_shadowhand", "shadow"]
GENERATED_HANDS = ["gen_five_finger", "gen_four_finger", "gen_parallel_jaw", "gen_three_finger"]
NOISE_M, NOISE_RAD = 0.002, math.radians(2.0)


# --------------------------------------------------------------------------- helpers


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """These batches run fastest on one thread (on a busy 2-core machine two threads made the
    file 3–4× slower: 50 s against 14 s)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@cache
def _kin(path: str, dtype: torch.dtype = torch.float64) -> HandKinematics:
    return HandKinematics(load_hand(path).kinematic_spec(), dtype=dtype)


def shared_kin(shared_hand, name: str) -> HandKinematics:
    """float64 kinematics of real hand ``name`` (cached); skips when ../shared is absent."""
    return _kin(str(shared_hand(name)))


def generated_kin(name: str, dtype: torch.dtype = torch.float64) -> HandKinematics:
    return _kin(str(REPO / "data" / "hands" / name), dtype)


def any_kin(shared_hand, name: str) -> HandKinematics:
    return generated_kin(name) if name.startswith("gen_") else shared_kin(shared_hand, name)


def random_roots(n: int, g: torch.Generator, span: float = 0.05) -> torch.Tensor:
    """(n, 4, 4) uniform rotations, translations uniform in ±span m per axis."""
    T = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    T[:, :3, :3] = random_rotations(n, g, dtype=torch.float64)
    T[:, :3, 3] = (torch.rand(n, 3, generator=g, dtype=torch.float64) * 2 - 1) * span
    return T


def prior_targets(kin: HandKinematics, n: int, seed: int, noise: bool
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """FK of prior joint vectors under random roots → (target (n, L, 4, 4), q (n, J), root
    (n, 4, 4)); with ``noise`` every link is moved 2 mm and turned 2° (random directions,
    independent per link)."""
    g = torch.Generator().manual_seed(seed)
    q = sample_joints(kin, n, PriorConfig(), g)
    root = random_roots(n, g)
    T = kin.link_poses(q, root)
    if noise:
        L = T.shape[1]
        unit = torch.nn.functional.normalize
        T[..., :3, 3] += NOISE_M * unit(torch.randn(n, L, 3, generator=g, dtype=T.dtype), dim=-1)
        turn = NOISE_RAD * unit(torch.randn(n, L, 3, generator=g, dtype=T.dtype), dim=-1)
        T[..., :3, :3] = axis_angle_to_matrix(turn) @ T[..., :3, :3]
    return T, q, root


def assert_within_limits(kin: HandKinematics, q: torch.Tensor) -> None:
    assert bool((q >= kin.lower).all()) and bool((q <= kin.upper).all())
    torch.testing.assert_close(kin.apply_mimic(q), q, rtol=0, atol=1e-12)


# --------------------------------------------------------------------------- Jacobian


def _skew(v: torch.Tensor) -> torch.Tensor:
    z = torch.zeros_like(v[..., 0])
    x, y, w = v.unbind(-1)
    return torch.stack([z, -w, y, w, z, -x, -y, x, z], dim=-1).reshape(v.shape + (3,))


def reference_residual(kin: HandKinematics, target, root, q_dof, valid, w):
    """The residual written with autograd-friendly ops only, as a function of the tangent
    ξ = [v, ω, δq] (root ← exp([ω]×) R, t + v; q_dof + δq)."""
    def f(xi: torch.Tensor) -> torch.Tensor:
        v, om, dq = xi[:, :3], xi[:, 3:6], xi[:, 6:]
        R = torch.linalg.matrix_exp(_skew(om)) @ root[:, :3, :3]
        F = kin.chain.forward_kinematics_tensor(kin.expand(q_dof + dq), analytical_grad=False)
        T = F[kin.frame_index].transpose(0, 1)                        # (b, L, 4, 4) root frame
        R_l = R[:, None] @ T[..., :3, :3]
        p_l = (R[:, None] @ T[..., :3, 3:])[..., 0] + (root[:, :3, 3] + v)[:, None]
        e = matrix_to_axis_angle(target[..., :3, :3].transpose(-1, -2) @ R_l)
        return torch.cat([p_l - target[..., :3, 3], w * e], dim=-1) * valid[..., None]
    return f


@pytest.mark.parametrize("near", [False, True], ids=["far", "near"])
@pytest.mark.parametrize("name", [
    pytest.param("cmap_barrett", marks=needs_shared),   # 4 mimic joints, one of them 1:1
    pytest.param("shadow", marks=needs_shared),         # 22 joints, wrist moves every finger
    "gen_five_finger",                                   # mimic distal joints
    "gen_parallel_jaw",                                  # prismatic jaw with a mimic twin
])
def test_analytic_jacobian_matches_autograd(shared_hand, name, near):
    """far: random targets (rotation errors up to π); near: targets within ~0.05 rad, where the
    inverse right Jacobian of SO(3) switches to its series."""
    kin = any_kin(shared_hand, name)
    g = torch.Generator().manual_seed(0)
    n = 3
    q = sample_joints(kin, n, PriorConfig(), g)
    root = random_roots(n, g)
    if near:
        q_t = kin.expand(q[:, kin.dof_index] + 0.02 * torch.randn(
            n, kin.dof_index.numel(), generator=g, dtype=q.dtype))
        target = kin.link_poses(q_t, root)
        turn = 0.03 * torch.randn(target.shape[:2] + (3,), generator=g, dtype=q.dtype)
        target[..., :3, :3] = axis_angle_to_matrix(turn) @ target[..., :3, :3]  # none exactly 0
        target[..., :3, 3] += 0.003
    else:
        target = kin.link_poses(sample_joints(kin, n, PriorConfig(), g), random_roots(n, g))
    mask = torch.ones(n, target.shape[1], dtype=torch.bool)
    mask[0, -1] = False
    r, J = ik.residual_and_jacobian(kin, target, root, q[:, kin.dof_index], mask=mask)
    f = reference_residual(kin, target, root, q[:, kin.dof_index], mask.double(), 0.05)
    xi = torch.zeros(n, 6 + kin.dof_index.numel(), dtype=torch.float64)
    torch.testing.assert_close(r, f(xi), rtol=0, atol=1e-12)
    J_ref = torch.func.jacrev(f)(xi)                                  # (n, L, 6, n, 6 + D)
    J_ref = torch.stack([J_ref[b, :, :, b] for b in range(n)])
    # 1e-6: pytorch-kinematics builds its frame offsets in float32 (|RᵀR − I| ≈ 1e-7), which the
    # rigid-body Jacobian does not see and autograd does
    torch.testing.assert_close(J, J_ref, rtol=0, atol=1e-6)
    assert float(J[0, -1].abs().max()) == 0.0 and float(r[0, -1].abs().max()) == 0.0


# --------------------------------------------------------------------------- recovery


@pytest.mark.parametrize("name", [
    pytest.param("cmap_barrett", marks=needs_shared),
    pytest.param("allegro", marks=needs_shared),
    "gen_five_finger", "gen_parallel_jaw", "gen_three_finger",
])
def test_exact_targets_are_recovered(shared_hand, name):
    kin = any_kin(shared_hand, name)
    target, _, _ = prior_targets(kin, 60, seed=1, noise=False)
    res = solve_ik(kin, target)
    assert bool(res.converged.all())
    assert float(res.position_error.max()) < 1e-4
    assert float(res.rotation_error.max()) < 1e-4
    assert_within_limits(kin, res.q)
    # the returned q and root reproduce the reported errors
    T = kin.link_poses(res.q, res.root_pose)
    assert float((T[..., :3, 3] - target[..., :3, 3]).norm(dim=-1).max()) < 1e-4


@pytest.mark.parametrize("name", [pytest.param(n, marks=needs_shared) for n in SHARED_HANDS]
                         + GENERATED_HANDS)
def test_noisy_prior_targets_acceptance(shared_hand, name):
    """2 mm / 2° on every link, root from initial_root: ≥ 99 % converge, mean error ≤ 3 mm."""
    kin = any_kin(shared_hand, name)
    target, _, _ = prior_targets(kin, 200, seed=2, noise=True)
    res = solve_ik(kin, target)
    assert float(res.converged.double().mean()) >= 0.99
    assert float(res.position_error.mean()) <= 3e-3
    assert_within_limits(kin, res.q)


def rigid_links(kin: HandKinematics) -> torch.Tensor:
    """(L,) bool: token links whose root-frame pose no joint moves (two random configurations)."""
    g = torch.Generator().manual_seed(99)
    T = kin.link_poses(sample_joints(kin, 2, PriorConfig(sigma=0.3), g))
    return ((T[0] - T[1]).abs().amax(dim=(-1, -2)) < 1e-12)


def test_initial_root_from_rigid_link_and_from_kabsch():
    kin = generated_kin("gen_four_finger")                           # no mimic joints
    assert rigid_links(kin).tolist() == [n == "palm" for n in kin.spec.token_links]
    g = torch.Generator().manual_seed(3)
    n = 8
    root = random_roots(n, g, span=0.3)
    # rigid link (the palm, the root link): exact for any joint values
    target = kin.link_poses(sample_joints(kin, n, PriorConfig(), g), root)
    torch.testing.assert_close(initial_root(kin, target), root, rtol=0, atol=1e-9)
    # without rigid links: Kabsch of the positions at the starting joint vector — exact when
    # the targets are at that joint vector
    lo, hi = kin.lower[kin.dof_index], kin.upper[kin.dof_index]
    starts = {"midpoint": 0.5 * (lo + hi), "neutral": torch.clamp(torch.zeros_like(lo), lo, hi)}
    mask = (~rigid_links(kin)).expand(n, -1)
    for joint_init, q0 in starts.items():
        T0 = kin.link_poses(kin.expand(q0.expand(n, -1)), root)
        got = initial_root(kin, T0, mask, config=IKConfig(joint_init=joint_init))
        torch.testing.assert_close(got, root, rtol=0, atol=1e-9)
        wrong = initial_root(kin, T0, mask, config=IKConfig(
            joint_init=({"midpoint", "neutral"} - {joint_init}).pop()))
        assert float((wrong - root).abs().max()) > 1e-3


def test_solution_without_rigid_links_uses_kabsch_and_converges():
    kin = generated_kin("gen_five_finger")
    target, _, _ = prior_targets(kin, 40, seed=4, noise=False)
    mask = (~rigid_links(kin)).expand(40, -1)
    res = solve_ik(kin, target, mask=mask)
    assert bool(res.converged.all())
    assert float(res.position_error.nan_to_num(0).max()) < 1e-4


# --------------------------------------------------------------------------- mask, limits, PF


def test_padded_links_do_not_change_the_result():
    kin = generated_kin("gen_three_finger")
    target, _, _ = prior_targets(kin, 30, seed=5, noise=True)
    g = torch.Generator().manual_seed(6)
    mask = torch.rand(target.shape[:2], generator=g) > 0.3
    mask[:, 0] = True
    junk = target.clone()
    junk[~mask] = float("nan")
    other = target.clone()
    other[~mask] = torch.eye(4, dtype=other.dtype) * 7.0
    a = solve_ik(kin, target, mask=mask)
    b = solve_ik(kin, junk, mask=mask)
    c = solve_ik(kin, other, mask=mask)
    for res in (b, c):
        for f in ("q", "root_pose", "cost", "converged", "iterations"):
            assert torch.equal(getattr(a, f), getattr(res, f)), f
        torch.testing.assert_close(res.position_error, a.position_error, equal_nan=True)
    assert bool(a.position_error[~mask].isnan().all())
    assert bool(a.rotation_error[~mask].isnan().all())
    assert not bool(a.position_error[mask].isnan().any())
    # a problem's result depends on its own targets only (no cross-talk through the batch)
    single = solve_ik(kin, target[3:4], mask=mask[3:4])
    torch.testing.assert_close(single.q, a.q[3:4], rtol=0, atol=1e-9)


@pytest.mark.parametrize("limits", ik.LIMIT_MODES)
def test_joint_limits_hold_for_targets_beyond_them(limits):
    """Targets from joint vectors pushed past the limits (Gaussian, σ 0.5 rad): q stays within."""
    kin = generated_kin("gen_five_finger")
    g = torch.Generator().manual_seed(7)
    n = 40
    q = sample_joints(kin, n, PriorConfig(), g)
    q_out = q + torch.randn(q.shape, generator=g, dtype=q.dtype) * 0.5
    target = kin.link_poses(q_out, random_roots(n, g), mimic=False)
    res = solve_ik(kin, target, config=IKConfig(limits=limits))
    assert_within_limits(kin, res.q)
    assert float(res.converged.double().mean()) >= 0.9
    assert bool((res.q == kin.lower).any() | (res.q == kin.upper).any())  # limits were active


def test_unreachable_targets_fail_or_fit_badly():
    """Links scattered at random (uniform in a 30 cm cube, random rotations): no problem ends
    converged with a good fit; those that stop are local minima with a large residual (PF is
    only the budget running out)."""
    kin = generated_kin("gen_three_finger")
    g = torch.Generator().manual_seed(8)
    n, L = 60, len(kin.spec.token_links)
    target = torch.eye(4, dtype=torch.float64).repeat(n, L, 1, 1)
    target[..., :3, :3] = random_rotations(n * L, g, dtype=torch.float64).reshape(n, L, 3, 3)
    target[..., :3, 3] = (torch.rand(n, L, 3, generator=g, dtype=torch.float64) * 2 - 1) * 0.15
    res = solve_ik(kin, target)
    mean_error = res.position_error.mean(dim=1)
    assert bool((~res.converged | (mean_error > 0.01)).all())
    assert bool((res.iterations[~res.converged] == IKConfig().max_iterations).all())
    assert bool((res.iterations <= IKConfig().max_iterations).all())
    assert_within_limits(kin, res.q)


def test_budget_exhausted_is_not_converged():
    kin = generated_kin("gen_four_finger")
    target, _, _ = prior_targets(kin, 20, seed=9, noise=True)
    res = solve_ik(kin, target, config=IKConfig(max_iterations=2))
    assert not bool(res.converged.any())
    assert bool((res.iterations == 2).all())


# --------------------------------------------------------------------------- continuous joints


CONTINUOUS_URDF = """<?xml version="1.0"?>
<robot name="turntable">
  <link name="base"><visual><geometry><box size="0.04 0.04 0.01"/></geometry></visual></link>
  <link name="arm"><visual><origin xyz="0.03 0 0"/>
    <geometry><box size="0.06 0.01 0.01"/></geometry></visual></link>
  <link name="tip"><visual><origin xyz="0.02 0 0"/>
    <geometry><box size="0.04 0.01 0.01"/></geometry></visual></link>
  <joint name="spin" type="continuous"><origin xyz="0 0 0.01"/>
    <parent link="base"/><child link="arm"/><axis xyz="0 0 1"/></joint>
  <joint name="bend" type="revolute"><origin xyz="0.06 0 0"/>
    <parent link="arm"/><child link="tip"/><axis xyz="0 1 0"/>
    <limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
</robot>
"""


def test_continuous_joint_reaches_the_seam_and_stays_in_range(tmp_path):
    """A continuous joint (stored as [−π, π]) recovered at and across ±π, reported in range."""
    folder = tmp_path / "turntable"
    folder.mkdir()
    (folder / "turntable.urdf").write_text(CONTINUOUS_URDF)
    kin = HandKinematics(load_hand(folder).kinematic_spec(), dtype=torch.float64)
    assert kin.lower[0] == -math.pi and kin.upper[0] == math.pi
    spin = [3.0, -3.1, math.pi - 1e-3, -math.pi + 1e-3, 3.5, -4.0, 2 * math.pi + 0.2]
    q = torch.tensor([[a, 0.3] for a in spin], dtype=torch.float64)
    roots = random_roots(len(spin), torch.Generator().manual_seed(1))
    res = solve_ik(kin, kin.link_poses(q, roots))
    assert bool(res.converged.all())
    assert float(res.position_error.max()) < 1e-6
    assert_within_limits(kin, res.q)
    torch.testing.assert_close(torch.cos(res.q[:, 0]), torch.cos(q[:, 0]), rtol=0, atol=1e-6)
    torch.testing.assert_close(torch.sin(res.q[:, 0]), torch.sin(q[:, 0]), rtol=0, atol=1e-6)


# --------------------------------------------------------------------------- dtype, determinism


def test_float32_kinematics_gives_float32_results_of_the_float64_solve():
    kin32 = generated_kin("gen_four_finger", torch.float32)
    kin64 = generated_kin("gen_four_finger")
    target, _, _ = prior_targets(kin64, 20, seed=10, noise=True)
    r32 = solve_ik(kin32, target.float())
    r64 = solve_ik(kin64, target.float())
    assert r32.q.dtype == r32.root_pose.dtype == r32.position_error.dtype == torch.float32
    assert r64.q.dtype == torch.float64
    torch.testing.assert_close(r32.q, r64.q.float(), rtol=0, atol=1e-6)
    assert initial_root(kin32, target).dtype == torch.float32


def test_deterministic():
    kin = generated_kin("gen_five_finger")
    target, _, _ = prior_targets(kin, 30, seed=11, noise=True)
    a, b = solve_ik(kin, target), solve_ik(kin, target)
    for f in ("q", "root_pose", "cost", "iterations", "converged", "position_error"):
        assert torch.equal(getattr(a, f), getattr(b, f)), f


def test_empty_batch():
    kin = generated_kin("gen_parallel_jaw")
    target = torch.zeros(0, len(kin.spec.token_links), 4, 4)
    res = solve_ik(kin, target)
    assert res.q.shape == (0, kin.spec.n_joints) and res.converged.shape == (0,)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu():
    kin = generated_kin("gen_five_finger")
    kin_cuda = HandKinematics(kin.spec, "cuda", torch.float64)
    target, _, _ = prior_targets(kin, 50, seed=12, noise=True)
    cpu, gpu = solve_ik(kin, target), solve_ik(kin_cuda, target.cuda())
    assert gpu.q.device.type == "cuda"
    torch.testing.assert_close(gpu.q.cpu(), cpu.q, rtol=0, atol=1e-6)
    assert torch.equal(gpu.converged.cpu(), cpu.converged)


# --------------------------------------------------------------------------- bad input


def test_bad_input_raises_input_error():
    kin = generated_kin("gen_three_finger")
    L = len(kin.spec.token_links)
    target, _, _ = prior_targets(kin, 4, seed=13, noise=False)
    with pytest.raises(InputError, match=rf"must be \(B, {L}, 4, 4\).*got \(4, {L + 1}, 4, 4\)"):
        solve_ik(kin, torch.cat([target, target[:, :1]], dim=1))
    with pytest.raises(InputError, match=r"must be \(B, .*got \(13, 4, 4\)"):
        solve_ik(kin, target[0])
    with pytest.raises(InputError, match="float tensor"):
        solve_ik(kin, target.long())
    nan = target.clone()
    nan[2, 5, 0, 3] = float("nan")
    with pytest.raises(InputError, match="NaN or inf"):
        solve_ik(kin, nan)
    scaled = target.clone()
    scaled[1, 2, :3, :3] *= 2.0
    with pytest.raises(InputError, match="not a rotation matrix"):
        solve_ik(kin, scaled)
    with pytest.raises(InputError, match="bool tensor"):
        solve_ik(kin, target, mask=torch.ones(4, L))
    with pytest.raises(InputError, match=r"\(B, L\) = \(4, 13\)"):
        solve_ik(kin, target, mask=torch.ones(4, L - 1, dtype=torch.bool))
    empty = torch.ones(4, L, dtype=torch.bool)
    empty[1] = False
    with pytest.raises(InputError, match="without any valid link"):
        solve_ik(kin, target, mask=empty)
    with pytest.raises(InputError, match=r"root pose must be \(B, 4, 4\)"):
        solve_ik(kin, target, root_init=torch.eye(4))
    with pytest.raises(InputError, match=r"q_dof must be \(B, D\)"):
        ik.residual_and_jacobian(kin, target, torch.eye(4).repeat(4, 1, 1), torch.zeros(4, 3))
    with pytest.raises(InputError, match="limits"):
        IKConfig(limits="soft")
    with pytest.raises(InputError, match="rotation_weight"):
        IKConfig(rotation_weight=-1.0)
    with pytest.raises(InputError, match="NaN or inf"):
        initial_root(kin, nan)


def test_error_messages_name_the_hand_and_the_fix():
    kin = generated_kin("gen_parallel_jaw")
    with pytest.raises(InputError) as e:
        solve_ik(kin, torch.zeros(2, 3, 4, 4))
    assert "gen_parallel_jaw" in str(e.value) and "token links" in str(e.value)
    assert e.value.fix


def test_config_is_frozen_and_defaults_are_somos():
    cfg = IKConfig()
    assert (cfg.max_iterations, cfg.cost_tolerance, cfg.gradient_tolerance,
            cfg.parameter_tolerance) == (64, 1e-5, 1e-4, 1e-6)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.max_iterations = 3  # type: ignore[misc]


def test_a_failed_factorisation_is_not_convergence(monkeypatch):
    """A step whose Cholesky factorisation fails takes no step (δ = 0, so no change): that
    must not meet the stopping rule. With every factorisation failing, no problem converges
    and each runs its whole budget with its start unchanged."""
    kin = generated_kin("gen_three_finger")
    target, _, _ = prior_targets(kin, 4, seed=3, noise=False)
    cfg = IKConfig(max_iterations=7)
    real = torch.linalg.cholesky_ex

    def failing(M, *a, **k):
        L, info = real(M, *a, **k)
        return L, torch.ones_like(info)

    monkeypatch.setattr(torch.linalg, "cholesky_ex", failing)
    res = solve_ik(kin, target, config=cfg)
    one = solve_ik(kin, target, config=dataclasses.replace(cfg, max_iterations=1))
    monkeypatch.undo()
    assert not res.converged.any()
    assert (res.iterations == cfg.max_iterations).all()
    # no step was ever taken: after 7 failed steps the state is the one after 1
    torch.testing.assert_close(res.q, one.q, rtol=0, atol=0)
    torch.testing.assert_close(res.root_pose, one.root_pose, rtol=0, atol=0)
    # with working factorisations the same problems converge
    assert solve_ik(kin, target, config=IKConfig()).converged.all()
