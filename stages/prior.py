"""``somo-data prior``: the ``prior`` DVC stage — morphology-prior samples per hand.

Reads the hands store, writes ``<prior.dir>/<hand>.zarr`` (schema ``schemas/prior.py``). A hand
whose store already holds the same configuration hash (hand content + parameters + seed) is
skipped, so adding one hand to ``data/hands/`` computes only that hand's prior.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import sys
import time
import zlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Annotated, Optional

import numpy as np
import torch
import typer
import zarr
from tqdm import tqdm

from pipeline.core.atomic import atomic_path
from pipeline.core.errors import ParamsError, SchemaError
from pipeline.hands.store import StoredHand, open_hands_store, read_hand
from pipeline.hands.kinematics import HandKinematics
from pipeline.core.params import option_or_param, param, resolve_path
from pipeline.hands.prior import PriorConfig, sample_prior
from pipeline.store.zarr_groups import open_zarr_group, raw_chunk_writer
from schemas.core import validate_group
from schemas.prior import PRIOR_STORE
from stages.common import context, echo, pick_device, reports_errors, stderr_is_tty


def _code_hash() -> str:
    """Fingerprint of the code that computes a prior: a change to it invalidates every prior."""
    from pipeline.hands import kinematics
    from pipeline.hands import prior as prior_lib
    from pipeline.geometry import rotations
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
    try:
        g = zarr.open_group(str(path), mode="r")
        return dict(g.attrs).get("config_hash")
    except Exception:  # missing or unreadable: recompute
        return None


def write_prior(hand: StoredHand, path: Path, *, n: int, chunk: int, cfg: PriorConfig, seed: int,
                device: torch.device, progress: bool = True) -> float:
    """Sample ``n`` prior configurations of ``hand`` into ``path``; returns seconds spent."""
    kin = HandKinematics(hand.kinematic_spec(), device=device)
    L, J = len(kin.spec.token_links), kin.spec.n_joints
    conf = config_dict(cfg, n, seed)
    # one generator per hand, seeded from (seed, hand name): hands are independent of each other
    gen = torch.Generator().manual_seed((seed * 1_000_003 + zlib.crc32(hand.name.encode()))
                                        % 2**63)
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


@reports_errors
def prior(hand: Annotated[Optional[list[str]], typer.Option(
              help="only these hands (repeatable) [default: every hand in the store]")] = None,
          n: Annotated[Optional[int], typer.Option(help="samples per hand [params: prior.n]")]
          = None,
          seed: Annotated[Optional[int], typer.Option(help="[params: seed]")] = None,
          store: Annotated[Optional[Path], typer.Option(
              help="hands store [params: hands.store]")] = None,
          out: Annotated[Optional[Path], typer.Option(
              help="output folder, <hand>.zarr each [params: prior.dir]")] = None,
          device: Annotated[Optional[str], typer.Option(
              help="auto | cpu | cuda [params: prior.device]")] = None,
          force: Annotated[bool, typer.Option(help="recompute even if up to date")] = False,
          ) -> None:
    """The ``prior`` stage: FK samples of each hand's configuration space (no grasp labels)."""
    root, params = context()
    store_p = resolve_path(store, params, "hands.store", root)
    out_d = resolve_path(out, params, "prior.dir", root)
    n_ = option_or_param(n, params, "prior.n", int, root=root)
    seed_ = option_or_param(seed, params, "seed", int, root=root)
    if n_ < 1:
        raise ParamsError(f"n must be >= 1, got {n_}", fix="pass a positive --n")
    try:
        cfg = PriorConfig(param(params, "prior.alpha_low", float, root=root),
                          param(params, "prior.alpha_high", float, root=root),
                          param(params, "prior.sigma", float, root=root),
                          param(params, "prior.root_rotation", str, root=root))
    except ValueError as e:
        raise ParamsError(str(e), path=root / "params.yaml", fix="correct the prior.* values") \
            from None
    chunk = param(params, "prior.chunk", int, root=root)
    dev = pick_device(device or param(params, "prior.device", str, root=root))
    names = open_hands_store(store_p)
    chosen = hand or names
    for h in chosen:
        if h not in names:
            raise SchemaError(f"hand {h!r} is not in the hands store (it has {names})",
                              path=store_p, fix="add its folder to data/hands/ and run "
                                                "`somo-data hands build`")
    out_d.mkdir(parents=True, exist_ok=True)
    if not hand:  # full run: remove priors of hands that are gone
        for p in out_d.glob("*.zarr"):
            if p.stem not in names:
                shutil.rmtree(p)
    for h in chosen:
        sh = read_hand(store_p, h)
        conf = config_dict(cfg, n_, seed_)
        path = out_d / f"{h}.zarr"
        if not force and existing_hash(path) == config_hash(sh, conf):
            echo(f"prior {h}: up to date")
            continue
        secs = write_prior(sh, path, n=n_, chunk=chunk, cfg=cfg, seed=seed_, device=dev,
                           progress=stderr_is_tty())
        echo(f"prior {h}: {n_} samples in {secs:.2f} s ({n_ / secs:,.0f} samples/s, {dev})")
