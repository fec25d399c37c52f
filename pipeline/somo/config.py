"""Hyper-parameters of the SOMO denoiser and of its diffusion process (SOMO §3.1, §4.1:
``../shared/reference/somo_paper.md``).

Two frozen dataclasses, as in ``pipeline/shape/encoder.py``: :class:`DenoiserConfig` (network
shape, with named :data:`PRESETS`) and :class:`DiffusionConfig` (noise schedule). Both round-trip
through plain dicts (``to_dict`` / ``from_dict``) so a checkpoint can store them as JSON.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

from pipeline.core.errors import InputError


def _positive_int(owner: str, name: str, value: object) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise InputError(f"{owner}.{name} must be a positive integer, got {value!r}",
                         fix=f"set {name} to an integer >= 1")


def _from_dict(cls: type, d: dict) -> object:
    known = {f.name for f in fields(cls)}
    unknown = set(d) - known
    if unknown:
        raise InputError(f"unknown {cls.__name__} keys {sorted(unknown)}",
                         fix=f"use only {sorted(known)}")
    return cls(**d)


FFN_ACTIVATIONS = ("gelu_tanh", "gelu")


@dataclass(frozen=True)
class DenoiserConfig:
    """Shape of :class:`pipeline.somo.denoiser.SomoDenoiser`.

    pose_dim: per-link pose [t (3), axis-angle r (3)] = 6 (the model splits it 3 + 3 into the
    translation and rotation heads); link_latent: width of a link token from the frozen shape
    encoder (its latent channels C = 64, d_vae in the paper); d_link: width of the link
    embedding e_l after the two-layer MLP φ_link; object_latent: width of an object token, the
    encoder's C channels with the object scale s_O appended (64 + 1); width: the transformer
    width d; layers: N_layer blocks; heads: attention heads (width must divide by it);
    mlp_ratio: FFN hidden width / d; time_embed: size of the sinusoidal timestep
    embedding fed to the timestep MLP; ffn_activation: the FFN's nonlinearity, one of
    :data:`FFN_ACTIVATIONS` — ``"gelu_tanh"`` (DiT's tanh approximation; a checkpoint without
    the field was made with it) or ``"gelu"`` (the exact, erf GELU: the same curve to 1e-3, and
    on CPU about 3× faster to evaluate — torch's tanh GELU is its slowest elementwise kernel).
    """

    pose_dim: int = 6
    link_latent: int = 64
    d_link: int = 128
    object_latent: int = 65
    width: int = 384
    layers: int = 8
    heads: int = 6
    mlp_ratio: float = 2.0
    time_embed: int = 256
    ffn_activation: str = "gelu_tanh"

    def __post_init__(self) -> None:
        for name in ("pose_dim", "link_latent", "d_link", "object_latent", "width", "layers",
                     "heads", "time_embed"):
            _positive_int("DenoiserConfig", name, getattr(self, name))
        if self.pose_dim != 6:
            raise InputError(f"DenoiserConfig.pose_dim must be 6 (translation 3 + axis-angle 3),"
                             f" got {self.pose_dim}", fix="set pose_dim to 6")
        if self.width % self.heads:
            raise InputError(f"DenoiserConfig.width {self.width} is not divisible by heads "
                             f"{self.heads}", fix="choose heads that divide width")
        if self.time_embed % 2:
            raise InputError(f"DenoiserConfig.time_embed must be even (sin + cos halves), got "
                             f"{self.time_embed}", fix="set time_embed to an even integer")
        if self.ffn_activation not in FFN_ACTIVATIONS:
            raise InputError(f"DenoiserConfig.ffn_activation {self.ffn_activation!r} is not one "
                             f"of {FFN_ACTIVATIONS}", fix="use gelu or gelu_tanh")
        r = self.mlp_ratio
        if isinstance(r, bool) or not isinstance(r, (int, float)) or not math.isfinite(r) \
                or round(r * self.width) < 1:
            raise InputError(f"DenoiserConfig.mlp_ratio must be a positive number, got {r!r}",
                             fix="set mlp_ratio to e.g. 2 or 4")

    @property
    def ffn_hidden(self) -> int:
        """Hidden width of each block's FFN: round(mlp_ratio · width)."""
        return round(self.mlp_ratio * self.width)

    def to_dict(self) -> dict:
        """All fields as a JSON-ready dict."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> DenoiserConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise InputError."""
        return _from_dict(cls, d)


PRESETS: dict[str, DenoiserConfig] = {
    # SOMO §4.1: 8 layers, d = 384; heads, FFN ratio and timestep-embedding size are not stated
    # (6 heads of 64 as in DiT-S, FFN 2d, 256 frequencies): 25,776,262 trainable parameters vs
    # the paper's 23.80 M (+8 %). The AdaLN-Zero modulations (9d² per layer) are 10.6 M of them.
    "paper": DenoiserConfig(),
    # the CPU default pipeline: 412,230 parameters; one AdamW training step at batch 64 × 25
    # links × 64 object tokens took 0.10–0.19 s on one thread of 2 busy cores (d = 128:
    # 0.27–0.45 s; two threads were several times slower there), so a few thousand steps take
    # a few minutes
    "cpu": DenoiserConfig(width=64, layers=4, heads=2, mlp_ratio=2.0, time_embed=64,
                          ffn_activation="gelu"),
}


def preset(name: str, **overrides) -> DenoiserConfig:
    """A named configuration (``"paper"`` or ``"cpu"``), optionally with fields replaced."""
    if name not in PRESETS:
        raise InputError(f"unknown denoiser preset {name!r}",
                         fix=f"use one of {', '.join(PRESETS)}")
    return replace(PRESETS[name], **overrides)


SCHEDULES = ("linear", "cosine")
PREDICTIONS = ("epsilon", "v", "sample")
LR_SCHEDULES = ("step", "cosine")


@dataclass(frozen=True)
class DiffusionConfig:
    """The DDPM forward process (SOMO Eq. 5, §4.1).

    train_steps: T diffusion steps, indexed 0 … T−1 (step m of the paper is index m − 1);
    beta_start / beta_end: β at the first / last step of the ``"linear"`` schedule (evenly
    spaced, the paper's); ``"cosine"``: ᾱ from Nichol & Dhariwal's cosine with offset
    ``cosine_s`` (β capped at 0.999; beta_start / beta_end unused); prediction: what the
    denoiser predicts — ``"epsilon"`` the added noise ε (the paper's), ``"v"`` the velocity
    v = √ᾱ ε − √(1 − ᾱ) x₀ (Salimans & Ho 2022), ``"sample"`` x₀ itself
    (:mod:`pipeline.somo.schedule` turns each into ε̂ for the sampler).
    """

    train_steps: int = 1000
    beta_start: float = 1e-4
    beta_end: float = 0.02
    schedule: str = "linear"
    prediction: str = "epsilon"
    cosine_s: float = 0.008

    def __post_init__(self) -> None:
        _positive_int("DiffusionConfig", "train_steps", self.train_steps)
        if isinstance(self.cosine_s, bool) or not isinstance(self.cosine_s, (int, float)) \
                or not 0.0 <= self.cosine_s < 1.0:
            raise InputError(f"DiffusionConfig.cosine_s must lie in [0, 1), got "
                             f"{self.cosine_s!r}", fix="use 0.008 (Nichol & Dhariwal)")
        for name in ("beta_start", "beta_end"):
            b = getattr(self, name)
            if isinstance(b, bool) or not isinstance(b, (int, float)) or not 0.0 < b < 1.0:
                raise InputError(f"DiffusionConfig.{name} must lie in (0, 1), got {b!r}",
                                 fix="use e.g. beta_start 1e-4, beta_end 0.02")
        if self.beta_start > self.beta_end:
            raise InputError(f"DiffusionConfig.beta_start {self.beta_start} > beta_end "
                             f"{self.beta_end}", fix="swap them")
        if self.schedule not in SCHEDULES:
            raise InputError(f"DiffusionConfig.schedule {self.schedule!r} is not supported",
                             fix=f"use one of {', '.join(SCHEDULES)}")
        if self.prediction not in PREDICTIONS:
            raise InputError(f"DiffusionConfig.prediction {self.prediction!r} is not supported",
                             fix=f"use one of {', '.join(PREDICTIONS)}")

    def to_dict(self) -> dict:
        """All fields as a JSON-ready dict."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> DiffusionConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise InputError."""
        return _from_dict(cls, d)


@dataclass(frozen=True)
class TrainConfig:
    """How the denoiser is trained (SOMO §3.3, §4.1; ``train.config`` in params.yaml).

    steps: optimiser steps; batch_size: examples per step, ``prior_fraction`` of them from the
    prior path when there are prior hands (the rest GT); prior_weight: λ of
    ``L = L_GT + λ·L_noGT``; p_uncond: probability that a GT example's object condition is
    dropped; lr: Adam learning rate; lr_gamma / lr_epochs: StepLR multiplies the rate by
    ``lr_gamma`` every ``lr_step_size`` steps, or — with ``lr_step_size`` 0 — every
    ``lr_epochs`` passes over the GT examples, the paper's rule, in steps from the data:
    ``lr_epochs · ceil(N_GT / GT per batch)`` (on the paper's extended data, ~358k grasps at 64
    per batch, that is ~112k steps: no decay within its 100k; on the default data's ~80 GT
    grasps it would be every 60 steps, so the default sets a step size); grad_clip:
    gradient-norm clip; lr_schedule: ``"step"`` (that StepLR) or ``"cosine"`` (from ``lr``
    to 0 over the steps after the warm-up); warmup_steps: steps of linear warm-up from
    lr / warmup_steps to lr (0: none; either schedule); min_snr_gamma: γ of min-SNR-γ loss
    weights (Hang et al. 2023; 0: unweighted, the paper's Eq. 6);
    checkpoint_every: steps between resume states; seed: every random draw of the run.
    """

    steps: int = 3000
    batch_size: int = 64
    prior_fraction: float = 0.5
    prior_weight: float = 1.0
    p_uncond: float = 0.1
    lr: float = 1e-4
    lr_gamma: float = 0.8
    lr_epochs: int = 20
    lr_step_size: int = 0
    grad_clip: float = 1.0
    lr_schedule: str = "step"
    warmup_steps: int = 0
    min_snr_gamma: float = 0.0
    checkpoint_every: int = 250
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "lr_epochs", "checkpoint_every"):
            _positive_int("TrainConfig", name, getattr(self, name))
        if self.lr_schedule not in LR_SCHEDULES:
            raise InputError(f"TrainConfig.lr_schedule {self.lr_schedule!r} is not supported",
                             fix=f"use one of {', '.join(LR_SCHEDULES)}")
        if isinstance(self.warmup_steps, bool) or not isinstance(self.warmup_steps, int) \
                or not 0 <= self.warmup_steps < self.steps:
            raise InputError(f"TrainConfig.warmup_steps must be an integer in [0, steps), got "
                             f"{self.warmup_steps!r}", fix="use e.g. 500, or 0 for none")
        g = self.min_snr_gamma
        if isinstance(g, bool) or not isinstance(g, (int, float)) or not g >= 0 \
                or not math.isfinite(g):
            raise InputError(f"TrainConfig.min_snr_gamma must be a finite number >= 0, got "
                             f"{g!r}", fix="use 5 (Hang et al.), or 0 for unweighted")
        if not isinstance(self.lr_step_size, int) or self.lr_step_size < 0:
            raise InputError(f"TrainConfig.lr_step_size must be an integer >= 0, got "
                             f"{self.lr_step_size!r}", fix="0 = from lr_epochs, else steps")
        for name, lo, hi in (("prior_fraction", 0.0, 1.0), ("p_uncond", 0.0, 1.0),
                             ("lr_gamma", 0.0, 1.0)):
            v = getattr(self, name)
            if not lo <= v <= hi:
                raise InputError(f"TrainConfig.{name} must lie in [{lo}, {hi}], got {v!r}",
                                 fix=f"set {name} between {lo} and {hi}")
        for name in ("prior_weight", "lr", "grad_clip"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0) or (name != "prior_weight" and v == 0):
                raise InputError(f"TrainConfig.{name} must be a finite number > 0 (>= 0 for "
                                 f"prior_weight), got {v!r}", fix=f"set a valid {name}")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class SampleConfig:
    """How grasps are sampled (``sample`` in params.yaml): S DDIM ``steps`` with ``eta``,
    classifier-free ``guidance`` scale s (Eq. 8), examples per denoiser batch, and ``threads``:
    on CPU each batch is cut into this many parts denoised side by side, one torch thread each
    (:func:`pipeline.somo.guidance.sample_ddim`; 0 = torch's thread count, the cores)."""

    steps: int = 100
    eta: float = 1.0
    guidance: float = 1.25
    batch_size: int = 256
    threads: int = 0

    def __post_init__(self) -> None:
        _positive_int("SampleConfig", "steps", self.steps)
        _positive_int("SampleConfig", "batch_size", self.batch_size)
        t = self.threads
        if isinstance(t, bool) or not isinstance(t, int) or t < 0:
            raise InputError(f"SampleConfig.threads must be an integer >= 0, got {t!r}",
                             fix="use 0 (the cores) or the number of threads")
        for name in ("eta", "guidance"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise InputError(f"{name} must be a finite number, got {v!r}",
                                 fix="e.g. --guidance 1.25 (the paper), --eta 1.0")
        if self.eta < 0:
            raise InputError(f"eta must be >= 0, got {self.eta}", fix="use 0 (DDIM) to 1")

    def to_dict(self) -> dict:
        return asdict(self)
