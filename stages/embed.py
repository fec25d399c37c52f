"""``somo-data embed``: the ``embed`` DVC stage — frozen-encoder tokens of every link and object.

Reads the hands store (each link's K points, link frame) and the objects store (surface samples,
object frame), encodes them with the frozen encoder (``embed.checkpoint``: the locally
pretrained one by default, or one written by ``somo-data encoder load``), and writes one store per
hand and per object (``schemas/embeddings.py``). Each store is keyed by (input arrays, encoder
digest, parameters): an unchanged one is skipped, so adding a hand embeds only that hand and a
new encoder re-embeds everything. Partial views (``embed.partial_views`` one-side 50 % clouds per
object, seeded per object) are stored beside the full-cloud tokens.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from pathlib import Path
from typing import Annotated

import numpy as np
import typer
import zarr

from pipeline.shape.embedding import (
    POOLS,
    link_tokens,
    object_tokens,
    partial_cloud,
    partial_directions,
)
from pipeline.shape.checkpoint import load_encoder
from pipeline.core.errors import ParamsError
from pipeline.hands.store import open_hands_store, read_hand
from pipeline.objects.store import open_objects_store, read_object
from pipeline.core.params import option_or_param, param, resolve_path
from pipeline.store.zarr_groups import read_single_group, write_single_group
from schemas.embeddings import HAND_EMBEDDING, OBJECT_EMBEDDING
from stages.common import context, echo, pick_device, reports_errors, require_in_stores


def array_hash(*arrays: np.ndarray) -> str:
    """sha256 over dtype, shape and bytes of each array."""
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def cache_key(input_hash: str, digest: str, cfg: dict, version: int) -> str:
    blob = json.dumps({"input": input_hash, "encoder": digest, "config": cfg,
                       "schema": version}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


def stored_key(path: Path) -> str | None:
    try:
        return dict(zarr.open_group(str(path), mode="r").attrs).get("cache_key")
    except Exception:  # missing or unreadable: recompute
        return None


def read_hand_embedding(path: Path):
    """One hand's link tokens, validated (``schemas/embeddings.py``)."""
    return read_single_group(path, HAND_EMBEDDING, what="hand embedding",
                             fix="run `somo-data embed`")


def read_object_embedding(path: Path):
    """One object's patch tokens (+ partial views), validated."""
    return read_single_group(path, OBJECT_EMBEDDING, what="object embedding",
                             fix="run `somo-data embed`")


def _object_path(out: Path, object_id: str) -> Path:
    return out / "objects" / f"{object_id}.zarr"


def _prune(folder: Path, keep: set[Path]) -> None:
    if not folder.is_dir():
        return
    for p in folder.rglob("*.zarr"):
        if p not in keep and p.is_dir():
            shutil.rmtree(p)


@reports_errors
def embed(hand: Annotated[list[str] | None, typer.Option(
              help="only these hands (repeatable) [default: every hand]")] = None,
          object_id: Annotated[list[str] | None, typer.Option(
              "--object", help="only these objects, object ids as in artifacts/objects.parquet (repeatable)")] = None,
          checkpoint: Annotated[Path | None, typer.Option(
              help="encoder checkpoint [params: embed.checkpoint]")] = None,
          partial_views: Annotated[int | None, typer.Option(
              help="one-side partial views per object [params: embed.partial_views]")] = None,
          out: Annotated[Path | None, typer.Option(help="[params: embed.dir]")] = None,
          device: Annotated[str | None, typer.Option(
              help="auto | cpu | cuda [params: embed.device]")] = None,
          force: Annotated[bool, typer.Option(help="recompute even if up to date")] = False,
          ) -> None:
    """The ``embed`` stage: link tokens per hand, patch tokens per object (cached)."""
    root, params = context()
    hands_store = param(params, "hands.store", Path, root=root)
    objects_store = param(params, "objects.store", Path, root=root)
    ckpt = resolve_path(checkpoint, params, "embed.checkpoint", root)
    out_d = resolve_path(out, params, "embed.dir", root)
    seed = param(params, "seed", int, root=root)
    cfg_links = {"link_tokens": param(params, "embed.link_tokens", int, root=root),
                 "link_pool": param(params, "embed.link_pool", str, root=root), "seed": seed}
    n_views = option_or_param(partial_views, params, "embed.partial_views", int, root=root)
    cfg_obj = {"object_points": param(params, "embed.object_points", int, root=root),
               "object_tokens": param(params, "embed.object_tokens", int, root=root),
               "partial_views": n_views,
               "partial_keep": param(params, "embed.partial_keep", float, root=root),
               "seed": seed}
    if cfg_links["link_pool"] not in POOLS:
        raise ParamsError(f"embed.link_pool must be one of {POOLS}", path=root / "params.yaml",
                          fix="use mean or single")
    for k in ("link_tokens", "object_points", "object_tokens"):
        v = cfg_links.get(k, cfg_obj.get(k))
        if v < 1:
            raise ParamsError(f"embed.{k} must be >= 1, got {v}", path=root / "params.yaml",
                              fix="give a positive count")
    if n_views < 0 or not 0.0 < cfg_obj["partial_keep"] < 1.0:
        raise ParamsError("embed.partial_views must be >= 0 and embed.partial_keep in (0, 1)",
                          path=root / "params.yaml", fix="e.g. partial_views: 4, partial_keep: 0.5")
    dev = pick_device(device or param(params, "embed.device", str, root=root))
    model, digest = load_encoder(ckpt)
    model = model.to(dev)
    enc_cfg = model.config.to_dict()

    hand_names = open_hands_store(hands_store)
    object_ids = open_objects_store(objects_store)
    require_in_stores(hand, hand_names, hands_store, object_id, object_ids, objects_store)
    if not hand and not object_id:  # full run: remove embeddings of hands/objects that are gone
        _prune(out_d / "hands", {out_d / "hands" / f"{h}.zarr" for h in hand_names})
        _prune(out_d / "objects", {_object_path(out_d, o) for o in object_ids})
    todo_hands = hand or ([] if object_id else hand_names)
    todo_objects = object_id or ([] if hand else object_ids)

    done = skipped = 0
    t0 = time.perf_counter()
    n_links = 0
    for h in todo_hands:
        sh = read_hand(hands_store, h)
        pts = sh.arrays["link_points"]
        ih = array_hash(pts)
        key = cache_key(ih, digest, cfg_links, HAND_EMBEDDING.version)
        path = out_d / "hands" / f"{h}.zarr"
        if not force and stored_key(path) == key:
            skipped += 1
            continue
        tok = link_tokens(model, pts, num_tokens=cfg_links["link_tokens"],
                          pool=cfg_links["link_pool"], seed=seed)
        write_single_group(path, HAND_EMBEDDING,
                           {"link_latent": tok.latent, "link_center": tok.center,
                            "link_scale": tok.scale},
                           {"hand": h, "link_names": list(sh.attrs["link_names"]),
                            "hand_content_hash": sh.attrs["content_hash"],
                            "encoder_digest": digest, "encoder_config": enc_cfg,
                            "config": cfg_links, "input_hash": ih, "cache_key": key})
        done += 1
        n_links += len(pts)
        echo(f"embed hand {h}: {len(pts)} link tokens")
    t_hands = time.perf_counter() - t0
    t1 = time.perf_counter()
    n_obj = 0
    for o in todo_objects:
        so = read_object(objects_store, o)
        surf = so.arrays["surface"]
        ih = array_hash(surf)
        key = cache_key(ih, digest, cfg_obj, OBJECT_EMBEDDING.version)
        path = _object_path(out_d, o)
        if not force and stored_key(path) == key:
            skipped += 1
            continue
        full = object_tokens(model, surf, n_points=cfg_obj["object_points"],
                             num_tokens=cfg_obj["object_tokens"], seed=seed)
        dirs = partial_directions(n_views, seed, o)
        views = [object_tokens(model, partial_cloud(surf, d, cfg_obj["partial_keep"]),
                               n_points=cfg_obj["object_points"],
                               num_tokens=cfg_obj["object_tokens"], seed=seed) for d in dirs]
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
        }, {"object_id": o, "mesh_hash": so.attrs["mesh_hash"], "encoder_digest": digest,
            "encoder_config": enc_cfg, "config": cfg_obj, "input_hash": ih, "cache_key": key})
        done += 1
        n_obj += 1 + n_views
    t_obj = time.perf_counter() - t1
    rate = []
    if n_links:
        rate.append(f"{n_links / t_hands:.1f} links/s")
    if n_obj:
        rate.append(f"{n_obj / t_obj:.1f} object clouds/s")
    echo(f"embed: {done} computed, {skipped} up to date (encoder {digest[:12]}, {dev}"
         + (f"; {', '.join(rate)}" if rate else "") + ")")
