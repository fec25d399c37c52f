"""SOMO's training examples, built from artifacts (never from raw files).

Two paths (SOMO §3.3):

- **GT path** — every ``stable`` row of a filter output whose hand is not annotation-free and
  whose object is a training object. FK of the grasp as stored (``q`` with mimic joints as stored,
  root pose) gives every token link's pose in the object frame, kept metric: translation ``t``
  (m) and axis-angle ``r`` (rad, angle in [0, π]).
- **Prior path** — the ``prior`` stage's FK samples of the hands in ``prior_hands``: link poses in
  the hand's root frame, the root at the origin with a random orientation; object tokens zeroed,
  cross-attention skipped.

Normalisation (SOMO Eq. 1), the same for every hand: ``p = [(t − c_O) / s_O, r / π]`` — the
object's unit-ball centre and radius of the point set the example is conditioned on (the embed
stage stores one per token set: the full cloud and each seeded subset), and the axis-angle
divided by π so that both halves of a pose token lie in about [−1, 1] (``ROTATION_SCALE``).
The prior has no object: its root sits at the origin (c = 0) and its translations are divided
by a **reference scale** ``s_ref`` = the median s_O of the training objects (so a prior hand
has the size, in model units, that a GT hand has around a typical training object).

Object tokens per example: one of the object's stored token sets (the full cloud or one of the
``embed.object_subsets`` seeded subsets — SOMO draws 512 new points per iteration; with a frozen
encoder that is a draw among cached sets), each ``(P, 64)`` with s_O concatenated → ``(P, 65)``.
Robot tokens: each link's frozen-encoder latent from the embed hand store.

Batches mix hands: poses are padded to the longest hand of the batch with a validity mask.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import torch

from pipeline.core.errors import InputError, SchemaError
from pipeline.geometry.rotations import pose_to_vec
from pipeline.grasps.splits import ObjectSplit
from pipeline.grasps.store import read_grasp_union, read_grasps
from pipeline.grasps.table import pose_matrices, q_matrix
from pipeline.hands.kinematics import HandKinematics
from pipeline.hands.prior_store import read_prior
from pipeline.hands.store import read_hand, require_hands
from pipeline.shape.embedding_store import (
    hand_embedding_path,
    object_embedding_path,
    read_hand_embedding,
    read_object_embedding,
)

ROTATION_SCALE = math.pi        # r̃ = r / π: an axis-angle of angle π becomes a unit vector
GT, PRIOR = 0, 1                # example paths


@dataclass(frozen=True)
class HandTokens:
    """One hand's robot tokens: ``latent`` (L, C) link latents in the hands store's link order,
    from the encoder of ``encoder_digest``."""

    name: str
    link_names: tuple[str, ...]
    latent: np.ndarray
    encoder_digest: str = ""


@dataclass(frozen=True)
class ObjectTokenSets:
    """One object's conditioning token sets (A = 1 full cloud + S seeded subsets):
    ``tokens`` (A, P, C), ``center`` (A, 3) m object frame, ``scale`` (A,) m; and its
    one-side partial views (V): ``partial_tokens`` (V, P, C), ``partial_center`` (V, 3),
    ``partial_scale`` (V,)."""

    object_id: str
    tokens: np.ndarray
    center: np.ndarray
    scale: np.ndarray
    partial_tokens: np.ndarray
    partial_center: np.ndarray
    partial_scale: np.ndarray
    encoder_digest: str = ""


def read_hand_tokens(embed_dir: Path, hand: str, link_names: list[str]) -> HandTokens:
    """The embed stage's link latents of ``hand``, checked against the hands store's links."""
    path = hand_embedding_path(embed_dir, hand)
    g = read_hand_embedding(path)
    if list(g.attrs["link_names"]) != list(link_names):
        raise SchemaError(f"hand {hand!r}: the embedding's links differ from the hands store's",
                          path=path, fix="rerun `somo-data embed`")
    return HandTokens(hand, tuple(link_names), np.asarray(g.arrays["link_latent"], np.float32),
                      g.attrs["encoder_digest"])


def read_object_token_sets(embed_dir: Path, object_id: str) -> ObjectTokenSets:
    """The full-cloud tokens and the seeded subsets' tokens of one object."""
    path = object_embedding_path(embed_dir, object_id)
    if not path.exists():
        raise InputError(f"object {object_id!r} has no embedding store", path=path,
                         fix="run `somo-data embed` (every object of the objects store)")
    g = read_object_embedding(path)
    a = g.arrays
    tokens = np.concatenate([a["tokens"][None], a["subset_tokens"]]).astype(np.float32)
    center = np.concatenate([a["center"][None], a["subset_center"]]).astype(np.float64)
    scale = np.concatenate([a["scale"], a["subset_scale"]]).astype(np.float64)
    return ObjectTokenSets(object_id, tokens, center, scale,
                           np.asarray(a["partial_tokens"], np.float32),
                           np.asarray(a["partial_center"], np.float64),
                           np.asarray(a["partial_scale"], np.float64), g.attrs["encoder_digest"])


def encoder_digest_of(hands: list[HandTokens], objects: list[ObjectTokenSets]) -> str:
    """The one encoder digest every embedding store shares (SchemaError when they differ)."""
    digests = {t.encoder_digest for t in [*hands, *objects]}
    if len(digests) != 1:
        raise SchemaError(f"the embedding stores come from {len(digests)} different encoders",
                          fix="rerun `somo-data embed` so every hand and object uses one")
    return digests.pop()


def condition_tokens(tokens: np.ndarray, scale: float) -> np.ndarray:
    """(P, C) encoder tokens + s_O (m) concatenated to every token → (P, C + 1) (SOMO §3.2)."""
    return np.concatenate([tokens, np.full((len(tokens), 1), scale, tokens.dtype)], axis=1)


def normalise_poses(t: np.ndarray, r: np.ndarray, center: np.ndarray, scale: np.ndarray
                    ) -> np.ndarray:
    """Metric link poses → model units. t, r: (..., L, 3) m / rad; center (..., 3) m and scale
    (...,) m broadcast over the links → (..., L, 6) ``[(t − c)/s, r/π]``."""
    tn = (t - center[..., None, :]) / scale[..., None, None]
    return np.concatenate([tn, r / ROTATION_SCALE], axis=-1).astype(np.float32)


def denormalise_poses(p: torch.Tensor, center: torch.Tensor, scale: torch.Tensor
                      ) -> torch.Tensor:
    """Model units → metric: p (B, L, 6), center (B, 3) m, scale (B,) m → (B, L, 6) ``[t (m),
    axis-angle (rad)]`` in the object frame (the inverse of :func:`normalise_poses`)."""
    t = p[..., :3] * scale[:, None, None] + center[:, None, :]
    return torch.cat([t, p[..., 3:] * ROTATION_SCALE], dim=-1)


@dataclass
class TrainingSet:
    """Every training example, metric, with what conditions it.

    GT path (N grasps): ``gt_t``/``gt_r`` (N, Lmax, 3) m / rad object frame, ``gt_mask`` (N,
    Lmax), ``gt_hand`` / ``gt_object`` (N,) indices into ``hands`` / ``objects``. Prior path, per
    hand index: ``prior_poses[h]`` (M_h, L_h, 6) ``[t, r]`` root frame. ``s_ref`` m: the prior's
    reference scale.
    """

    hands: list[HandTokens]
    objects: list[ObjectTokenSets]
    gt_t: np.ndarray
    gt_r: np.ndarray
    gt_mask: np.ndarray
    gt_hand: np.ndarray
    gt_object: np.ndarray
    gt_ids: list[str]
    prior_poses: dict[int, np.ndarray]
    s_ref: float
    annotation_free: tuple[str, ...]
    sources: dict[str, str] = field(default_factory=dict)   # what it was built from: digests

    @property
    def hand_names(self) -> list[str]:
        return [h.name for h in self.hands]

    def counts(self) -> dict[str, dict[str, int]]:
        """Per hand: GT grasps and prior samples."""
        out = {}
        for i, h in enumerate(self.hands):
            out[h.name] = {"gt": int((self.gt_hand == i).sum()),
                           "prior": int(len(self.prior_poses.get(i, ())))}
        return out

    def digest(self) -> str:
        """sha256 of what the examples are (grasp ids, hands, objects, prior sizes, s_ref)."""
        h = hashlib.sha256()
        h.update("\0".join(self.gt_ids).encode())
        h.update(repr((self.hand_names, [o.object_id for o in self.objects],
                       sorted((k, v.shape) for k, v in self.prior_poses.items()),
                       round(self.s_ref, 9), self.annotation_free)).encode())
        for o in self.objects:
            h.update(o.tokens.tobytes())
        for t in self.hands:
            h.update(t.latent.tobytes())
        return h.hexdigest()


def _gt_poses(kin: HandKinematics, table: pa.Table) -> tuple[np.ndarray, np.ndarray]:
    """FK of a hand's grasps as stored → t, r (N, L, 3) object frame (m, rad)."""
    q = torch.as_tensor(q_matrix(table), dtype=torch.float64)
    root = torch.as_tensor(pose_matrices(table), dtype=torch.float64)
    with torch.no_grad():
        v = pose_to_vec(kin.link_poses(q, root, mimic=False)).numpy()      # (N, L, 6)
    return v[..., :3], v[..., 3:]


def build_training_set(*, grasps: Path | list[Path] | None, hands_store: Path, embed_dir: Path,
                       prior_dir: Path, split: ObjectSplit, annotation_free: list[str],
                       prior_hands: list[str] | None) -> TrainingSet:
    """Read the artifacts and assemble :class:`TrainingSet`.

    Args:
        grasps: a filter output (its ``stable`` rows are the GT path), several (their union,
            each grasp once: :func:`pipeline.grasps.store.read_grasp_union`) or None (prior
            only).
        prior_hands: hands whose prior samples join the prior path (None: every hand of the
            hands store); annotation-free hands always do.

    Raises InputError for: an empty set, a hand with neither GT nor prior data, an object
    without an embedding store, an annotation-free or prior hand the hands store lacks.
    """
    store_hands = require_hands(list(annotation_free) + list(prior_hands or []), hands_store)
    prior_set = list(dict.fromkeys((prior_hands if prior_hands is not None else store_hands)
                                   + list(annotation_free)))
    gt_tables: dict[str, pa.Table] = {}
    sources: dict[str, str] = {}
    files = [grasps] if isinstance(grasps, Path) else list(grasps or [])
    if files:
        table, _ = read_grasp_union(files, hands_store)
        if "stable" not in table.column_names:
            bad = next(f for f in files if "stable" not in read_grasps(f)[0].column_names)
            raise InputError("has no `stable` column: the GT path reads a filter output",
                             path=bad, fix="run `somo-data filter` on it first")
        sources["grasps"] = hashlib.sha256(
            "\0".join(table.column("grasp_id").to_pylist()).encode()).hexdigest()
        table = table.filter(table.column("stable"))
        keep = np.isin(table.column("object").to_numpy(zero_copy_only=False),
                       np.array(split.train, dtype=object))
        table = table.filter(pa.array(keep))
        hands_col = table.column("hand").to_numpy(zero_copy_only=False)
        for h in sorted(set(hands_col.tolist()) - set(annotation_free)):
            gt_tables[h] = table.filter(pa.array(hands_col == h))
    names = sorted(set(gt_tables) | set(prior_set))
    if not names:
        raise InputError("no training example: no stable grasp of a supervised hand on a "
                         "training object, and no prior hand", path=files[0] if files else None,
                         fix="check train.eval_objects / train.annotation_free, or run the "
                             "filter on more grasps")
    hands: list[HandTokens] = []
    kins: dict[str, HandKinematics] = {}
    for h in names:
        sh = read_hand(hands_store, h)
        hands.append(read_hand_tokens(embed_dir, h, list(sh.attrs["link_names"])))
        kins[h] = HandKinematics(sh.kinematic_spec(), dtype=torch.float64)
    L_max = max(len(h.link_names) for h in hands)
    objects = [read_object_token_sets(embed_dir, o) for o in split.train]
    if not objects and gt_tables:
        raise InputError("no training object", fix="train.eval_objects holds every object")
    obj_index = {o.object_id: i for i, o in enumerate(objects)}
    ts, rs, masks, hidx, oidx, ids = [], [], [], [], [], []
    for i, h in enumerate(names):
        tab = gt_tables.get(h)
        if tab is None or not tab.num_rows:
            continue
        t, r = _gt_poses(kins[h], tab)
        n, L = t.shape[:2]
        pad = ((0, 0), (0, L_max - L), (0, 0))
        ts.append(np.pad(t, pad))
        rs.append(np.pad(r, pad))
        m = np.zeros((n, L_max), bool)
        m[:, :L] = True
        masks.append(m)
        hidx.append(np.full(n, i))
        oidx.append(np.array([obj_index[o] for o in tab.column("object").to_pylist()]))
        ids += tab.column("grasp_id").to_pylist()
    prior: dict[int, np.ndarray] = {}
    for i, h in enumerate(names):
        if h not in prior_set:
            continue
        path = prior_dir / f"{h}.zarr"
        if not path.exists():
            raise InputError(f"hand {h!r} has no prior store", path=path,
                             fix="run `somo-data prior`")
        poses, _, attrs = read_prior(path)
        if list(attrs["link_names"]) != list(hands[i].link_names):
            raise SchemaError(f"hand {h!r}: the prior's links differ from the hands store's",
                              path=path, fix="rerun `somo-data prior`")
        prior[i] = np.asarray(poses, np.float32)
        sources[f"prior:{h}"] = attrs["config_hash"]
    with_gt = {int(a[0]) for a in hidx}
    for i, h in enumerate(names):
        if i not in with_gt and i not in prior:
            raise InputError(f"hand {h!r} has neither GT grasps nor prior samples",
                             fix="add it to train.prior_hands or give it stable grasps")
    scales = [o.scale[0] for o in objects]
    s_ref = float(np.median(scales)) if scales else 0.05
    sources["encoder_digest"] = encoder_digest_of(hands, objects)
    empty = np.zeros((0, L_max, 3), np.float32)
    return TrainingSet(
        hands=hands, objects=objects,
        gt_t=np.concatenate(ts).astype(np.float32) if ts else empty,
        gt_r=np.concatenate(rs).astype(np.float32) if rs else empty,
        gt_mask=np.concatenate(masks) if masks else np.zeros((0, L_max), bool),
        gt_hand=np.concatenate(hidx) if hidx else np.zeros(0, np.int64),
        gt_object=np.concatenate(oidx) if oidx else np.zeros(0, np.int64),
        gt_ids=ids, prior_poses=prior, s_ref=s_ref, annotation_free=tuple(annotation_free),
        sources=sources)


@dataclass
class Batch:
    """One training batch of B examples, padded to the batch's longest hand (Lb links).

    pose (B, Lb, 6) clean normalised poses · link_latent (B, Lb, C) · link_mask (B, Lb) bool ·
    object_tokens (B, P, C + 1) (zeros where unconditional) · cond (B,) bool (False:
    cross-attention skipped) · path (B,) GT | PRIOR · hand (B,) hand index.
    """

    pose: torch.Tensor
    link_latent: torch.Tensor
    link_mask: torch.Tensor
    object_tokens: torch.Tensor
    cond: torch.Tensor
    path: torch.Tensor
    hand: torch.Tensor


def draw_batch(data: TrainingSet, n_gt: int, n_prior: int, generator: torch.Generator, *,
               p_uncond: float) -> Batch:
    """``n_gt`` GT examples (uniform over grasps; each with one of its object's token sets,
    uniform; the condition dropped with probability ``p_uncond``) and ``n_prior`` prior examples
    (hand uniform among the prior hands, sample uniform). Every draw comes from ``generator``."""
    n_gt = n_gt if len(data.gt_hand) else 0
    prior_hands = sorted(data.prior_poses)
    n_prior = n_prior if prior_hands else 0
    poses, latents, hands, objs, conds, paths = [], [], [], [], [], []
    P, C = data.objects[0].tokens.shape[1:] if data.objects else (1, 64)
    if n_gt:
        idx = torch.randint(len(data.gt_hand), (n_gt,), generator=generator).numpy()
        u = torch.rand(n_gt, generator=generator).numpy()
        drop = torch.rand(n_gt, generator=generator).numpy() < p_uncond
        for k, i in enumerate(idx):
            o = data.objects[data.gt_object[i]]
            a = min(int(u[k] * len(o.scale)), len(o.scale) - 1)
            h = int(data.gt_hand[i])
            L = len(data.hands[h].link_names)
            poses.append(normalise_poses(data.gt_t[i, :L], data.gt_r[i, :L], o.center[a],
                                         np.asarray(o.scale[a])))
            latents.append(data.hands[h].latent)
            hands.append(h)
            objs.append(condition_tokens(o.tokens[a], float(o.scale[a])))
            conds.append(not drop[k])
            paths.append(GT)
    if n_prior:
        hsel = torch.randint(len(prior_hands), (n_prior,), generator=generator).numpy()
        u = torch.rand(n_prior, generator=generator).numpy()
        for k in range(n_prior):
            h = prior_hands[hsel[k]]
            pp = data.prior_poses[h]
            s = pp[min(int(u[k] * len(pp)), len(pp) - 1)]
            poses.append(normalise_poses(s[:, :3], s[:, 3:], np.zeros(3), np.asarray(data.s_ref)))
            latents.append(data.hands[h].latent)
            hands.append(h)
            objs.append(np.zeros((P, C + 1), np.float32))
            conds.append(False)
            paths.append(PRIOR)
    return collate(poses, latents, objs, conds, paths, hands)


def collate(poses: list[np.ndarray], latents: list[np.ndarray], objects: list[np.ndarray],
            conds: list[bool], paths: list[int], hands: list[int]) -> Batch:
    """Pad per-example arrays ((L_i, 6) poses, (L_i, C) latents, (P, C + 1) object tokens) into
    a :class:`Batch`."""
    B = len(poses)
    Lb = max(len(p) for p in poses)
    C = latents[0].shape[1]
    pose = np.zeros((B, Lb, 6), np.float32)
    lat = np.zeros((B, Lb, C), np.float32)
    mask = np.zeros((B, Lb), bool)
    for i, (p, e) in enumerate(zip(poses, latents)):
        pose[i, :len(p)] = p
        lat[i, :len(e)] = e
        mask[i, :len(p)] = True
    return Batch(torch.from_numpy(pose), torch.from_numpy(lat), torch.from_numpy(mask),
                 torch.from_numpy(np.stack(objects).astype(np.float32)),
                 torch.tensor(conds), torch.tensor(paths), torch.tensor(hands))
