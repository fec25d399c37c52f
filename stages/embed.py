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

import time
from pathlib import Path
from typing import Annotated

import typer

from pipeline.core.devices import pick_device
from pipeline.core.errors import ParamsError
from pipeline.core.params import option_or_param, param, resolve_path
from stages.common import context, echo, reports_errors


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
    """The embed stage (DVC): link tokens per hand, patch tokens per object (cached)."""
    from pipeline.hands.store import read_hand, require_hands
    from pipeline.objects.store import read_object, require_objects
    from pipeline.shape.checkpoint import load_encoder
    from pipeline.shape.embedding import POOLS
    from pipeline.shape.embedding_store import (
        embed_hand,
        embed_object,
        hand_embedding_path,
        object_embedding_path,
        prune,
    )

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
               "object_subsets": param(params, "embed.object_subsets", int, root=root),
               "seed": seed}
    if cfg_links["link_pool"] not in POOLS:
        raise ParamsError(f"embed.link_pool must be one of {POOLS}", path=root / "params.yaml",
                          fix="use mean or single")
    for k in ("link_tokens", "object_points", "object_tokens"):
        v = cfg_links.get(k, cfg_obj.get(k))
        if v < 1:
            raise ParamsError(f"embed.{k} must be >= 1, got {v}", path=root / "params.yaml",
                              fix="give a positive count")
    if cfg_obj["object_subsets"] < 0:
        raise ParamsError("embed.object_subsets must be >= 0", path=root / "params.yaml",
                          fix="e.g. object_subsets: 8")
    if n_views < 0 or not 0.0 < cfg_obj["partial_keep"] < 1.0:
        raise ParamsError("embed.partial_views must be >= 0 and embed.partial_keep in (0, 1)",
                          path=root / "params.yaml", fix="e.g. partial_views: 4, partial_keep: 0.5")
    dev = pick_device(device or param(params, "embed.device", str, root=root))
    model, digest = load_encoder(ckpt)
    model = model.to(dev)

    hand_names = require_hands(hand, hands_store)
    object_ids = require_objects(object_id, objects_store)
    if not hand and not object_id:  # full run: remove embeddings of hands/objects that are gone
        prune(out_d / "hands", {hand_embedding_path(out_d, h) for h in hand_names})
        prune(out_d / "objects", {object_embedding_path(out_d, o) for o in object_ids})
    todo_hands = hand or ([] if object_id else hand_names)
    todo_objects = object_id or ([] if hand else object_ids)

    done = skipped = 0
    t0 = time.perf_counter()
    n_links = 0
    for h in todo_hands:
        sh = read_hand(hands_store, h)
        if not embed_hand(model, digest, sh, hand_embedding_path(out_d, h), cfg_links,
                          force=force):
            skipped += 1
            continue
        done += 1
        n_links += len(sh.arrays["link_points"])
        echo(f"embed hand {h}: {len(sh.arrays['link_points'])} link tokens")
    t_hands = time.perf_counter() - t0
    t1 = time.perf_counter()
    n_obj = 0
    for o in todo_objects:
        so = read_object(objects_store, o)
        if not embed_object(model, digest, so, o, object_embedding_path(out_d, o), cfg_obj,
                            force=force):
            skipped += 1
            continue
        done += 1
        n_obj += 1 + n_views + cfg_obj["object_subsets"]
    t_obj = time.perf_counter() - t1
    rate = []
    if n_links:
        rate.append(f"{n_links / t_hands:.1f} links/s")
    if n_obj:
        rate.append(f"{n_obj / t_obj:.1f} object clouds/s")
    echo(f"embed: {done} computed, {skipped} up to date (encoder {digest[:12]}, {dev}"
         + (f"; {', '.join(rate)}" if rate else "") + ")")
