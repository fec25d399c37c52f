"""The study's own folder (``design.dir``, default ``artifacts/design/``): the variants' hand
folders and a project view in which they are hands like any other.

Layout::

    hands/<base>__<name>/    the variants (``hands variant`` folders: URDF + meshes + hand.yaml)
    hands.zarr, hands.parquet  the project's hands (copied from its hands store as they are),
                             the base hand when the store lacks it, and the variants
    prior/<hand>.zarr        the prior path: the project's prior stores copied, the new hands'
                             sampled with the project's prior parameters
    embed/hands/, embed/objects/   link and object tokens: the project's copied, the new hands'
                             encoded with the project's encoder and parameters
    train/, evaluate/        the fine-tuned model and its evaluation
    table.csv                the table (schemas/design.py); design.json: what ran, how long

Nothing outside this folder is written: the project's stores are read (and copied when the
copy here records another key), so the main pipeline's artifacts and ``dvc repro`` are not
affected. Every store is written atomically; reruns recompute only what changed (copies are
keyed by their stores' own keys, priors by configuration hash, embeddings by cache key).
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import torch

from pipeline.core.atomic import atomic_path
from pipeline.core.errors import InputError
from pipeline.hands.model import HandModel, load_hand
from pipeline.hands.prior import PriorConfig
from pipeline.hands.prior_store import (
    config_dict,
    config_hash,
    existing_hash,
    write_prior,
)
from pipeline.hands.record import compute_hand_record
from pipeline.hands.store import open_hands_store, read_hand, write_hands
from pipeline.hands.urdf import parse_urdf
from pipeline.hands.variant_folder import write_variant
from pipeline.hands.variants import VariantEdits, make_variant
from pipeline.shape.checkpoint import load_encoder
from pipeline.shape.embedding_store import (
    embed_hand,
    hand_embedding_path,
    object_embedding_path,
    prune,
)
from pipeline.store.cache_keys import stored_key

VARIANT_SEPARATOR = "__"


@dataclass(frozen=True)
class StudyPaths:
    """Where everything of a study lives under ``root`` (``design.dir``)."""

    root: Path

    @property
    def hands_dir(self) -> Path:
        return self.root / "hands"

    @property
    def hands_store(self) -> Path:
        return self.root / "hands.zarr"

    @property
    def manifest(self) -> Path:
        return self.root / "hands.parquet"

    @property
    def prior_dir(self) -> Path:
        return self.root / "prior"

    @property
    def embed_dir(self) -> Path:
        return self.root / "embed"

    @property
    def train_dir(self) -> Path:
        return self.root / "train"

    @property
    def evaluate_dir(self) -> Path:
        return self.root / "evaluate"

    @property
    def table(self) -> Path:
        return self.root / "table.csv"

    @property
    def summary(self) -> Path:
        return self.root / "design.json"


def variant_name(base: str, name: str) -> str:
    """The hand name of variant ``name`` of ``base``: ``<base>__<name>``."""
    return f"{base}{VARIANT_SEPARATOR}{name}"


def write_variants(base: HandModel, variants: dict[str, VariantEdits], paths: StudyPaths, *,
                   parent_label: str) -> dict[str, Path]:
    """Write every variant of ``base`` (name → edits) to ``hands/<base>__<name>/``; folders of
    variants no longer listed are removed. Returns hand name → folder."""
    full = parse_urdf(base.source.urdf_path)
    out: dict[str, Path] = {}
    for name, edits in variants.items():
        hand = variant_name(base.name, name)
        v = make_variant(base, full, edits)
        write_variant(base, v, paths.hands_dir / hand, overwrite=True, parent_label=parent_label)
        out[hand] = paths.hands_dir / hand
    if paths.hands_dir.is_dir():
        for d in paths.hands_dir.iterdir():
            if d.is_dir() and d.name not in out and not d.name.startswith("."):
                shutil.rmtree(d)
    return out


def build_study_store(main_store: Path, new: dict[str, Path], paths: StudyPaths, *,
                      n_points: int, seed: int, project_root: Path) -> dict[str, HandModel]:
    """The study's hands store: every hand of ``main_store`` as stored, then the ``new`` hands
    (name → folder) computed like the ``hands`` stage does. A new hand that the main store
    already holds with the same content is taken from it; with other content it is an
    InputError. Returns the new hands' models."""
    names = open_hands_store(main_store)
    kept = [read_hand(main_store, n) for n in names]
    records, models = [], {}
    for name, folder in new.items():
        hand = load_hand(folder, name)
        models[name] = hand
        if name in names:
            if read_hand(main_store, name).attrs["content_hash"] != hand.content_hash:
                raise InputError(f"the hands store holds another hand named {name!r}",
                                 path=folder, fix="give the design's base hand a folder of "
                                                  "another name, or rebuild the hands store")
            continue
        records.append(compute_hand_record(hand, n_points=n_points, seed=seed))
    write_hands(records, paths.hands_store, paths.manifest, project_root=project_root,
                keep=kept)
    return models


def _copy_store(src: Path, dst: Path, key: str) -> bool:
    """Copy the Zarr store ``src`` to ``dst`` (atomic) unless ``dst`` records the same ``key``
    attribute value. Returns True when it copied."""
    want = stored_key(src, key)
    if want is not None and stored_key(dst, key) == want:
        return False
    with atomic_path(dst) as tmp:
        shutil.copytree(src, tmp)
    return True


def study_priors(main_prior: Path, paths: StudyPaths, new: list[str], *, n: int, chunk: int,
                 cfg: PriorConfig, seed: int, device: torch.device) -> dict[str, float]:
    """``prior/``: the main prior stores of the store's other hands copied, the ``new`` hands
    sampled (skipped when up to date). Returns seconds per hand sampled."""
    names = open_hands_store(paths.hands_store)
    paths.prior_dir.mkdir(parents=True, exist_ok=True)
    seconds = {}
    for h in names:
        dst = paths.prior_dir / f"{h}.zarr"
        if h not in new:
            src = main_prior / f"{h}.zarr"
            if not src.exists():
                raise InputError(f"hand {h!r} has no prior store", path=src,
                                 fix="run `somo-data prior` (dvc repro) first")
            _copy_store(src, dst, "config_hash")
            continue
        sh = read_hand(paths.hands_store, h)
        conf = config_dict(cfg, n, seed)
        if existing_hash(dst) != config_hash(sh, conf):
            seconds[h] = write_prior(sh, dst, n=n, chunk=chunk, cfg=cfg, seed=seed,
                                     device=device, progress=False)
    for p in paths.prior_dir.glob("*.zarr"):
        if p.stem not in names:
            shutil.rmtree(p)
    return seconds


def study_embeddings(main_embed: Path, paths: StudyPaths, new: list[str], objects: list[str],
                     *, checkpoint: Path, link_cfg: dict, device: torch.device) -> list[str]:
    """``embed/``: the main embedding stores of the objects and of the store's other hands
    copied, the ``new`` hands' link tokens encoded (skipped when up to date). Returns the hands
    encoded."""
    names = open_hands_store(paths.hands_store)
    keep = set()
    for o in objects:
        src, dst = object_embedding_path(main_embed, o), object_embedding_path(paths.embed_dir, o)
        if not src.exists():
            raise InputError(f"object {o!r} has no embedding store", path=src,
                             fix="run `somo-data embed` (dvc repro) first")
        _copy_store(src, dst, "cache_key")
        keep.add(dst)
    model = digest = None
    encoded = []
    for h in names:
        dst = hand_embedding_path(paths.embed_dir, h)
        keep.add(dst)
        if h not in new:
            src = hand_embedding_path(main_embed, h)
            if not src.exists():
                raise InputError(f"hand {h!r} has no embedding store", path=src,
                                 fix="run `somo-data embed` (dvc repro) first")
            _copy_store(src, dst, "cache_key")
            continue
        if model is None:
            model, digest = load_encoder(checkpoint)
            model = model.to(device)
        if embed_hand(model, digest, read_hand(paths.hands_store, h), dst, link_cfg):
            encoded.append(h)
    prune(paths.embed_dir / "hands", keep)
    prune(paths.embed_dir / "objects", keep)
    return encoded
