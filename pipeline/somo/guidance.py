"""Classifier-free guidance (SOMO Eq. 8) and the guided DDIM sampler (§3.3, §4.1).

    ε̂_cfg = (1 − s) · ε̂_θ(0, p^(m), m) + s · ε̂_θ(V_O, p^(m), m)

The unconditional pass (object tokens zeroed, cross-attention skipped) is the morphology prior;
the conditional pass steers towards the object; s > 1 amplifies the object-specific component.
Both passes run as ONE forward of a 2B batch (B unconditional copies, then B conditional ones);
when the B examples are at one step (sampling), the first block's self-attention, the same for
both copies, runs once (``twin``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import TypeVar

import torch

from pipeline.core.devices import torch_threads
from pipeline.core.errors import InputError
from pipeline.somo.denoiser import (
    LinkContext,
    ObjectContext,
    SomoDenoiser,
    StepConditioning,
)
from pipeline.somo.schedule import DDPMSchedule, check_eta

T = TypeVar("T")
R = TypeVar("R")


def check_scale(scale: float) -> None:
    """Raise InputError unless the guidance scale s is a finite number."""
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not math.isfinite(scale):
        raise InputError(f"guidance scale must be a finite number, got {scale!r}",
                         fix="use e.g. 1.25 (the paper's setting); 1 = conditional only")


def guided_noise(model: SomoDenoiser, pose: torch.Tensor, link_latent: torch.Tensor | None,
                 link_mask: torch.Tensor, t: torch.Tensor, object_tokens: torch.Tensor | None,
                 scale: float, *, context: ObjectContext | None = None,
                 links: LinkContext | None = None) -> torch.Tensor:
    """Eq. 8 with one batched forward of 2B examples.

    Args:
        model: the denoiser.
        pose: (B, L, 6) noisy poses; link_latent: (B, L, link_latent) (None when ``links`` is
            given); link_mask: (B, L) bool True = valid link; t: (B,) long steps.
        object_tokens: (B, P, object_latent) object tokens (s_O appended).
        scale: guidance scale s (finite; 0 = unconditional, 1 = conditional).
        context: :func:`guidance_context` of the object tokens, computed once per sampling run
            (then ``object_tokens`` may be None).
        links: the model's :meth:`~SomoDenoiser.link_context` of the B examples, computed once
            per sampling run.

    Returns:
        (B, L, 6) guided noise (1 − s)·ε̂(uncond) + s·ε̂(cond); zero at padded links.
    """
    check_scale(scale)
    if context is None:
        if object_tokens is None:
            raise InputError("guidance needs object tokens for its conditional pass",
                             fix="pass object_tokens, or call the model with cond all False")
        context = guidance_context(model, object_tokens)
    B = pose.shape[0]
    if links is None:
        if link_latent is None:
            raise InputError("guided_noise needs link_latent or links", fix="pass one of them")
        links = model.link_context(link_latent, link_mask)
    if bool((t == t[0]).all()):              # one step: the 2B batch as twins
        eps = model.predict(pose, links, model.conditioning(t[:1]), context)
    else:
        twice = LinkContext(links.features.repeat(2, 1, 1), links.link_mask.repeat(2, 1),
                            links.padded)
        eps = model(pose.repeat(2, 1, 1), None, twice.link_mask, t.repeat(2),
                    context=context, links=twice)
    return combine(eps[:B], eps[B:], scale)


def combine(eps_uncond: torch.Tensor, eps_cond: torch.Tensor, scale: float) -> torch.Tensor:
    """Eq. 8: (1 − s)·ε̂(uncond) + s·ε̂(cond), both (B, L, 6)."""
    return (1 - scale) * eps_uncond + scale * eps_cond


def guidance_context(model: SomoDenoiser, object_tokens: torch.Tensor) -> ObjectContext:
    """The object context of a guided 2B batch: B unconditional copies (no context), then the
    B conditioned ones. object_tokens: (B, P, object_latent)."""
    B = object_tokens.shape[0]
    cond = torch.arange(2 * B, device=object_tokens.device) >= B      # B False, then B True
    return model.object_context(object_tokens.repeat(2, 1, 1), cond)


@dataclass
class DDIMNoise:
    """Every random number of one DDIM run, drawn beforehand: ``x_T`` (B, L, 6) the initial
    sample and ``z`` the noise of each step, (B, L, 6) or None where σ_t = 0 — in the order one
    run would draw them (:func:`draw_noise`). ``rows(r)`` is the noise of a slice of the batch."""

    x_T: torch.Tensor
    z: list[torch.Tensor | None]

    def rows(self, r: slice) -> DDIMNoise:
        return DDIMNoise(self.x_T[r], [None if zi is None else zi[r] for zi in self.z])


def draw_noise(schedule: DDPMSchedule, shape: tuple[int, int, int], steps: int, eta: float,
               generator: torch.Generator | None, device: torch.device | str = "cpu",
               dtype: torch.dtype = torch.float32) -> DDIMNoise:
    """The noise of a DDIM run of S = ``steps`` over a (B, L, 6) batch: x_T, then z of every step
    with σ_t > 0, from ``generator`` in that order."""
    moves = _moves(schedule, steps)
    check_eta(eta)
    x = torch.randn(shape, generator=generator, device=device, dtype=dtype)
    z = [torch.randn(shape, generator=generator, device=device, dtype=dtype)
         if schedule.ddim_sigma(t, t_prev, eta) > 0 else None for t, t_prev in moves]
    return DDIMNoise(x, z)


def _moves(schedule: DDPMSchedule, steps: int) -> list[tuple[int, int]]:
    """The DDIM updates (t, t_prev) of S = ``steps``, the last to t_prev = −1."""
    ts = schedule.ddim_timesteps(steps).tolist()
    return [(t, ts[i + 1] if i + 1 < len(ts) else -1) for i, t in enumerate(ts)]


def step_conditioning(model: SomoDenoiser, schedule: DDPMSchedule, steps: int
                      ) -> list[StepConditioning]:
    """The model's modulations of every step of a DDIM run of S = ``steps``, in order."""
    return model.step_conditioning([t for t, _ in _moves(schedule, steps)])


def check_threads(threads: int) -> None:
    """Raise InputError unless ``threads`` is a positive integer."""
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise InputError(f"sampling threads must be a positive integer, got {threads!r}",
                         fix="use 1, or the cores to use")


@torch.no_grad()
def sample_ddim(model: SomoDenoiser, schedule: DDPMSchedule, link_latent: torch.Tensor,
                link_mask: torch.Tensor, object_tokens: torch.Tensor | None, *,
                steps: int = 100, eta: float = 1.0, scale: float = 1.25,
                generator: torch.Generator | None = None, threads: int = 1,
                noise: DDIMNoise | None = None,
                conditioning: list[StepConditioning] | None = None) -> torch.Tensor:
    """Guided DDIM sampling of link poses from N(0, I) (the model's train/eval mode is left as
    it is).

    Args:
        model: the denoiser.
        schedule: the training schedule the model was trained with.
        link_latent: (B, L, link_latent) link tokens; link_mask: (B, L) bool True = valid link.
        object_tokens: (B, P, object_latent) object tokens, or None for unconditional sampling
            (the morphology prior alone; ``scale`` is then not used).
        steps: S DDIM steps (:meth:`DDPMSchedule.ddim_timesteps`); eta: η in [0, 1];
        scale: guidance scale s; generator: for the initial noise and σ_t z (on the
            tensors' device), unless ``noise`` gives them.
        threads: CPU only — the batch is cut into this many parts (contiguous rows), each
            denoised in its own Python thread on one torch thread (a batch of these small
            matrices gains more from that than from torch's intra-op threads). Every random
            number is drawn beforehand in the order one batch would draw it (x_T, then each
            step's z: :func:`draw_noise`), so the samples do not depend on the cut.
        noise: the run's random numbers drawn already (:func:`draw_noise` of this batch).
        conditioning: every step's modulations, :func:`step_conditioning` (computed here when
            not given; a sampler with several batches computes them once for all).

    Returns:
        (B, L, 6) sampled clean poses p^(0) (normalised object-centric frame); zero at padded
        links (noise is only ever drawn at valid links).
    """
    moves = _moves(schedule, steps)
    check_eta(eta)
    check_scale(scale)
    check_threads(threads)
    B, L = link_mask.shape
    if link_latent.shape[:2] != (B, L) or (object_tokens is not None
                                           and object_tokens.shape[0] != B):
        raise InputError(f"link_latent {tuple(link_latent.shape)}, object_tokens "
                         f"{None if object_tokens is None else tuple(object_tokens.shape)} and "
                         f"link_mask {tuple(link_mask.shape)} disagree",
                         fix="pass one row of each per example")
    dev, dtype = link_latent.device, link_latent.dtype
    shape = (B, L, model.cfg.pose_dim)
    if noise is None:
        noise = draw_noise(schedule, shape, steps, eta, generator, dev, dtype)
    elif noise.x_T.shape != shape or len(noise.z) != len(moves):
        raise InputError(f"noise drawn for {tuple(noise.x_T.shape)} × {len(noise.z)} steps, "
                         f"the batch is {shape} × {len(moves)}",
                         fix="draw it with draw_noise for this batch and these steps")
    if conditioning is None:
        conditioning = step_conditioning(model, schedule, steps)
    elif len(conditioning) != len(moves):
        raise InputError(f"conditioning for {len(conditioning)} steps, the run has "
                         f"{len(moves)}", fix="compute it with step_conditioning for these steps")
    parts = min(threads, B) if dev.type == "cpu" else 1
    if parts == 1:
        return _denoise(model, schedule, link_latent, link_mask, object_tokens, noise, moves,
                        conditioning, eta, scale)
    cuts = [round(B * k / parts) for k in range(parts + 1)]
    rows = [slice(a, b) for a, b in zip(cuts[:-1], cuts[1:])]

    def part(r: slice) -> torch.Tensor:
        with torch.no_grad():                  # grad mode is per thread
            return _denoise(model, schedule, link_latent[r], link_mask[r],
                            None if object_tokens is None else object_tokens[r],
                            noise.rows(r), moves, conditioning, eta, scale)

    return torch.cat(side_by_side(part, rows, parts))


def side_by_side(fn: Callable[[T], R], items: list[T], threads: int) -> list[R]:
    """``fn`` over ``items`` (results in their order), ``threads`` at a time, each call in its
    own Python thread on one torch intra-op thread (the caller's count restored after); one
    thread or one item: a plain loop. Grad mode is per thread — ``fn`` sets its own."""
    if threads <= 1 or len(items) <= 1:
        return [fn(i) for i in items]
    with torch_threads(1), ThreadPoolExecutor(min(threads, len(items))) as pool:
        return list(pool.map(fn, items))


def _denoise(model: SomoDenoiser, schedule: DDPMSchedule, link_latent: torch.Tensor,
             link_mask: torch.Tensor, object_tokens: torch.Tensor | None, noise: DDIMNoise,
             moves: list[tuple[int, int]], steps: list[StepConditioning], eta: float,
             scale: float) -> torch.Tensor:
    """The DDIM loop of :func:`sample_ddim` with its noise and step modulations computed
    beforehand → (B, L, 6) p^(0). What else does not change over the steps — the object
    context, the link context — is computed before the loop."""
    B = link_mask.shape[0]
    links = model.link_context(link_latent, link_mask)
    context = None if object_tokens is None else guidance_context(model, object_tokens)
    valid = link_mask[..., None].to(link_latent.dtype) if links.padded else None
    x = noise.x_T if valid is None else noise.x_T * valid
    for (t, t_prev), zi, step in zip(moves, noise.z, steps):
        out = model.predict(x, links, step, context)
        if context is not None:
            out = combine(out[:B], out[B:], scale)
        x = schedule.ddim_step(x, schedule.epsilon(out, x, t), t, t_prev, eta, noise=zi)
        if valid is not None:
            x = x * valid
    return x
