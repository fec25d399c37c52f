"""Sampling grasps with SOMO: guided DDIM → per-link poses → un-normalise → batched IK.

For every requested (hand, object) pair, ``n`` examples are drawn; examples of all pairs are
batched together for the denoiser — across objects, and across hands with the same number of
links: a padded link costs the denoiser as much as a real one (the default hands' 21, 17, 13 and
5 links padded to 21 in one batch would be 47 % padding), so batches do not mix link counts
(the model itself takes mixed, padded batches; :func:`batches`) — then grouped per hand for
inverse kinematics (:func:`pipeline.hands.ik.solve_ik`). Poses come back in the object frame:
``t = t̃ · s_O + c_O``, ``r = r̃ · π`` with the c_O / s_O of the point set the object tokens were
computed from (the full cloud, or a partial view's own). On CPU the batches run side by side,
one Python thread and one torch thread each (:func:`sample_link_poses`), and a hand's IK runs in
the thread that denoised its last batch, beside the other batches (:func:`sample_grasps`).
Times: the run's wall time split between the sampling (shared equally by every grasp) and each
hand's IK (shared by its grasps) in proportion to their thread time.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import torch

from pipeline.core.provenance import package_version
from pipeline.geometry.rotations import vec_to_pose
from pipeline.grasps.table import grasp_table
from pipeline.hands.ik import IKConfig, IKResult, solve_ik
from pipeline.hands.kinematics import HandKinematics
from pipeline.somo.config import SampleConfig
from pipeline.somo.dataset import (
    HandTokens,
    ObjectTokenSets,
    condition_tokens,
    denormalise_poses,
)
from pipeline.somo.denoiser import SomoDenoiser
from pipeline.somo.guidance import (
    DDIMNoise,
    draw_noise,
    sample_ddim,
    side_by_side,
    step_conditioning,
)
from pipeline.somo.schedule import DDPMSchedule


@dataclass(frozen=True)
class ObjectCondition:
    """What the model is conditioned on for one object: ``tokens`` (P, C + 1) with s_O appended,
    and the frame to un-normalise with: ``center`` (3,) m object frame, ``scale`` m."""

    object_id: str
    tokens: np.ndarray
    center: np.ndarray
    scale: float


def object_conditions(sets: list[ObjectTokenSets], view: int) -> list[ObjectCondition]:
    """Each object's full cloud (view −1) or partial view ``view`` as a sampling condition."""
    out = []
    for s in sets:
        if view < 0:
            out.append(ObjectCondition(s.object_id, condition_tokens(s.tokens[0], s.scale[0]),
                                       s.center[0], float(s.scale[0])))
        else:
            out.append(ObjectCondition(s.object_id,
                                       condition_tokens(s.partial_tokens[view],
                                                        s.partial_scale[view]),
                                       s.partial_center[view], float(s.partial_scale[view])))
    return out


@dataclass
class PairSamples:
    """n sampled grasps of one (hand, object) pair.

    link_pose (n, L, 6) predicted ``[t (m), axis-angle (rad)]`` object frame, token-link order ·
    q (n, J) canonical order · root_pose (n, 4, 4) object frame · converged (n,) ·
    iterations (n,) · position_error (n, L) m · rotation_error (n, L) rad (IK residual per link)
    · sample_seconds / ik_seconds (n,) s per grasp.
    """

    hand: str
    object_id: str
    link_pose: np.ndarray
    q: np.ndarray
    root_pose: np.ndarray
    converged: np.ndarray
    iterations: np.ndarray
    position_error: np.ndarray
    rotation_error: np.ndarray
    sample_seconds: np.ndarray
    ik_seconds: np.ndarray


def batches(lengths: list[int], size: int) -> list[list[int]]:
    """Denoiser batches of example indices: examples grouped by their hand's link count
    ``lengths[i]`` (longest first, input order within a group), each group cut into batches of
    at most ``size``."""
    out = []
    for L in sorted(set(lengths), reverse=True):
        group = [i for i, n in enumerate(lengths) if n == L]
        out += [group[s:s + size] for s in range(0, len(group), size)]
    return out


@dataclass
class _Batch:
    """One denoiser batch: its examples (indices into the run's example list), inputs and
    noise (drawn before any batch runs, in batch order)."""

    examples: list[int]
    latent: torch.Tensor
    mask: torch.Tensor
    tokens: torch.Tensor
    centers: torch.Tensor
    scales: torch.Tensor
    noise: DDIMNoise


def sample_link_poses(model: SomoDenoiser, schedule: DDPMSchedule, hands: list[HandTokens],
                      conditions: list[ObjectCondition], pairs: list[tuple[int, int]], n: int,
                      cfg: SampleConfig, generator: torch.Generator
                      ) -> tuple[list[np.ndarray], np.ndarray]:
    """Denoise ``n`` examples per (hand index, condition index) pair.

    On CPU with ``threads`` T > 1 (``cfg.threads``, 0 = torch's count) the batches run side by
    side, T at a time, each in its own Python thread on one torch thread (longest link count
    first); a single batch is cut into T parts instead. Every batch's noise is drawn before
    any runs, in batch order, so the samples are those of one batch after another.

    Returns (per pair: (n, L_h, 6) metric link poses, object frame; (len(pairs) · n,) seconds
    per example: the wall time of all the sampling shared equally)."""
    t0 = time.perf_counter()
    run = _Run(model, schedule, hands, conditions, pairs, n, cfg, generator)
    if len(run.jobs) == 1:                                   # a lone batch: cut into parts
        run.denoise(run.jobs[0], run.threads)
    else:
        side_by_side(run.denoise, run.jobs, run.threads)
    secs = (time.perf_counter() - t0) / max(len(run.examples), 1)
    return run.poses, np.full(len(run.examples), secs)


class _Run:
    """One sampling run: its examples (pair, k), its denoiser batches with their noise (drawn
    now, in batch order), and the metric link poses they fill in, per pair."""

    def __init__(self, model: SomoDenoiser, schedule: DDPMSchedule, hands: list[HandTokens],
                 conditions: list[ObjectCondition], pairs: list[tuple[int, int]], n: int,
                 cfg: SampleConfig, generator: torch.Generator) -> None:
        self.model, self.schedule, self.cfg = model, schedule, cfg
        dev = next(model.parameters()).device
        self.examples = [(p, k) for p in range(len(pairs)) for k in range(n)]
        self.poses = [np.zeros((n, len(hands[h].link_names), 6), np.float32) for h, _ in pairs]
        lengths = [len(hands[pairs[p][0]].link_names) for p, _ in self.examples]
        self.jobs = [_batch(hands, conditions, pairs, self.examples, batch, model.cfg.pose_dim,
                            schedule, cfg, generator, dev)
                     for batch in batches(lengths, cfg.batch_size)]
        with torch.no_grad():
            self.conditioning = step_conditioning(model, schedule, cfg.steps)  # for every batch
        self.threads = (cfg.threads or torch.get_num_threads()) if dev.type == "cpu" else 1

    def denoise(self, job: _Batch, parts: int = 1) -> None:
        """Sample one batch (cut into ``parts`` threads) and store its metric poses."""
        cfg = self.cfg
        x0 = sample_ddim(self.model, self.schedule, job.latent, job.mask, job.tokens,
                         steps=cfg.steps, eta=cfg.eta, scale=cfg.guidance, threads=parts,
                         noise=job.noise, conditioning=self.conditioning)
        metric = denormalise_poses(x0.cpu().double(), job.centers, job.scales)
        for i, e in enumerate(job.examples):
            p, k = self.examples[e]
            self.poses[p][k] = metric[i, :self.poses[p].shape[1]].numpy()


def _batch(hands: list[HandTokens], conditions: list[ObjectCondition],
           pairs: list[tuple[int, int]], examples: list[tuple[int, int]], batch: list[int],
           pose_dim: int, schedule: DDPMSchedule, cfg: SampleConfig,
           generator: torch.Generator, dev: torch.device) -> _Batch:
    """The inputs of one batch — the run's ``examples`` (pair, k) at indices ``batch`` — and its
    noise, (B, L, pose_dim) per step, drawn now."""
    chunk = [examples[e] for e in batch]
    B = len(chunk)
    Lb = max(len(hands[pairs[p][0]].link_names) for p, _ in chunk)
    lat = torch.zeros(B, Lb, hands[0].latent.shape[1])
    mask = torch.zeros(B, Lb, dtype=torch.bool)
    objs, centers, scales = [], [], []
    for i, (p, _) in enumerate(chunk):
        h, o = pairs[p]
        L = len(hands[h].link_names)
        lat[i, :L] = torch.from_numpy(hands[h].latent)
        mask[i, :L] = True
        objs.append(conditions[o].tokens)
        centers.append(conditions[o].center)
        scales.append(conditions[o].scale)
    tok = torch.from_numpy(np.stack(objs).astype(np.float32))
    noise = draw_noise(schedule, (B, Lb, pose_dim), cfg.steps, cfg.eta, generator, dev,
                       lat.dtype)
    return _Batch(batch, lat.to(dev), mask.to(dev), tok.to(dev),
                  torch.tensor(np.stack(centers)), torch.tensor(scales, dtype=torch.float64),
                  noise)


def sample_grasps(model: SomoDenoiser, schedule: DDPMSchedule, hands: list[HandTokens],
                  kinematics: list[HandKinematics], conditions: list[ObjectCondition],
                  pairs: list[tuple[int, int]], n: int, cfg: SampleConfig, ik: IKConfig,
                  generator: torch.Generator) -> list[PairSamples]:
    """``n`` grasps per (hand index, condition index) pair: sampled link poses, then IK.

    A hand's IK starts as soon as the last batch holding its examples is denoised, in that
    batch's thread: on CPU with T > 1 threads the (Python-bound) IK of one hand overlaps the
    (matrix-bound) denoising of other batches. The poses and joint angles do not depend on the
    order (every random number is drawn first; IK is deterministic). Times: the run's wall
    time, split between the sampling (shared equally by every grasp) and each hand's IK
    (shared by its grasps) in proportion to the thread time each took — so sample_seconds +
    ik_seconds, summed over the grasps, is the wall time of the run."""
    t0 = time.perf_counter()
    run = _Run(model, schedule, hands, conditions, pairs, n, cfg, generator)
    by_hand = {h: [p for p, (hh, _) in enumerate(pairs) if hh == h] for h, _ in pairs}
    hands_of = [{pairs[run.examples[e][0]][0] for e in job.examples} for job in run.jobs]
    waiting = {h: sum(h in hs for hs in hands_of) for h in by_hand}   # batches left per hand
    lock = threading.Lock()
    solved: dict[int, IKResult] = {}
    denoise_busy = [0.0]                                    # thread seconds: all denoising,
    ik_busy = {h: 0.0 for h in by_hand}                     # and each hand's IK

    def solve(h: int) -> None:
        kin = kinematics[h]
        vec = torch.from_numpy(np.concatenate([run.poses[p] for p in by_hand[h]])).to(
            kin.device, kin.dtype)
        t = time.perf_counter()
        solved[h] = solve_ik(kin, vec_to_pose(vec), config=ik)
        ik_busy[h] = time.perf_counter() - t

    def task(j: int, parts: int = 1) -> None:
        t = time.perf_counter()
        run.denoise(run.jobs[j], parts)
        dt = time.perf_counter() - t
        with lock:
            denoise_busy[0] += dt
            for h in hands_of[j]:
                waiting[h] -= 1
            ready = sorted(h for h in hands_of[j] if not waiting[h])
        for h in ready:
            solve(h)

    if len(run.jobs) == 1:                                   # a lone batch: cut into parts
        task(0, run.threads)
    else:
        side_by_side(task, list(range(len(run.jobs))), run.threads)
    wall = time.perf_counter() - t0
    work = max(denoise_busy[0] + sum(ik_busy.values()), 1e-12)
    sample_secs = wall * denoise_busy[0] / work / max(len(run.examples), 1)
    results: list[PairSamples | None] = [None] * len(pairs)
    for h, idx in by_hand.items():
        res = solved[h]
        ik_secs = wall * ik_busy[h] / work / (len(idx) * n)
        for j, p in enumerate(idx):
            sl = slice(j * n, (j + 1) * n)
            results[p] = PairSamples(
                hand=hands[h].name, object_id=conditions[pairs[p][1]].object_id,
                link_pose=run.poses[p], q=res.q[sl].detach().cpu().double().numpy(),
                root_pose=res.root_pose[sl].detach().cpu().double().numpy(),
                converged=res.converged[sl].cpu().numpy(),
                iterations=res.iterations[sl].cpu().numpy(),
                position_error=res.position_error[sl].detach().cpu().double().numpy(),
                rotation_error=res.rotation_error[sl].detach().cpu().double().numpy(),
                sample_seconds=np.full(n, sample_secs), ik_seconds=np.full(n, ik_secs))
    return results  # type: ignore[return-value]


def sample_columns(s: PairSamples, cfg: SampleConfig, partial_view: int) -> dict[str, object]:
    """The SAMPLE_COLUMNS of one pair's grasps (mm and degrees for the IK residuals)."""
    n = len(s.q)
    pos_mm, rot_deg = s.position_error * 1e3, np.degrees(s.rotation_error)
    return {
        "link_pose_pred": pa.array(s.link_pose.reshape(n, -1).tolist(), pa.list_(pa.float32())),
        "ik_converged": pa.array(s.converged.astype(bool)),
        "ik_iterations": pa.array(s.iterations.astype(np.int32)),
        "ik_position_error_mean": pa.array(pos_mm.mean(1).astype(np.float32)),
        "ik_position_error_max": pa.array(pos_mm.max(1).astype(np.float32)),
        "ik_rotation_error_mean": pa.array(rot_deg.mean(1).astype(np.float32)),
        "ik_rotation_error_max": pa.array(rot_deg.max(1).astype(np.float32)),
        "guidance": pa.array(np.full(n, cfg.guidance, np.float32)),
        "ddim_steps": pa.array(np.full(n, cfg.steps, np.int32)),
        "partial_view": pa.array(np.full(n, partial_view, np.int32)),
        "sample_seconds": pa.array(s.sample_seconds.astype(np.float32)),
        "ik_seconds": pa.array(s.ik_seconds.astype(np.float32)),
    }


def samples_table(results: list[PairSamples], cfg: SampleConfig, partial_view: int, *,
                  source: str, split: str = "validate") -> pa.Table:
    """Sampled grasps as one grasps table (``source_format`` somo) with the SAMPLE_COLUMNS."""
    version = package_version("somo-sample/1")
    return pa.concat_tables([
        grasp_table(r.hand, r.object_id, r.root_pose, r.q, source=source, source_format="somo",
                    version=version, split=split, extra=sample_columns(r, cfg, partial_view))
        for r in results])
