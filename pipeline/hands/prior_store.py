"""The prior store: ``<prior.dir>/<hand>.zarr`` (schema ``schemas/prior.py``), N morphology-prior
samples of one hand — link poses ``(N, L, 6)`` ``[t (3) m, axis-angle (3) rad]`` in the root frame
and joints ``(N, J)`` — written in chunks by :func:`write_prior`, keyed by a configuration hash
(hand kinematics + parameters + seed + the code that samples), read by :func:`read_prior`."""

from __future__ import annotations

import hashlib
import json
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch
import zarr
from tqdm import tqdm

from pipeline.core.atomic import atomic_path
from pipeline.core.seeding import keyed_seed
from pipeline.geometry import rotations
from pipeline.hands import kinematics
from pipeline.hands import prior as prior_lib
from pipeline.hands.kinematics import HandKinematics
from pipeline.hands.prior import PriorConfig, sample_prior
from pipeline.hands.store import StoredHand
from pipeline.store.cache_keys import stored_key
from pipeline.store.zarr_groups import open_zarr_group, raw_chunk_writer
from schemas.core import validate_group
from schemas.prior import PRIOR_STORE


def _code_hash() -> str:
    """Fingerprint of the code that computes a prior: a change to it invalidates every prior."""
    h = hashlib.sha256()
    for mod in (kinematics, prior_lib, rotations, sys.modules[__name__]):
        h.update(Path(mod.__file__).read_bytes())
    return h.hexdigest()


def config_dict(cfg: PriorConfig, n: int, seed: int) -> dict:
    """What a prior store was made with (stored, and hashed into its key)."""
    return {"alpha_low": cfg.alpha_low, "alpha_high": cfg.alpha_high, "sigma": cfg.sigma,
            "root_rotation": cfg.root_rotation, "n": n, "seed": seed}


def config_hash(hand: StoredHand, cfg: dict) -> str:
    """Key of one hand's prior: the hand's kinematics as stored, the parameters, the code."""
    spec = hand.kinematic_spec()
    blob = json.dumps({"hand": hand.attrs["content_hash"], "urdf": spec.urdf,
                       "joints": list(spec.joint_names), "links": list(spec.token_links),
                       "mimic": spec.mimic, "lower": spec.lower.tolist(),
                       "upper": spec.upper.tolist(), "cfg": cfg,
                       "schema": PRIOR_STORE.version, "code": _code_hash()}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


def existing_hash(path: Path) -> str | None:
    """The configuration hash a prior store records (None: missing or unreadable)."""
    return stored_key(path, "config_hash")


def write_prior(hand: StoredHand, path: Path, *, n: int, chunk: int, cfg: PriorConfig, seed: int,
                device: torch.device, progress: bool = True) -> float:
    """Sample ``n`` prior configurations of ``hand`` into ``path``; returns seconds spent."""
    kin = HandKinematics(hand.kinematic_spec(), device=device)
    L, J = len(kin.spec.token_links), kin.spec.n_joints
    conf = config_dict(cfg, n, seed)
    # one generator per hand, seeded from (seed, hand name): hands are independent of each other
    gen = torch.Generator().manual_seed(keyed_seed(seed, hand.name, bits=63))
    t0 = time.perf_counter()
    with atomic_path(path) as tmp:
        g = zarr.open_group(str(tmp), mode="w")
        c = max(1, min(chunk, n))
        # Uncompressed: random poses compress to 0.91–0.97 of their size (zstd/lz4, measured)
        # at 2–5× the write time.
        poses = g.create_array("poses", shape=(n, L, 6), dtype="float32", chunks=(c, L, 6),
                               compressors=None)
        qs = g.create_array("q", shape=(n, J), dtype="float32", chunks=(c, J), compressors=None)
        bar = tqdm(total=n, desc=f"prior {hand.name}", unit="sample", unit_scale=True,
                   leave=False, disable=not progress)

        raw_p, raw_q = raw_chunk_writer(poses), raw_chunk_writer(qs)

        def store(start: int, p: np.ndarray, q: np.ndarray) -> None:
            if len(p) == c and raw_p is not None and raw_q is not None:
                raw_p(start // c, p)   # whole chunk: its bytes go straight to the store
                raw_q(start // c, q)
            else:
                poses[start:start + len(p)] = p
                qs[start:start + len(q)] = q

        # write chunk i in a thread while chunk i+1 is computed (file I/O releases the GIL)
        with ThreadPoolExecutor(max_workers=1) as pool:
            pending = None
            for start in range(0, n, c):
                m = min(c, n - start)
                p, q = sample_prior(kin, m, cfg, gen)
                p_np = p.cpu().numpy().astype(np.float32, copy=False)
                q_np = q.cpu().numpy().astype(np.float32, copy=False)
                if pending is not None:
                    pending.result()
                pending = pool.submit(store, start, p_np, q_np)
                bar.update(m)
            if pending is not None:
                pending.result()
        bar.close()
        attrs = {"schema": PRIOR_STORE.kind, "schema_version": PRIOR_STORE.version,
                 "hand": hand.name, "link_names": list(kin.spec.token_links),
                 "joint_names": list(kin.spec.joint_names),
                 "hand_content_hash": hand.attrs["content_hash"], "config": conf,
                 "config_hash": config_hash(hand, conf)}
        g.attrs.update(attrs)
        validate_group({"poses": poses, "q": qs}, attrs, PRIOR_STORE, path=path)
    return time.perf_counter() - t0


def read_prior(path: Path) -> tuple[np.ndarray, np.ndarray, dict]:
    """(poses (N, L, 6), q (N, J), attrs) of one prior store, validated."""
    g = open_zarr_group(path, what="prior store", fix="run `somo-data prior`")
    arrays = {k: g[k] for k in g.array_keys()}
    attrs = dict(g.attrs)
    validate_group(arrays, attrs, PRIOR_STORE, path=path)
    return arrays["poses"][...], arrays["q"][...], attrs
