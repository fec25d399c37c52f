"""The embedding stores: ``<embed.dir>/hands/<hand>.zarr`` (one frozen-encoder token per link)
and ``<embed.dir>/objects/<id>.zarr`` (patch tokens of the full cloud + one-side partial views),
schemas in ``schemas/embeddings.py``. Each store is keyed by (input arrays, encoder digest,
parameters): :func:`embed_hand` / :func:`embed_object` skip a store whose key is unchanged, so
adding a hand embeds only that hand and a new encoder re-embeds everything."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.hands.store import StoredHand
from pipeline.objects.store import StoredObject
from pipeline.shape.embedding import (
    link_tokens,
    object_tokens,
    partial_cloud,
    partial_directions,
)
from pipeline.shape.encoder import ShapeVAE
from pipeline.store.cache_keys import array_hash, cache_key, stored_key
from pipeline.store.zarr_groups import (
    StoredGroup,
    read_single_group,
    write_single_group,
)
from schemas.embeddings import HAND_EMBEDDING, OBJECT_EMBEDDING


def hand_embedding_path(folder: Path, hand: str) -> Path:
    return Path(folder) / "hands" / f"{hand}.zarr"


def object_embedding_path(folder: Path, object_id: str) -> Path:
    return Path(folder) / "objects" / f"{object_id}.zarr"


def read_hand_embedding(path: Path) -> StoredGroup:
    """One hand's link tokens, validated: ``link_latent (L, C)``, ``link_center (L, 3)``,
    ``link_scale (L,)``; attrs ``link_names``, ``encoder_digest``, …"""
    return read_single_group(path, HAND_EMBEDDING, what="hand embedding",
                             fix="run `somo-data embed`")


def read_object_embedding(path: Path) -> StoredGroup:
    """One object's patch tokens (+ partial views), validated: ``tokens (P, C)``, ``token_xyz
    (P, 3)`` object frame, ``center (3,)`` m and ``scale (1,)`` m (c_O, s_O), ``partial_*``."""
    return read_single_group(path, OBJECT_EMBEDDING, what="object embedding",
                             fix="run `somo-data embed`")


def embed_hand(model: ShapeVAE, digest: str, sh: StoredHand, path: Path, cfg: dict[str, Any],
               *, force: bool = False) -> bool:
    """Write the link tokens of ``sh`` to ``path`` unless its key is unchanged.

    ``cfg``: ``link_tokens`` (M queries per link), ``link_pool`` (mean | single), ``seed``.
    Returns True when it computed (False: up to date)."""
    pts = sh.arrays["link_points"]
    ih = array_hash(pts)
    key = cache_key(ih, digest, cfg, HAND_EMBEDDING.version)
    if not force and stored_key(path) == key:
        return False
    tok = link_tokens(model, pts, num_tokens=cfg["link_tokens"], pool=cfg["link_pool"],
                      seed=cfg["seed"])
    write_single_group(path, HAND_EMBEDDING,
                       {"link_latent": tok.latent, "link_center": tok.center,
                        "link_scale": tok.scale},
                       {"hand": sh.name, "link_names": list(sh.attrs["link_names"]),
                        "hand_content_hash": sh.attrs["content_hash"],
                        "encoder_digest": digest, "encoder_config": model.config.to_dict(),
                        "config": cfg, "input_hash": ih, "cache_key": key})
    return True


def embed_object(model: ShapeVAE, digest: str, so: StoredObject, object_id: str, path: Path,
                 cfg: dict[str, Any], *, force: bool = False) -> bool:
    """Write the patch tokens of ``so`` (full cloud + ``partial_views`` one-side views) to
    ``path`` unless its key is unchanged.

    ``cfg``: ``object_points`` (N), ``object_tokens`` (P), ``partial_views``, ``partial_keep``,
    ``object_subsets`` (S seeded point subsets of the whole surface, seeds seed + 1 … seed + S),
    ``seed``. Returns True when it computed."""
    surf = so.arrays["surface"]
    ih = array_hash(surf)
    key = cache_key(ih, digest, cfg, OBJECT_EMBEDDING.version)
    if not force and stored_key(path) == key:
        return False
    full = object_tokens(model, surf, n_points=cfg["object_points"],
                         num_tokens=cfg["object_tokens"], seed=cfg["seed"])
    dirs = partial_directions(cfg["partial_views"], cfg["seed"], object_id)
    views = [object_tokens(model, partial_cloud(surf, d, cfg["partial_keep"]),
                           n_points=cfg["object_points"], num_tokens=cfg["object_tokens"],
                           seed=cfg["seed"]) for d in dirs]
    subsets = [object_tokens(model, surf, n_points=cfg["object_points"],
                             num_tokens=cfg["object_tokens"], seed=cfg["seed"] + 1 + k)
               for k in range(cfg["object_subsets"])]
    P, C = full.tokens.shape
    write_single_group(path, OBJECT_EMBEDDING, {
        "tokens": full.tokens, "token_xyz": full.xyz,
        "center": np.asarray(full.center, np.float64),
        "scale": np.array([full.scale], np.float64),
        "partial_tokens": np.stack([v.tokens for v in views]) if views
        else np.zeros((0, P, C), np.float32),
        "partial_xyz": np.stack([v.xyz for v in views]) if views
        else np.zeros((0, P, 3), np.float32),
        "partial_direction": dirs.astype(np.float64),
        "partial_center": np.stack([v.center for v in views]) if views
        else np.zeros((0, 3)),
        "partial_scale": np.array([v.scale for v in views], np.float64),
        "subset_tokens": np.stack([v.tokens for v in subsets]) if subsets
        else np.zeros((0, P, C), np.float32),
        "subset_center": np.stack([v.center for v in subsets]) if subsets
        else np.zeros((0, 3)),
        "subset_scale": np.array([v.scale for v in subsets], np.float64),
    }, {"object_id": object_id, "mesh_hash": so.attrs["mesh_hash"], "encoder_digest": digest,
        "encoder_config": model.config.to_dict(), "config": cfg, "input_hash": ih,
        "cache_key": key})
    return True


def prune(folder: Path, keep: set[Path]) -> None:
    """Remove the ``*.zarr`` stores under ``folder`` that are not in ``keep``."""
    if not folder.is_dir():
        return
    for p in folder.rglob("*.zarr"):
        if p not in keep and p.is_dir():
            shutil.rmtree(p)
