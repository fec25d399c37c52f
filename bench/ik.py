"""Benchmark: batched IK (pipeline.hands.ik.solve_ik) on noisy morphology-prior targets, per hand.

    python bench/ik.py [--hands NAME ...] [--n 1000] [--threads 1] [--compare] [--compare-n 200]

Problems (seeded): prior joint vectors (``sample_joints``), a uniform random root rotation and a
root translation uniform in ±5 cm per axis; FK gives every token link's pose, then each link is
moved by 2 mm in a random direction and rotated by 2° about a random axis, independently. The
solver starts from :func:`initial_root` (not the true root). Hands: every folder of
``../shared/assets/hands`` and the generated ``data/hands/gen_*``.

Per hand, for batch 100 and batch ``--n``: ms per grasp (wall clock, best of 3 at batch 100, one
run at batch n, after a warm-up), mean LM iterations, converged %, mean / max link position error
(mm) and rotation error (deg). Raw pytorch-kinematics FK at batch 100 is timed beside it (the
machine's speed drifts). ``--compare`` also solves ``--compare-n`` problems per hand under the
alternative settings the defaults were chosen from. One torch thread by default: these batches
are small, and on a busy 2-core machine two threads made even raw FK 5–60× slower (thread
contention). Prints figures; asserts nothing (target: ≤ 2 ms/grasp at batch 100, ≥ 99 %
converged, mean position error ≤ 3 mm).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline.geometry.rotations import (  # noqa: E402
    axis_angle_to_matrix,
    matrix_to_axis_angle,
    random_rotations,
)
from pipeline.hands.ik import IKConfig, IKResult, solve_ik  # noqa: E402
from pipeline.hands.kinematics import HandKinematics  # noqa: E402
from pipeline.hands.model import load_hand  # noqa: E402
from pipeline.hands.prior import PriorConfig, sample_joints  # noqa: E402

SHARED_HANDS = ROOT.parent / "shared" / "assets" / "hands"
NOISE_M, NOISE_DEG, ROOT_SPAN_M = 0.002, 2.0, 0.05


def hand_dirs() -> list[Path]:
    shared = sorted(p for p in SHARED_HANDS.glob("*") if p.is_dir())
    return shared + sorted((ROOT / "data" / "hands").glob("gen_*"))


def noisy_targets(kin: HandKinematics, n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(n, L, 4, 4) prior link poses under a random root, each link moved 2 mm and turned 2°, and
    the same poses without noise."""
    g = torch.Generator().manual_seed(seed)
    dt = kin.dtype
    q = sample_joints(kin, n, PriorConfig(), g)
    root = torch.eye(4, dtype=dt).repeat(n, 1, 1)
    root[:, :3, :3] = random_rotations(n, g, dtype=dt)
    root[:, :3, 3] = (torch.rand(n, 3, generator=g, dtype=dt) * 2 - 1) * ROOT_SPAN_M
    with torch.no_grad():
        clean = kin.link_poses(q, root)
    L = clean.shape[1]
    unit = torch.nn.functional.normalize
    shift = NOISE_M * unit(torch.randn(n, L, 3, generator=g, dtype=dt), dim=-1)
    turn = math.radians(NOISE_DEG) * unit(torch.randn(n, L, 3, generator=g, dtype=dt), dim=-1)
    T = clean.clone()
    T[..., :3, 3] += shift
    T[..., :3, :3] = axis_angle_to_matrix(turn) @ T[..., :3, :3]
    return T, clean


def timed(kin: HandKinematics, target: torch.Tensor, cfg: IKConfig, repeats: int
          ) -> tuple[float, IKResult]:
    """(best wall seconds over ``repeats``, result), after one warm-up on 4 problems."""
    solve_ik(kin, target[:4], config=cfg)
    best, res = math.inf, None
    for _ in range(repeats):
        t = time.perf_counter()
        res = solve_ik(kin, target, config=cfg)
        best = min(best, time.perf_counter() - t)
    return best, res


def summary(res: IKResult) -> str:
    pe, re = res.position_error * 1e3, torch.rad2deg(res.rotation_error)
    return (f"it {res.iterations.double().mean():5.1f}  conv {res.converged.double().mean():7.1%}  "
            f"pos {pe.mean():5.2f}/{pe.max():6.2f} mm  rot {re.mean():5.2f}/{re.max():6.2f}°")


def fk_ms(kin: HandKinematics, b: int) -> float:
    q = torch.zeros(b, kin.spec.n_joints, dtype=kin.dtype)
    kin.chain.forward_kinematics_tensor(q)
    t = time.perf_counter()
    for _ in range(10):
        kin.chain.forward_kinematics_tensor(q)
    return (time.perf_counter() - t) / 10 * 1e3


VARIANTS = {
    "default": {},
    "rotation_weight 0": {"rotation_weight": 0.0},
    "rotation_weight 0.02": {"rotation_weight": 0.02},
    "rotation_weight 0.2": {"rotation_weight": 0.2},
    "joint_init neutral": {"joint_init": "neutral"},
    "joint_init midpoint": {"joint_init": "midpoint"},
    "lambda_initial 1e-2": {"lambda_initial": 1e-2},
    "lambda_initial 1": {"lambda_initial": 1.0},
    "lambda_initial 10": {"lambda_initial": 10.0},
    "limits project": {"limits": "project"},
    "dtype float32": {"dtype": torch.float32},
}


def truth_errors(kin: HandKinematics, res: IKResult, clean: torch.Tensor) -> tuple[float, float]:
    """Mean link position (mm) and rotation (deg) error of the solution against the noise-free
    poses the noisy targets came from."""
    with torch.no_grad():
        T = kin.link_poses(res.q, res.root_pose)
    pos = (T[..., :3, 3] - clean[..., :3, 3]).norm(dim=-1).mean() * 1e3
    rot = matrix_to_axis_angle(clean[..., :3, :3].transpose(-1, -2) @ T[..., :3, :3])
    return pos.item(), math.degrees(rot.norm(dim=-1).mean().item())


def compare(kins: dict[str, HandKinematics], n: int) -> None:
    print(f"\n--compare: {n} problems per hand; means over hands of the per-hand figures, "
          "[worst hand]; fit = against the noisy targets, truth = against the noise-free poses")
    for label, kw in VARIANTS.items():
        cfg = dataclasses.replace(IKConfig(), **kw)
        figs = []
        for kin in kins.values():
            target, clean = noisy_targets(kin, n, seed=1)
            secs, res = timed(kin, target, cfg, repeats=1)
            figs.append((secs / n * 1e3, res.iterations.double().mean().item(),
                         res.converged.double().mean().item(),
                         res.position_error.mean().item() * 1e3,
                         math.degrees(res.rotation_error.mean().item()),
                         *truth_errors(kin, res, clean), res.iterations.max().item()))
        mean = [sum(f[i] for f in figs) / len(figs) for i in range(7)]
        worst_conv = min(f[2] for f in figs)
        worst_truth = max(f[5] for f in figs)
        most_it = max(f[7] for f in figs)
        print(f"{label:21s} {mean[0]:6.3f} ms/grasp  it {mean[1]:4.1f} [max {most_it:2d}]  "
              f"conv {mean[2]:7.2%} [{worst_conv:6.1%}]  fit {mean[3]:4.2f} mm {mean[4]:4.2f}°  "
              f"truth {mean[5]:4.2f} mm [{worst_truth:5.2f}] {mean[6]:4.2f}°")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--hands", nargs="*", help="hand folder names (default: all)")
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--compare", action="store_true")
    ap.add_argument("--compare-n", type=int, default=200)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    dirs = [d for d in hand_dirs() if not a.hands or d.name in a.hands]
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {os.cpu_count()} CPUs, "
          f"load average {load:.1f}; IKConfig defaults; float64; noise {NOISE_M * 1e3:g} mm / "
          f"{NOISE_DEG:g}° per link")
    kins: dict[str, HandKinematics] = {}
    cfg = IKConfig()
    for d in dirs:
        spec = load_hand(d).kinematic_spec()
        kin = kins[d.name] = HandKinematics(spec, dtype=torch.float64)
        target, _ = noisy_targets(kin, a.n, seed=0)
        s100, r100 = timed(kin, target[:100], cfg, repeats=3)
        sn, rn = timed(kin, target, cfg, repeats=1)
        print(f"{d.name:21s} D {len(spec.dof_names):2d} L {len(spec.token_links):2d}  "
              f"FK(100) {fk_ms(kin, 100):5.2f} ms")
        print(f"  batch {100:5d}: {s100 / 100 * 1e3:6.3f} ms/grasp  {summary(r100)}")
        print(f"  batch {a.n:5d}: {sn / a.n * 1e3:6.3f} ms/grasp  {summary(rn)}")
    if a.compare:
        compare(kins, a.compare_n)


if __name__ == "__main__":
    main()
