"""The TripoSG 3D-VAE architecture: point cloud with normals → 64-channel latent tokens → SDF.

Module tree and parameter names follow TripoSG's ``TripoSGVAEModel`` exactly, so the released
checkpoint's ``encoder.*`` / ``quant.*`` tensors load with ``load_state_dict(strict=True)``
(facts: ``../shared/reference/shape_encoder.md``; the checkpoint itself cannot be downloaded
here, so the layout is checked against the key table on the meta device and round-trips on
checkpoints made locally).

Shapes (B batch, N input points, M latent tokens, Q SDF queries, d width, C = 64 latent channels):

- input ``points``: (B, N, 6) = xyz in the unit-ball frame (``pipeline/shape/frames.py``) + unit
  outward normals;
- queries: ``M`` of the points chosen by farthest-point sampling on a seeded pre-subset of 4·M;
- encoder: ``proj_in([fourier(xyz), n])`` → one cross-attention block (queries attend to all N
  points) → ``layers`` self-attention blocks → ``norm_out`` → ``quant`` → (B, M, 2C) moments;
- posterior: mean (B, M, C), log-variance clamped to [−30, 20];
- decoder (pretraining only): ``post_quant`` → self-attention blocks → each SDF query attends
  to the tokens → (B, Q) **raw head, outside positive** (TripoSG's public output is its negation,
  inside positive; the surface is the 0 level either way).

Attention reproduces TripoSG's head regrouping: in self-attention the concatenated
``[to_q(x), to_k(x), to_v(x)]`` (…, 3d) is split per head into consecutive (Q, K, V) slices of
3·hd; in cross-attention K, V come from ``[to_k(y), to_v(y)]`` split per head into 2·hd. A
plain ``to_q(x).view(B, N, H, hd)`` split would give wrong results with the real weights.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

IN_CHANNELS = 3        # xyz; the normals are 3 extra raw channels after the embedding
NORMAL_CHANNELS = 3
LOGVAR_RANGE = (-30.0, 20.0)


@dataclass(frozen=True)
class EncoderConfig:
    """Hyper-parameters of one TripoSG-architecture VAE (names as in TripoSG's config.json
    where it has them).

    width: encoder width d; heads: attention heads (encoder and decoder); layers: encoder
    self-attention blocks after the cross-attention block; latent_channels: C;
    num_tokens: M used when a caller does not ask for another count; num_points: N surface
    points an input cloud is subsampled to; embed_frequency: Fourier frequencies 2^0..2^(F-1);
    decoder_width / decoder_layers: the SDF decoder (self-attention blocks before its
    cross-attention block).
    """

    width: int = 512
    heads: int = 8
    layers: int = 8
    latent_channels: int = 64
    num_tokens: int = 2048
    num_points: int = 81920
    embed_frequency: int = 8
    embed_include_pi: bool = False
    decoder_width: int = 1024
    decoder_layers: int = 16

    def __post_init__(self) -> None:
        for name in ("width", "heads", "layers", "latent_channels", "num_tokens", "num_points",
                     "embed_frequency", "decoder_width", "decoder_layers"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < (0 if name.endswith("layers") else 1):
                raise ValueError(f"EncoderConfig.{name} must be a positive integer, got {v!r}")
        for w in (self.width, self.decoder_width):
            if w % self.heads:
                raise ValueError(f"width {w} is not divisible by heads {self.heads}")

    @property
    def embed_dim(self) -> int:
        """Channels of the Fourier embedding of xyz: 3 + 2·3·F (51 for F = 8)."""
        return IN_CHANNELS * (1 + 2 * self.embed_frequency)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> EncoderConfig:
        known = {f for f in cls.__dataclass_fields__}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown encoder config keys {sorted(unknown)}")
        return cls(**d)


PRESETS: dict[str, EncoderConfig] = {
    # tests and the CPU default pipeline (encoder + quant: 617,728 parameters)
    "tiny": EncoderConfig(width=128, heads=4, layers=2, num_tokens=256, num_points=2048,
                          decoder_width=128, decoder_layers=2),
    # CPU training when minutes are not the limit (2,257,472 parameters)
    "small": EncoderConfig(width=192, heads=4, layers=4, num_tokens=512, num_points=4096,
                           decoder_width=192, decoder_layers=4),
    # the released TripoSG VAE (encoder + quant: 28,453,504 parameters)
    "triposg": EncoderConfig(),
}


def preset(name: str, **overrides) -> EncoderConfig:
    """A named configuration, optionally with fields replaced."""
    if name not in PRESETS:
        raise KeyError(f"unknown encoder preset {name!r} (known: {', '.join(PRESETS)})")
    return replace(PRESETS[name], **overrides)


class FrequencyEmbedding(nn.Module):
    """xyz (…, 3) → [xyz, sin(x·f), cos(x·f)] (…, 3 + 6F), f = 2^0..2^(F-1), coordinate-major.

    The frequencies are a non-persistent buffer: not part of the state dict (as in TripoSG).
    """

    def __init__(self, num_freqs: int = 8, include_pi: bool = False) -> None:
        super().__init__()
        f = 2.0 ** torch.arange(num_freqs, dtype=torch.float32)
        if include_pi:
            f = f * math.pi
        self.register_buffer("frequencies", f, persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (..., 3) unit-ball coordinates → (..., 3 + 6F) embedding (F = num_freqs)."""
        e = (x[..., :, None] * self.frequencies).flatten(-2)   # index = c·F + k
        return torch.cat([x, e.sin(), e.cos()], dim=-1)


class FP32LayerNorm(nn.LayerNorm):
    """LayerNorm computed in float32 and cast back (TripoSG's block norms)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (..., d) any float dtype → (..., d), same dtype (normalised in float32)."""
        return F.layer_norm(x.float(), self.normalized_shape,
                            None if self.weight is None else self.weight.float(),
                            None if self.bias is None else self.bias.float(),
                            self.eps).to(x.dtype)


class Attention(nn.Module):
    """Multi-head attention with TripoSG's fused-projection head grouping.

    Self-attention: ``x`` (B, N, d) → (B, N, d). Cross-attention (``cross=True``): queries ``x``
    (B, N, d), context ``y`` (B, M, d), normalised by ``norm_cross`` first → (B, N, d).
    """

    def __init__(self, dim: int, heads: int, *, cross: bool = False) -> None:
        super().__init__()
        self.heads, self.head_dim, self.cross = heads, dim // heads, cross
        self.to_q = nn.Linear(dim, dim, bias=False)
        self.to_k = nn.Linear(dim, dim, bias=False)
        self.to_v = nn.Linear(dim, dim, bias=False)
        self.to_out = nn.ModuleList([nn.Linear(dim, dim), nn.Dropout(0.0)])
        if cross:
            self.norm_cross = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor, context: torch.Tensor | None = None) -> torch.Tensor:
        """x: (B, N, d) queries; context: (B, M, d) keys/values (cross-attention only, else
        None) → (B, N, d)."""
        B, N, d = x.shape
        H, hd = self.heads, self.head_dim
        if self.cross:
            if context is None:
                raise ValueError("cross-attention needs a context")
            y = self.norm_cross(context)
            q = self.to_q(x).view(B, N, H, hd)
            kv = torch.cat([self.to_k(y), self.to_v(y)], dim=-1).view(B, y.shape[1], H, 2 * hd)
            k, v = kv.split(hd, dim=-1)
        else:
            qkv = torch.cat([self.to_q(x), self.to_k(x), self.to_v(x)], dim=-1)
            q, k, v = qkv.view(B, N, H, 3 * hd).split(hd, dim=-1)
        out = F.scaled_dot_product_attention(q.transpose(1, 2), k.transpose(1, 2),
                                             v.transpose(1, 2))        # (B, H, N, hd)
        out = out.transpose(1, 2).reshape(B, N, d)                     # heads in head order
        return self.to_out[1](self.to_out[0](out))


class GELUProjection(nn.Module):
    """Linear then exact (erf) GELU; ``proj`` is the checkpoint's ``ff.net.0.proj``."""

    def __init__(self, dim_in: int, dim_out: int) -> None:
        super().__init__()
        self.proj = nn.Linear(dim_in, dim_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (..., dim_in) → (..., dim_out)."""
        return F.gelu(self.proj(x))


class FeedForward(nn.Module):
    """d → 4d → GELU → d (``ff.net.0.proj``, ``ff.net.2``)."""

    def __init__(self, dim: int, mult: int = 4) -> None:
        super().__init__()
        self.net = nn.ModuleList([GELUProjection(dim, mult * dim), nn.Dropout(0.0),
                                  nn.Linear(mult * dim, dim)])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (..., d) → (..., d)."""
        for m in self.net:
            x = m(x)
        return x


class TransformerBlock(nn.Module):
    """Pre-norm block: a self-attention (``norm1``/``attn1``) *or* a cross-attention
    (``norm2``/``attn2``) sub-block, then the feed-forward (``norm3``/``ff``)."""

    def __init__(self, dim: int, heads: int, *, cross: bool) -> None:
        super().__init__()
        self.cross = cross
        if cross:
            self.norm2 = FP32LayerNorm(dim)
            self.attn2 = Attention(dim, heads, cross=True)
        else:
            self.norm1 = FP32LayerNorm(dim)
            self.attn1 = Attention(dim, heads)
        self.norm3 = FP32LayerNorm(dim)
        self.ff = FeedForward(dim)

    def forward(self, x: torch.Tensor, context: torch.Tensor | None = None) -> torch.Tensor:
        """x: (B, N, d); context: (B, M, d) for a cross-attention block, else None →
        (B, N, d)."""
        if self.cross:
            x = x + self.attn2(self.norm2(x), context)
        else:
            x = x + self.attn1(self.norm1(x))
        return x + self.ff(self.norm3(x))


class TripoSGEncoder(nn.Module):
    """points (B, N, 6) and queries (B, M, 6) → features (B, M, width)."""

    def __init__(self, cfg: EncoderConfig) -> None:
        super().__init__()
        self.embedder = FrequencyEmbedding(cfg.embed_frequency, cfg.embed_include_pi)
        self.proj_in = nn.Linear(cfg.embed_dim + NORMAL_CHANNELS, cfg.width)
        self.blocks = nn.ModuleList(
            [TransformerBlock(cfg.width, cfg.heads, cross=True)]
            + [TransformerBlock(cfg.width, cfg.heads, cross=False) for _ in range(cfg.layers)])
        self.norm_out = nn.LayerNorm(cfg.width)

    def _tokens(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj_in(torch.cat([self.embedder(x[..., :3]), x[..., 3:6]], dim=-1))

    def forward(self, points: torch.Tensor, queries: torch.Tensor) -> torch.Tensor:
        """points: (B, N, 6) xyz + normal, unit-ball frame; queries: (B, M, 6) (a subset of the
        points) → (B, M, width) features, one per query."""
        kv = self._tokens(points)
        h = self.blocks[0](self._tokens(queries), kv)
        for blk in self.blocks[1:]:
            h = blk(h)
        return self.norm_out(h)


class TripoSGDecoder(nn.Module):
    """latent features (B, M, decoder_width) and query xyz (B, Q, 3) → raw field (B, Q)."""

    def __init__(self, cfg: EncoderConfig) -> None:
        super().__init__()
        w = cfg.decoder_width
        self.embedder = FrequencyEmbedding(cfg.embed_frequency, cfg.embed_include_pi)
        self.blocks = nn.ModuleList(
            [TransformerBlock(w, cfg.heads, cross=False) for _ in range(cfg.decoder_layers)]
            + [TransformerBlock(w, cfg.heads, cross=True)])
        self.proj_query = nn.Linear(cfg.embed_dim, w)
        self.norm_out = nn.LayerNorm(w)
        self.proj_out = nn.Linear(w, 1)

    def context(self, h: torch.Tensor) -> torch.Tensor:
        """The key/value tokens every query attends to: (B, M, w) → (B, M, w)."""
        for blk in self.blocks[:-1]:
            h = blk(h)
        return h

    def query(self, kv: torch.Tensor, xyz: torch.Tensor) -> torch.Tensor:
        """kv: (B, M, w) from :meth:`context`; xyz: (B, Q, 3) unit-ball query points →
        (B, Q) raw field values (the SDF before truncation)."""
        q = self.blocks[-1](self.proj_query(self.embedder(xyz)), kv)
        return self.proj_out(self.norm_out(q))[..., 0]


@dataclass
class GaussianPosterior:
    """Diagonal Gaussian over latent tokens: mean, logvar (B, M, C)."""

    mean: torch.Tensor
    logvar: torch.Tensor

    @classmethod
    def from_moments(cls, moments: torch.Tensor) -> GaussianPosterior:
        mean, logvar = moments.chunk(2, dim=-1)
        return cls(mean, logvar.clamp(*LOGVAR_RANGE))

    def mode(self) -> torch.Tensor:
        return self.mean

    def sample(self, generator: torch.Generator | None = None) -> torch.Tensor:
        eps = torch.randn(self.mean.shape, generator=generator, device=self.mean.device,
                          dtype=self.mean.dtype)
        return self.mean + torch.exp(0.5 * self.logvar) * eps

    def kl(self) -> torch.Tensor:
        """KL to N(0, I), averaged over tokens and channels: (B,)."""
        return 0.5 * (self.mean.pow(2) + self.logvar.exp() - 1.0 - self.logvar).mean(dim=(1, 2))


def farthest_point_sample(xyz: torch.Tensor, m: int, start: torch.Tensor | None = None
                          ) -> torch.Tensor:
    """Farthest-point sampling: xyz (B, N, 3) → indices (B, m) long.

    Starts at ``start`` (B,) (default: point 0, TripoSG's eval-mode behaviour) and then takes,
    each step, the point farthest from everything chosen so far (first index on ties).
    """
    B, N, _ = xyz.shape
    if m > N:
        raise ValueError(f"cannot choose {m} points out of {N}")
    idx = torch.empty(B, m, dtype=torch.long, device=xyz.device)
    dist = torch.full((B, N), float("inf"), dtype=xyz.dtype, device=xyz.device)
    cur = (torch.zeros(B, dtype=torch.long, device=xyz.device) if start is None
           else start.to(xyz.device, torch.long))
    ar = torch.arange(B, device=xyz.device)
    for i in range(m):
        idx[:, i] = cur
        d = (xyz - xyz[ar, cur][:, None, :]).pow(2).sum(-1)
        dist = torch.minimum(dist, d)
        cur = dist.argmax(dim=1)
    return idx


def select_queries(points: torch.Tensor, num_tokens: int, *, seed: int = 0,
                   generator: torch.Generator | None = None) -> torch.Tensor:
    """TripoSG's query selection: points (B, N, 6) → queries (B, M, 6).

    Draws 4·M point indices with ``np.random.default_rng(seed)`` (with replacement only when
    N < 4·M; the same indices for every batch element), then farthest-point samples M of them.
    With ``generator`` the FPS start is random per shape (training mode); without, it is the
    first point (eval mode: deterministic given the seed).
    """
    B, N, _ = points.shape
    n_pre = 4 * num_tokens
    rng = np.random.default_rng(seed)
    pre = torch.from_numpy(rng.choice(N, n_pre, replace=N < n_pre)).to(points.device)
    sub = points[:, pre]
    start = None
    if generator is not None:
        start = torch.randint(0, n_pre, (B,), generator=generator)
    fps = farthest_point_sample(sub[..., :3], num_tokens, start)
    return torch.gather(sub, 1, fps[..., None].expand(-1, -1, sub.shape[-1]))


class ShapeVAE(nn.Module):
    """Encoder (+ optional decoder) with TripoSG's top-level names: ``encoder``, ``quant``,
    ``post_quant``, ``decoder``. With ``decoder=False`` only ``encoder.*`` and ``quant.*``
    exist (what ``embed`` needs and what ``encoder load`` reads)."""

    def __init__(self, cfg: EncoderConfig, *, decoder: bool = True) -> None:
        super().__init__()
        self.config = cfg
        self.encoder = TripoSGEncoder(cfg)
        self.quant = nn.Linear(cfg.width, 2 * cfg.latent_channels)
        self.has_decoder = decoder
        if decoder:
            self.post_quant = nn.Linear(cfg.latent_channels, cfg.decoder_width)
            self.decoder = TripoSGDecoder(cfg)

    def encode(self, points: torch.Tensor, *, num_tokens: int | None = None, seed: int = 0,
               generator: torch.Generator | None = None) -> GaussianPosterior:
        """points (B, N, 6), unit-ball frame + normals → posterior over (B, M, C) tokens.

        ``generator`` = training mode (random FPS start); None = deterministic.
        """
        if points.ndim != 3 or points.shape[-1] != IN_CHANNELS + NORMAL_CHANNELS:
            raise ValueError(f"points must be (B, N, 6), got {tuple(points.shape)}")
        m = self.config.num_tokens if num_tokens is None else num_tokens
        queries = select_queries(points, m, seed=seed, generator=generator)
        return self.encode_with_queries(points, queries)

    def encode_with_queries(self, points: torch.Tensor, queries: torch.Tensor
                            ) -> GaussianPosterior:
        """points (B, N, 6) and chosen queries (B, M, 6) → posterior over (B, M, C)."""
        return GaussianPosterior.from_moments(self.quant(self.encoder(points, queries)))

    def decode_context(self, latents: torch.Tensor) -> torch.Tensor:
        """latents (B, M, C) → decoder key/value tokens (B, M, decoder_width)."""
        if not self.has_decoder:
            raise RuntimeError("this ShapeVAE was built without its decoder")
        return self.decoder.context(self.post_quant(latents))

    def query_sdf(self, context: torch.Tensor, xyz: torch.Tensor, chunk: int = 50_000
                  ) -> torch.Tensor:
        """Raw field (outside positive) at xyz (B, Q, 3), unit-ball frame → (B, Q)."""
        return torch.cat([self.decoder.query(context, xyz[:, i:i + chunk])
                          for i in range(0, xyz.shape[1], chunk)], dim=1)


def count_parameters(module: nn.Module, prefixes: tuple[str, ...] = ("encoder.", "quant.")) -> int:
    """Parameters whose state-dict names start with one of ``prefixes``."""
    return sum(p.numel() for n, p in module.named_parameters() if n.startswith(prefixes))
