"""Training SOMO (§3.3): ``L = L_GT + λ·L_noGT`` over mixed GT / prior batches.

Each step draws ``batch_size`` examples — a ``prior_fraction`` of them from the prior path when
there are prior hands, the rest GT (:func:`pipeline.somo.dataset.draw_batch`; the condition of a
GT example dropped with probability ``p_uncond``) — a diffusion step ``m`` uniform in
[0, T), noise ``ε ~ N(0, I)`` at the valid links, and minimises per path the mean over examples
of ``(1 / L_e) Σ_l ‖ε_l − ε̂_l‖²`` (Eq. 6; another prediction target or min-SNR weights with
``DiffusionConfig.prediction`` / ``TrainConfig.min_snr_gamma``). Adam, StepLR (γ every
``lr_step_size`` steps, or every ``lr_epochs`` GT epochs expressed in steps) or a cosine decay,
either after an optional linear warm-up, gradient clipping. Every random draw comes from one torch generator seeded
by ``seed``: the same seed gives bit-identical weights on CPU, and a run resumed from a checkpoint
(which stores the generator state, optimiser, scheduler and loss history) ends with the same
weights as an uninterrupted one.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from pipeline.somo.checkpoint import TrainState, load_train_state, save_train_state
from pipeline.somo.config import DenoiserConfig, DiffusionConfig, TrainConfig
from pipeline.somo.dataset import GT, PRIOR, TrainingSet, draw_batch
from pipeline.somo.denoiser import SomoDenoiser
from pipeline.somo.schedule import DDPMSchedule

LOG_COLUMNS = ("step", "loss", "loss_gt", "loss_prior", "lr")


@dataclass
class TrainResult:
    """The trained model and its loss history (``history`` rows: step, loss, loss_gt,
    loss_prior, lr, then one column per hand in ``hands``; NaN where a batch had no example)."""

    model: SomoDenoiser
    history: np.ndarray
    hands: list[str]
    seconds: float
    resumed_from: int = 0
    steps_per_epoch: int = 0
    extra: dict = field(default_factory=dict)


def steps_per_epoch(data: TrainingSet, cfg: TrainConfig) -> int:
    """Steps for one pass over the GT examples at the batch's GT share (≥ 1)."""
    n_gt = gt_per_batch(data, cfg)
    return max(1, math.ceil(len(data.gt_hand) / n_gt)) if n_gt else max(1, cfg.batch_size)


def gt_per_batch(data: TrainingSet, cfg: TrainConfig) -> int:
    """How many GT examples a batch holds (all of it without prior hands, none without GT)."""
    if not len(data.gt_hand):
        return 0
    if not data.prior_poses:
        return cfg.batch_size
    return max(1, round(cfg.batch_size * (1.0 - cfg.prior_fraction)))


def example_losses(model: SomoDenoiser, schedule: DDPMSchedule, batch, generator: torch.Generator,
                   min_snr_gamma: float = 0.0) -> torch.Tensor:
    """(B,) per-example loss ``(1 / L_e) Σ_l ‖y_l − ŷ_l‖²`` at a random step, valid links only:
    y the schedule's training target (ε for the paper's ``epsilon`` prediction: Eq. 6), times
    the min-SNR-γ weight of the step when ``min_snr_gamma`` > 0."""
    B = batch.pose.shape[0]
    t = torch.randint(schedule.num_steps, (B,), generator=generator)
    noise = torch.randn(batch.pose.shape, generator=generator) * batch.link_mask[..., None]
    dev = next(model.parameters()).device
    x_t = schedule.q_sample(batch.pose, t, noise)
    out = model(x_t.to(dev), batch.link_latent.to(dev), batch.link_mask.to(dev), t.to(dev),
                batch.object_tokens.to(dev), batch.cond.to(dev))
    target = schedule.training_target(batch.pose, noise, t).to(dev)
    m = batch.link_mask.to(dev)
    err = ((out - target) ** 2).sum(-1) * m                              # (B, Lb)
    per = err.sum(-1) / m.sum(-1).clamp_min(1)
    if min_snr_gamma > 0:
        per = per * schedule.loss_weight(t, min_snr_gamma).to(per)
    return per


def lr_factor(cfg: TrainConfig, step_size: int) -> Callable[[int], float]:
    """The learning rate of step k (0-based) as a multiple of ``cfg.lr``: a linear warm-up over
    ``cfg.warmup_steps`` ((k + 1) / warmup), then ``"step"``: γ^⌊(k − warmup) / step_size⌋, or
    ``"cosine"``: ½ (1 + cos(π (k − warmup) / (steps − warmup)))."""
    w, n = cfg.warmup_steps, cfg.steps

    def factor(k: int) -> float:
        if k < w:
            return (k + 1) / w
        if cfg.lr_schedule == "cosine":
            return 0.5 * (1 + math.cos(math.pi * (k - w) / (n - w)))
        return cfg.lr_gamma ** ((k - w) // step_size)

    return factor


def train(data: TrainingSet, model_cfg: DenoiserConfig, diffusion_cfg: DiffusionConfig,
          cfg: TrainConfig, *, checkpoint: Path, run_key: str, device: torch.device,
          init_weights: dict[str, torch.Tensor] | None = None,
          on_step: Callable[[int, dict], None] | None = None) -> TrainResult:
    """Train (or resume training) a denoiser on ``data``.

    Args:
        checkpoint: where the resume state is written every ``cfg.checkpoint_every`` steps
            (atomically); a state there with the same ``run_key`` is resumed.
        run_key: what the run is (configs, data digest, init weights): a state of another key is
            ignored.
        init_weights: a state dict to start from (fine-tuning, ``train.init_from``).
        on_step: ``(step, losses)`` after every step (progress bars).
    """
    torch.manual_seed(cfg.seed)
    model = SomoDenoiser(model_cfg)
    if init_weights is not None:
        model.load_state_dict(init_weights, strict=True)
    model.to(device)
    schedule = DDPMSchedule(diffusion_cfg)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    spe = steps_per_epoch(data, cfg)
    step_size = cfg.lr_step_size or cfg.lr_epochs * spe
    if cfg.lr_schedule == "step" and cfg.warmup_steps == 0:       # as before, bit for bit
        sched = torch.optim.lr_scheduler.StepLR(opt, step_size=step_size, gamma=cfg.lr_gamma)
    else:
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_factor(cfg, step_size))
    gen = torch.Generator().manual_seed(cfg.seed)
    n_gt = gt_per_batch(data, cfg)
    n_prior = cfg.batch_size - n_gt if data.prior_poses else 0
    hands = data.hand_names
    rows: list[list[float]] = []
    start = 0
    state = load_train_state(checkpoint, run_key)
    if state is not None:
        model.load_state_dict(state.model)
        opt.load_state_dict(state.optimizer)
        sched.load_state_dict(state.scheduler)
        gen.set_state(state.generator)
        rows = state.history.tolist()
        start = state.step
    t0 = time.perf_counter()
    model.train()
    for step in range(start, cfg.steps):
        batch = draw_batch(data, n_gt, n_prior, gen, p_uncond=cfg.p_uncond)
        per = example_losses(model, schedule, batch, gen, cfg.min_snr_gamma)
        gt = batch.path.to(per.device) == GT
        pr = batch.path.to(per.device) == PRIOR
        loss_gt = per[gt].mean() if gt.any() else per.new_zeros(())
        loss_prior = per[pr].mean() if pr.any() else per.new_zeros(())
        loss = loss_gt + cfg.prior_weight * loss_prior
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        opt.step()
        lr = opt.param_groups[0]["lr"]
        sched.step()
        per_d = per.detach().cpu()
        hand_col = batch.hand.numpy()
        per_hand = [float(per_d[hand_col == i].mean()) if (hand_col == i).any() else math.nan
                    for i in range(len(hands))]
        row = [step + 1, loss.item(), loss_gt.item() if gt.any() else math.nan,
               loss_prior.item() if pr.any() else math.nan, lr, *per_hand]
        rows.append(row)
        if on_step is not None:
            on_step(step + 1, dict(zip(LOG_COLUMNS, row)))
        done = step + 1
        if done % cfg.checkpoint_every == 0 or done == cfg.steps:
            save_train_state(checkpoint, TrainState(
                run_key=run_key, step=done, model=model.state_dict(),
                optimizer=opt.state_dict(), scheduler=sched.state_dict(),
                generator=gen.get_state(), history=np.asarray(rows, np.float64)))
    model.eval()
    return TrainResult(model, np.asarray(rows, np.float64).reshape(-1, len(LOG_COLUMNS) + len(hands)),
                       hands, time.perf_counter() - t0, start, spe)
