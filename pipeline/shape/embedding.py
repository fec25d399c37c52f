"""Shape tokens from the frozen encoder: one token per link, P patch tokens per object.

SOMO §3.2 (``../shared/reference/somo_paper.md``): each link's K surface points (with normals)
are normalised to the unit ball and encoded to a **single** latent token; the object's cloud is
normalised to an object-centric frame (centre c_O, scale s_O) and encoded to **P patch tokens**;
s_O (and c_O) are kept so absolute size and position can be restored downstream. The latent
posterior mean is used (deterministic; the decoder is never run).

How the single link token is formed is not stated by the paper: ``pool="mean"`` encodes M
queries and averages their latent means; ``pool="single"`` encodes with M = 1 (the first point
as the only FPS query). Links stay in their own link frame (the tokens are pose-aware); objects
in their object frame. All functions are deterministic for a given seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from pipeline.core.seeding import keyed_seed
from pipeline.shape.encoder import ShapeVAE, select_queries
from pipeline.shape.frames import to_unit_ball, unit_ball_frame

POOLS = ("mean", "single")


@dataclass(frozen=True)
class LinkTokens:
    """latent: (L, C) float32; center: (L, 3) float64 link frame, m; scale: (L,) float64 m
    (the unit-ball frame of each link's points)."""

    latent: np.ndarray
    center: np.ndarray
    scale: np.ndarray


@dataclass(frozen=True)
class ObjectTokens:
    """tokens: (P, C) float32 latent means; xyz: (P, 3) float32 the patch queries' positions,
    unit-ball frame; center: (3,) float64 c_O, object frame, m; scale: float s_O, m."""

    tokens: np.ndarray
    xyz: np.ndarray
    center: np.ndarray
    scale: float


def _device(model: ShapeVAE) -> torch.device:
    return next(model.parameters()).device


@torch.no_grad()
def link_tokens(model: ShapeVAE, link_points: np.ndarray, *, num_tokens: int = 64,
                pool: str = "mean", seed: int = 0) -> LinkTokens:
    """link_points: (L, K, 6) xyz (m, link frame) + unit normals → one latent per link."""
    if pool not in POOLS:
        raise ValueError(f"pool must be one of {POOLS}, got {pool!r}")
    frames = [unit_ball_frame(p[:, :3]) for p in link_points]
    x = np.stack([to_unit_ball(p, c, s) for p, (c, s) in zip(link_points, frames)])
    m = 1 if pool == "single" else num_tokens
    post = model.encode(torch.from_numpy(x).to(_device(model)), num_tokens=m, seed=seed)
    latent = post.mode().mean(dim=1).cpu().numpy().astype(np.float32)
    return LinkTokens(latent, np.stack([c for c, _ in frames]),
                      np.array([s for _, s in frames], dtype=np.float64))


def subsample(points: np.ndarray, n: int, seed: int) -> np.ndarray:
    """n rows of ``points`` (S, 6), without replacement when S ≥ n, seeded."""
    rng = np.random.default_rng(seed)
    return points[rng.choice(len(points), n, replace=len(points) < n)]


@torch.no_grad()
def object_tokens(model: ShapeVAE, surface: np.ndarray, *, n_points: int = 2048,
                  num_tokens: int = 64, seed: int = 0) -> ObjectTokens:
    """surface: (S, 6) xyz (m, object frame) + unit normals → P = ``num_tokens`` patch tokens.

    The object-centric frame is computed from the given cloud (for a partial view: from the
    visible half, as a robot would have to).
    """
    pts = subsample(surface, n_points, seed)
    c, s = unit_ball_frame(pts[:, :3])
    x = torch.from_numpy(to_unit_ball(pts, c, s))[None].to(_device(model))
    q = select_queries(x, num_tokens, seed=seed)
    post = model.encode_with_queries(x, q)
    return ObjectTokens(post.mode()[0].cpu().numpy().astype(np.float32),
                        q[0, :, :3].cpu().numpy().astype(np.float32), c, s)


def partial_directions(n: int, seed: int, key: str) -> np.ndarray:
    """(n, 3) unit directions, uniform on the sphere, seeded by (seed, key) — e.g. key = the
    object id, so each object gets its own views and adding objects changes no other's."""
    rng = np.random.default_rng(keyed_seed(seed, key))
    d = rng.normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def partial_cloud(surface: np.ndarray, direction: np.ndarray, keep: float = 0.5) -> np.ndarray:
    """One-side partial view: the ``keep`` fraction of ``surface`` (S, 6) lowest along
    ``direction`` (3,) — the half-space beyond the plane through that quantile is removed."""
    s = surface[:, :3] @ np.asarray(direction, dtype=surface.dtype)
    return surface[s <= np.quantile(s, keep)]
