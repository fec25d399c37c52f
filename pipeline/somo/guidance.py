"""Classifier-free guidance (SOMO Eq. 8) and the guided DDIM sampler (§3.3, §4.1).

    ε̂_cfg = (1 − s) · ε̂_θ(0, p^(m), m) + s · ε̂_θ(V_O, p^(m), m)

The unconditional pass (object tokens zeroed, cross-attention skipped) is the morphology prior;
the conditional pass steers towards the object; s > 1 amplifies the object-specific component.
Both passes run as ONE forward of a 2B batch (B unconditional copies, then B conditional ones).
"""

from __future__ import annotations

import math

import torch

from pipeline.core.errors import InputError
from pipeline.somo.denoiser import LinkContext, ObjectContext, SomoDenoiser
from pipeline.somo.schedule import DDPMSchedule, check_eta


def check_scale(scale: float) -> None:
    """Raise InputError unless the guidance scale s is a finite number."""
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not math.isfinite(scale):
        raise InputError(f"guidance scale must be a finite number, got {scale!r}",
                         fix="use e.g. 1.25 (the paper's setting); 1 = conditional only")


def guided_noise(model: SomoDenoiser, pose: torch.Tensor, link_latent: torch.Tensor,
                 link_mask: torch.Tensor, t: torch.Tensor, object_tokens: torch.Tensor | None,
                 scale: float, *, context: ObjectContext | None = None,
                 links: LinkContext | None = None) -> torch.Tensor:
    """Eq. 8 with one batched forward of 2B examples.

    Args:
        model: the denoiser.
        pose: (B, L, 6) noisy poses; link_latent: (B, L, link_latent); link_mask: (B, L) bool
            True = valid link; t: (B,) long steps.
        object_tokens: (B, P, object_latent) object tokens (s_O appended).
        scale: guidance scale s (finite; 0 = unconditional, 1 = conditional).
        context: :func:`guidance_context` of the object tokens, computed once per sampling run
            (then ``object_tokens`` may be None).
        links: the model's :meth:`~SomoDenoiser.link_context` of the 2B batch (link_latent /
            link_mask repeated twice), computed once per sampling run.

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
        links = model.link_context(link_latent.repeat(2, 1, 1), link_mask.repeat(2, 1))
    eps = model(pose.repeat(2, 1, 1), None, links.link_mask, t.repeat(2), context=context,
                links=links)
    eps_uncond, eps_cond = eps[:B], eps[B:]
    return (1 - scale) * eps_uncond + scale * eps_cond


def guidance_context(model: SomoDenoiser, object_tokens: torch.Tensor) -> ObjectContext:
    """The object context of a guided 2B batch: B unconditional copies (no context), then the
    B conditioned ones. object_tokens: (B, P, object_latent)."""
    B = object_tokens.shape[0]
    cond = torch.arange(2 * B, device=object_tokens.device) >= B      # B False, then B True
    return model.object_context(object_tokens.repeat(2, 1, 1), cond)


@torch.no_grad()
def sample_ddim(model: SomoDenoiser, schedule: DDPMSchedule, link_latent: torch.Tensor,
                link_mask: torch.Tensor, object_tokens: torch.Tensor | None, *,
                steps: int = 100, eta: float = 1.0, scale: float = 1.25,
                generator: torch.Generator | None = None) -> torch.Tensor:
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
            tensors' device).

    Returns:
        (B, L, 6) sampled clean poses p^(0) (normalised object-centric frame); zero at padded
        links (noise is only ever drawn at valid links).
    """
    timesteps = schedule.ddim_timesteps(steps).tolist()
    check_eta(eta)
    check_scale(scale)
    B, L = link_mask.shape
    valid = link_mask[..., None].to(link_latent.dtype)
    x = torch.randn((B, L, model.cfg.pose_dim), generator=generator, device=link_latent.device,
                    dtype=link_latent.dtype) * valid
    if object_tokens is None:
        context, links = None, model.link_context(link_latent, link_mask)
    else:
        context = guidance_context(model, object_tokens)
        links = model.link_context(link_latent.repeat(2, 1, 1), link_mask.repeat(2, 1))
    for i, t in enumerate(timesteps):
        t_prev = timesteps[i + 1] if i + 1 < len(timesteps) else -1
        tt = torch.full((B,), t, dtype=torch.long, device=link_latent.device)
        if object_tokens is None:
            eps = model(x, None, link_mask, tt, links=links)
        else:
            eps = guided_noise(model, x, link_latent, link_mask, tt, None, scale,
                               context=context, links=links)
        x = schedule.ddim_step(x, eps, t, t_prev, eta, generator) * valid
    return x
