"""The DDPM noise schedule (SOMO Eq. 5) and the DDIM update used for sampling (§4.1).

Steps are indexed t = 0 … T−1; β_t is linear in [beta_start, beta_end] (the paper's) or, with
``schedule: cosine``, ᾱ_t = f(t + 1) / f(0) with f(u) = cos²((u/T + s)/(1 + s) · π/2) and
β_t = min(1 − ᾱ_t/ᾱ_{t−1}, 0.999) (Nichol & Dhariwal 2021, Eq. 17); α_t = 1 − β_t,
ᾱ_t = ∏_{j ≤ t} α_j; t = −1 stands for the clean data (ᾱ_{−1} = 1). Coefficients are held in
float64 and cast to the data's dtype / device when applied.

What the denoiser predicts (``prediction``), its training target and the ε̂ the sampler uses:

    epsilon   target ε                              ε̂ = out
    v         target v = √ᾱ_t ε − √(1 − ᾱ_t) x₀      ε̂ = √ᾱ_t out + √(1 − ᾱ_t) x_t
    sample    target x₀                             ε̂ = (x_t − √ᾱ_t out) / √(1 − ᾱ_t)

Each ε̂ is affine in ``out`` with coefficients of t alone, so classifier-free guidance mixes the
outputs before the conversion with the same result as mixing the ε̂ (Eq. 8). Min-SNR-γ loss
weights (Hang et al. 2023) with SNR_t = ᾱ_t / (1 − ᾱ_t): min(SNR, γ) / SNR (epsilon),
min(SNR, γ) / (SNR + 1) (v), min(SNR, γ) (sample) — the same weight on the x₀ error for all three.

DDIM (Song et al. 2021, Eq. 12), from x_t and the predicted noise ε̂:

    x̂_0      = (x_t − √(1 − ᾱ_t) ε̂) / √ᾱ_t
    σ_t      = η · √((1 − ᾱ_prev) / (1 − ᾱ_t)) · √(1 − ᾱ_t / ᾱ_prev)
    x_prev   = √ᾱ_prev x̂_0 + √(1 − ᾱ_prev − σ_t²) ε̂ + σ_t z,   z ~ N(0, I)

η = 0 is deterministic DDIM, η = 1 the DDPM-like ancestral sampler (the paper's setting).

Sampling steps (:meth:`DDPMSchedule.ddim_timesteps`): S steps evenly spaced over the whole
range, ``round(linspace(T − 1, 0, S))`` — the first step is T − 1 (so sampling starts where
x_{T−1} ≈ N(0, I) is true) and the last is 0, followed by the final jump to t_prev = −1. For
S = 100 and T = 1000: 999, 989, 979, …, 10, 0. This differs from diffusers' "leading" (990 … 0)
and "trailing" (999 … 9) spacings only in where the rounding falls.
"""

from __future__ import annotations

import math

import torch

from pipeline.core.errors import InputError
from pipeline.somo.config import DiffusionConfig


def _coefficient(values: torch.Tensor, t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """values: (T,) float64; t: (B,) long → (B, 1, …, 1) broadcastable against ``like``."""
    out = values.to(t.device)[t].to(like.dtype)
    return out.view(-1, *([1] * (like.ndim - 1)))


class DDPMSchedule:
    """β, α, ᾱ of a :class:`DiffusionConfig` (default: the paper's) — each (T,) float64, CPU —
    and the maths on them."""

    def __init__(self, cfg: DiffusionConfig | None = None) -> None:
        cfg = DiffusionConfig() if cfg is None else cfg
        self.cfg = cfg
        if cfg.schedule == "cosine":
            self.betas = cosine_betas(cfg.train_steps, cfg.cosine_s)
        else:
            self.betas = torch.linspace(cfg.beta_start, cfg.beta_end, cfg.train_steps,
                                        dtype=torch.float64)
        self.alphas = 1.0 - self.betas
        self.alphas_cumprod = torch.cumprod(self.alphas, dim=0)

    @property
    def num_steps(self) -> int:
        """T, the number of training diffusion steps."""
        return self.cfg.train_steps

    def _check_t(self, t: torch.Tensor, batch: int) -> None:
        if t.shape != (batch,) or t.dtype not in (torch.int32, torch.int64):
            raise InputError(f"t must be a ({batch},) integer tensor, got {tuple(t.shape)} "
                             f"{t.dtype}", fix="pass one long step index per example")
        if bool(((t < 0) | (t >= self.num_steps)).any()):
            raise InputError(f"diffusion steps must lie in [0, {self.num_steps}), got "
                             f"{t.min().item()} … {t.max().item()}",
                             fix=f"draw t from 0 … {self.num_steps - 1}")

    def q_sample(self, x0: torch.Tensor, t: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """Eq. 5: x_t = √ᾱ_t x0 + √(1 − ᾱ_t) ε.

        x0: (B, …) clean data; t: (B,) long steps in [0, T); noise: ε, same shape as x0 →
        (B, …) x_t, dtype of x0.
        """
        self._check_t(t, x0.shape[0])
        if noise.shape != x0.shape:
            raise InputError(f"noise {tuple(noise.shape)} and x0 {tuple(x0.shape)} differ",
                             fix="draw the noise with torch.randn_like(x0)")
        ab = self.alphas_cumprod
        return _coefficient(ab.sqrt(), t, x0) * x0 + _coefficient((1 - ab).sqrt(), t, x0) * noise

    def snr(self, t: torch.Tensor) -> torch.Tensor:
        """(B,) float64 SNR_t = ᾱ_t / (1 − ᾱ_t) of (B,) long steps."""
        ab = self.alphas_cumprod.to(t.device)[t]
        return ab / (1 - ab)

    def training_target(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor
                        ) -> torch.Tensor:
        """What the denoiser learns to output for x_t = q_sample(x0, t, noise) (module
        docstring): ε, v or x₀. x0, noise: (B, …); t: (B,) long → (B, …), dtype of x0."""
        self._check_t(t, x0.shape[0])
        p = self.cfg.prediction
        if p == "epsilon":
            return noise
        if p == "sample":
            return x0
        ab = self.alphas_cumprod
        return _coefficient(ab.sqrt(), t, x0) * noise - _coefficient((1 - ab).sqrt(), t, x0) * x0

    def loss_weight(self, t: torch.Tensor, gamma: float) -> torch.Tensor:
        """(B,) float64 min-SNR-γ weights of (B,) long steps for this schedule's prediction
        (module docstring); γ = inf gives 1 for ``epsilon``."""
        snr = self.snr(t)
        w = torch.clamp(snr, max=gamma)
        p = self.cfg.prediction
        return w / snr if p == "epsilon" else w / (snr + 1) if p == "v" else w

    def epsilon(self, output: torch.Tensor, x_t: torch.Tensor, t: int) -> torch.Tensor:
        """ε̂ of the denoiser's ``output`` (B, …) for x_t (B, …) at one step t in [0, T)
        (module docstring) → (B, …), dtype of x_t."""
        p = self.cfg.prediction
        if p == "epsilon":
            return output
        ab = self.alphas_cumprod[t].item()
        if p == "v":
            return math.sqrt(ab) * output + math.sqrt(1 - ab) * x_t
        return (x_t - math.sqrt(ab) * output) / math.sqrt(1 - ab)

    def predict_x0(self, x_t: torch.Tensor, eps: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """x̂_0 = (x_t − √(1 − ᾱ_t) ε̂) / √ᾱ_t.

        x_t: (B, …) noisy data; eps: ε̂, same shape; t: (B,) long steps → (B, …) x̂_0.
        """
        self._check_t(t, x_t.shape[0])
        ab = self.alphas_cumprod
        return (x_t - _coefficient((1 - ab).sqrt(), t, x_t) * eps) \
            / _coefficient(ab.sqrt(), t, x_t)

    def ddim_timesteps(self, steps: int) -> torch.Tensor:
        """(steps,) long, strictly decreasing from T − 1 to 0: ``round(linspace(T−1, 0, S))``
        (S = 1 gives [T − 1]). Each step t is followed by the next, the last by t_prev = −1."""
        if isinstance(steps, bool) or not isinstance(steps, int) \
                or not 1 <= steps <= self.num_steps:
            raise InputError(f"DDIM steps must be an integer in [1, {self.num_steps}], got "
                             f"{steps!r}", fix="use e.g. 100 sampling steps")
        return torch.linspace(self.num_steps - 1, 0, steps, dtype=torch.float64).round().long()

    def ddim_sigma(self, t: int, t_prev: int, eta: float = 1.0) -> float:
        """σ_t of the DDIM update t → t_prev (module docstring): 0 for η = 0 or t_prev = −1,
        else > 0 — whether the step draws noise z."""
        check_eta(eta)
        if not (isinstance(t, int) and isinstance(t_prev, int)
                and 0 <= t < self.num_steps and -1 <= t_prev < t):
            raise InputError(f"DDIM step {t!r} → {t_prev!r} is not a step down within "
                             f"[-1, {self.num_steps})",
                             fix="take t and t_prev from ddim_timesteps (t_prev = -1 last)")
        ab_t = self.alphas_cumprod[t].item()
        ab_prev = 1.0 if t_prev < 0 else self.alphas_cumprod[t_prev].item()
        return eta * math.sqrt((1 - ab_prev) / (1 - ab_t)) * math.sqrt(1 - ab_t / ab_prev)

    def ddim_step(self, x_t: torch.Tensor, eps: torch.Tensor, t: int, t_prev: int,
                  eta: float = 1.0, generator: torch.Generator | None = None,
                  noise: torch.Tensor | None = None) -> torch.Tensor:
        """One DDIM update x_t → x_{t_prev} (formulas in the module docstring).

        x_t: (B, …) current sample; eps: (B, …) predicted noise ε̂; t: current step in
        [0, T); t_prev: the step to go to, in [−1, t) (−1 = clean data: ᾱ_prev = 1, σ = 0,
        so the result is x̂_0); eta: η in [0, 1]; generator: for z (on x_t's device);
        noise: (B, …) a z drawn beforehand, used instead of drawing one (when σ > 0) →
        (B, …) x_{t_prev}, dtype of x_t.
        """
        sigma = self.ddim_sigma(t, t_prev, eta)
        if eps.shape != x_t.shape or (noise is not None and noise.shape != x_t.shape):
            raise InputError(f"eps {tuple(eps.shape)} / noise "
                             f"{None if noise is None else tuple(noise.shape)} and x_t "
                             f"{tuple(x_t.shape)} differ",
                             fix="pass the denoiser's prediction for x_t (and z shaped like it)")
        ab_t = self.alphas_cumprod[t].item()
        ab_prev = 1.0 if t_prev < 0 else self.alphas_cumprod[t_prev].item()
        x0 = (x_t - math.sqrt(1 - ab_t) * eps) / math.sqrt(ab_t)
        out = math.sqrt(ab_prev) * x0 + math.sqrt(max(1 - ab_prev - sigma ** 2, 0.0)) * eps
        if sigma > 0:
            z = noise if noise is not None else torch.randn(
                x_t.shape, generator=generator, device=x_t.device, dtype=x_t.dtype)
            out = out + sigma * z
        return out


def cosine_betas(steps: int, s: float = 0.008, max_beta: float = 0.999) -> torch.Tensor:
    """(steps,) float64 β of the cosine schedule: β_t = min(1 − f(t+1)/f(t), max_beta),
    f(u) = cos²((u/T + s)/(1 + s) · π/2), so that ᾱ_t = f(t + 1)/f(0) wherever no β is capped."""
    u = torch.arange(steps + 1, dtype=torch.float64) / steps
    f = torch.cos((u + s) / (1 + s) * math.pi / 2) ** 2
    return torch.clamp(1 - f[1:] / f[:-1], max=max_beta)


def check_eta(eta: float) -> None:
    """Raise InputError unless η is a finite number in [0, 1]."""
    if isinstance(eta, bool) or not isinstance(eta, (int, float)) or not math.isfinite(eta) \
            or not 0.0 <= eta <= 1.0:
        raise InputError(f"DDIM eta must be a number in [0, 1], got {eta!r}",
                         fix="use eta 0 (deterministic) … 1 (the paper's setting)")
