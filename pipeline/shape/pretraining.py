"""Self-supervised pretraining of the shape VAE (encoder + SDF decoder) on a mesh corpus.

The released TripoSG weights cannot be downloaded here, so the default pipeline trains a small
encoder of the same architecture as a shape VAE: the encoder sees N surface points with
normals, the decoder predicts the truncated signed distance at query points, plus a small KL
term (``../shared/reference/shape_encoder.md`` §4). Everything is in the unit-ball frame
(``pipeline/shape/frames.py``); distances are in unit-ball units.

Per step, each shape of the batch gets a random rotation (Haar on SO(3)), a random scale, point
jitter and, for objects only, with probability ``partial_fraction`` a half-space crop of its
*input* cloud (the SDF target stays the whole shape: partial views must encode to the same
shape). The number of input points N and of latent tokens M vary between steps so one encoder
serves 512-point link clouds and larger object clouds, with few or many tokens.

Loss: L1 between the decoder's raw head and ``clamp(sdf, ±t) / t`` (t = ``truncation``), plus
``kl_weight`` × KL; a fresh model's posterior starts narrow (``init_logvar``). Plus
``contrastive_weight`` × InfoNCE between the token-pooled latent means of two independent point
subsets of each shape (the second one uncropped): the pooled token is what ``embed`` stores for
a link, and without this term a short CPU run did *worse* than a frozen random encoder with a
trained decoder (held-out IoU 0.246 vs 0.432 at 1200 steps; with it, 0.389 vs 0.298 at 300
steps on a small corpus — measured). Metrics: occupancy IoU (sdf < 0 = inside) on uniform and on near-surface
query points, and the mean absolute SDF error within the truncation band.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Protocol as TypingProtocol

import numpy as np
import torch

from pipeline.shape.embedding import partial_cloud
from pipeline.shape.encoder import EncoderConfig, ShapeVAE

UNIFORM, NEAR, SURFACE = 0, 1, 2   # query kinds of a corpus record


class ShapeSample(TypingProtocol):
    """What the trainer reads from a corpus record (``pipeline/shape_corpus.ShapeRecord``)."""

    kind: str                 # "link" | "object"
    surface: np.ndarray       # (S, 6) float32, unit-ball frame, unit normals
    queries: np.ndarray       # (Q, 3) float32, unit-ball frame
    sdf: np.ndarray           # (Q,) float32, outside positive, unit-ball units
    query_kind: np.ndarray    # (Q,) int8


@dataclass(frozen=True)
class PretrainConfig:
    """Optimisation and augmentation settings (every field is under ``encoder.pretrain`` in
    params.yaml)."""

    steps: int = 800
    batch: int = 8
    lr: float = 1e-3                     # AdamW peak learning rate
    warmup: int = 50                     # linear warm-up steps, then cosine to lr_final
    lr_final: float = 1e-4
    encoder_lr_scale: float = 1.0        # encoder + quant learning rate = lr x this
    weight_decay: float = 0.0
    grad_clip: float = 1.0
    kl_weight: float = 1e-4
    init_logvar: float = -6.0            # initial log-variance bias of a fresh model (see below)
    truncation: float = 0.1              # unit-ball units
    queries: int = 1024                  # SDF queries per shape per step
    point_counts: tuple[int, ...] = (512, 1024, 2048)   # input N, one drawn per step
    token_counts: tuple[int, ...] = (64, 128, 256)      # latent M, one drawn per step
    scale_range: tuple[float, float] = (0.75, 1.0)
    jitter: float = 0.003                # std of the Gaussian noise on input xyz
    partial_fraction: float = 0.2        # objects whose input cloud is half-space cropped
    contrastive_weight: float = 0.1      # InfoNCE between pooled tokens of two views of a shape
    contrastive_temperature: float = 0.1
    freeze_encoder: bool = False         # baseline: train the decoder on a random encoder
    seed: int = 0

    def to_dict(self) -> dict:
        d = asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    @classmethod
    def from_dict(cls, d: dict) -> PretrainConfig:
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown pretraining keys {sorted(unknown)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


@dataclass
class PretrainHistory:
    """Loss curve (one entry per step) and wall time."""

    loss: list[float] = field(default_factory=list)
    sdf: list[float] = field(default_factory=list)
    kl: list[float] = field(default_factory=list)
    seconds: float = 0.0


def random_rotations(n: int, generator: torch.Generator) -> torch.Tensor:
    """(n, 3, 3) rotations, uniform on SO(3) (normalised Gaussian quaternions)."""
    q = torch.randn(n, 4, generator=generator)
    q = q / q.norm(dim=1, keepdim=True)
    w, x, y, z = q.unbind(1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], dim=1).view(n, 3, 3)


def _batch(records: Sequence[ShapeSample], cfg: PretrainConfig, gen: torch.Generator,
           rng: np.random.Generator
           ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, int, torch.Tensor]:
    """One augmented batch: points (B, N, 6), queries (B, Q, 3), target (B, Q), M, and a second
    view (B, N, 6) of each shape: other surface points of the whole shape, same pose."""
    n = cfg.point_counts[int(rng.integers(len(cfg.point_counts)))]
    m = cfg.token_counts[int(rng.integers(len(cfg.token_counts)))]
    pick = rng.integers(len(records), size=cfg.batch)
    pts, qs, ts, second = [], [], [], []
    for i in pick:
        r = records[int(i)]
        surf = r.surface
        second.append(surf[rng.choice(len(surf), n, replace=len(surf) < n)])
        if r.kind == "object" and rng.random() < cfg.partial_fraction:
            d = rng.normal(size=3)
            surf = partial_cloud(surf, d / np.linalg.norm(d))
        pts.append(surf[rng.choice(len(surf), n, replace=len(surf) < n)])
        j = rng.choice(len(r.queries), cfg.queries, replace=len(r.queries) < cfg.queries)
        qs.append(r.queries[j])
        ts.append(r.sdf[j])
    q = torch.from_numpy(np.stack(qs)).float()
    t = torch.from_numpy(np.stack(ts)).float()
    R = random_rotations(cfg.batch, gen)
    s = torch.empty(cfg.batch, 1, 1).uniform_(*cfg.scale_range, generator=gen)

    def pose(cloud: list[np.ndarray]) -> torch.Tensor:
        p = torch.from_numpy(np.stack(cloud)).float()
        xyz = (p[..., :3] @ R.transpose(1, 2)) * s
        xyz = xyz + cfg.jitter * torch.randn(xyz.shape, generator=gen)
        return torch.cat([xyz, p[..., 3:] @ R.transpose(1, 2)], dim=-1)

    q = (q @ R.transpose(1, 2)) * s
    t = t * s[..., 0]
    return pose(pts), q, t, m, pose(second)


def info_nce(a: torch.Tensor, b: torch.Tensor, temperature: float) -> torch.Tensor:
    """Symmetric InfoNCE between pooled tokens of two views: a, b (B, C); row i of a and b are
    the same shape, the other rows its negatives."""
    a = torch.nn.functional.normalize(a, dim=-1)
    b = torch.nn.functional.normalize(b, dim=-1)
    logits = a @ b.T / temperature
    labels = torch.arange(len(a), device=a.device)
    return 0.5 * (torch.nn.functional.cross_entropy(logits, labels)
                  + torch.nn.functional.cross_entropy(logits.T, labels))


def sdf_target(sdf: torch.Tensor, truncation: float) -> torch.Tensor:
    """Truncated, rescaled SDF: clamp(sdf, ±t) / t ∈ [−1, 1]."""
    return sdf.clamp(-truncation, truncation) / truncation


def _lr(step: int, cfg: PretrainConfig) -> float:
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    u = (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup)
    return cfg.lr_final + 0.5 * (cfg.lr - cfg.lr_final) * (1 + math.cos(math.pi * min(1.0, u)))


def pretrain(records: Sequence[ShapeSample], enc_cfg: EncoderConfig, cfg: PretrainConfig, *,
             device: torch.device | None = None,
             progress: Callable[[int, float], None] | None = None,
             model: ShapeVAE | None = None) -> tuple[ShapeVAE, PretrainHistory]:
    """Train a ShapeVAE on ``records``; returns the model (eval mode, CPU) and its history.

    ``progress(step, loss)`` is called after every step. Deterministic for a given seed,
    corpus, device and thread count.
    """
    if not records:
        raise ValueError("the pretraining corpus is empty")
    device = device or torch.device("cpu")
    torch.manual_seed(cfg.seed)
    if model is None:
        model = ShapeVAE(enc_cfg, decoder=True)
        # Start with a narrow posterior (std e^-3): at PyTorch's default init the sample noise
        # (std ~1) drowns the latents and a CPU-length run learns little (held-out IoU 0.01
        # vs 0.27 after 200 steps on the default corpus, measured).
        with torch.no_grad():
            model.quant.bias[enc_cfg.latent_channels:] = cfg.init_logvar
    model = model.to(device).train()
    if cfg.freeze_encoder:
        model.encoder.requires_grad_(False)
        model.quant.requires_grad_(False)
    params = [p for p in model.parameters() if p.requires_grad]
    enc_ids = {id(p) for m in (model.encoder, model.quant) for p in m.parameters()}
    groups = [{"params": [p for p in params if id(p) in enc_ids], "scale": cfg.encoder_lr_scale},
              {"params": [p for p in params if id(p) not in enc_ids], "scale": 1.0}]
    opt = torch.optim.AdamW([g for g in groups if g["params"]], lr=cfg.lr,
                            weight_decay=cfg.weight_decay)
    gen = torch.Generator().manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    hist = PretrainHistory()
    t0 = time.perf_counter()
    for step in range(cfg.steps):
        for g in opt.param_groups:
            g["lr"] = _lr(step, cfg) * g["scale"]
        p, q, t, m, p2 = _batch(records, cfg, gen, rng)
        p, q, t = p.to(device), q.to(device), t.to(device)
        post = model.encode(p, num_tokens=m, seed=int(rng.integers(2**31)), generator=gen)
        z = post.sample(gen) if device.type == "cpu" else post.sample()
        pred = model.query_sdf(model.decode_context(z), q)
        l_sdf = (pred - sdf_target(t, cfg.truncation)).abs().mean()
        l_kl = post.kl().mean()
        loss = l_sdf + cfg.kl_weight * l_kl
        if cfg.contrastive_weight > 0 and not cfg.freeze_encoder:
            other = model.encode(p2.to(device), num_tokens=m, seed=int(rng.integers(2**31)),
                                 generator=gen)
            loss = loss + cfg.contrastive_weight * info_nce(
                post.mean.mean(dim=1), other.mean.mean(dim=1), cfg.contrastive_temperature)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        opt.step()
        hist.loss.append(float(loss.detach()))
        hist.sdf.append(float(l_sdf.detach()))
        hist.kl.append(float(l_kl.detach()))
        if progress is not None:
            progress(step, hist.loss[-1])
    hist.seconds = time.perf_counter() - t0
    return model.cpu().eval(), hist


@torch.no_grad()
def reconstruction_metrics(model: ShapeVAE, records: Sequence[ShapeSample], *,
                           n_points: int = 2048, num_tokens: int = 256, truncation: float = 0.1,
                           seed: int = 0, batch: int = 8) -> dict[str, float]:
    """Held-out reconstruction quality with the deterministic encoding (posterior mean).

    Returns means over shapes: ``iou_uniform`` (occupancy IoU on the uniform queries),
    ``iou_near`` (on the near-surface queries), ``sdf_l1`` (mean |predicted − true| SDF over
    uniform + near queries whose true |sdf| < truncation, unit-ball units) and ``n_shapes``.
    """
    model.eval()
    rng = np.random.default_rng(seed)
    ious_u, ious_n, l1s = [], [], []
    for start in range(0, len(records), batch):
        chunk = records[start:start + batch]
        pts = np.stack([r.surface[rng.choice(len(r.surface), n_points,
                                              replace=len(r.surface) < n_points)]
                        for r in chunk])
        post = model.encode(torch.from_numpy(pts).float(), num_tokens=num_tokens, seed=seed)
        ctx = model.decode_context(post.mode())
        for i, r in enumerate(chunk):
            pred = model.query_sdf(ctx[i:i + 1], torch.from_numpy(r.queries).float()[None])[0]
            pred = pred.numpy() * truncation      # back to unit-ball units (inside the band)
            gt = r.sdf
            for kind, out in ((UNIFORM, ious_u), (NEAR, ious_n)):
                sel = r.query_kind == kind
                a, b = pred[sel] < 0, gt[sel] < 0
                union = np.logical_or(a, b).sum()
                out.append(float(np.logical_and(a, b).sum() / union) if union else 1.0)
            band = (r.query_kind != SURFACE) & (np.abs(gt) < truncation)
            if band.any():
                l1s.append(float(np.abs(np.clip(pred[band], -truncation, truncation)
                                        - gt[band]).mean()))
    return {"iou_uniform": float(np.mean(ious_u)), "iou_near": float(np.mean(ious_n)),
            "sdf_l1": float(np.mean(l1s)) if l1s else float("nan"), "n_shapes": len(records)}
