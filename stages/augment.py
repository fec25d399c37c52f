"""``somo-data augment``: the ``augment`` DVC stage — grasps made by optimisation, for any hand.

From scratch (default): ``augment.per_object`` grasps of every hand in the hands store (or
``--hand``) on every object of the objects store (or ``--object``), synthesised by
:func:`pipeline.synthesis.optimize.synthesize` (DexGraspNet/DFC energy, automatic contact
candidates; parameters ``augment.synthesis`` in ``params.yaml``). From seeds (``--from FILE``):
MultiDex-style growth — ``--copies`` perturbed, re-optimised copies of each seed grasp (the
stable rows of a filter output, or every row of a plain grasps file).

Output: one grasps Parquet (``schemas/grasps.py``) with the final energy terms as
``energy_*`` columns and ``source_format`` ``synth`` / ``augment``. Deterministic for a seed:
each (hand, object) pair draws from its own generator, seeded by (seed, hand, object).
The DVC pipeline runs the output through ``filter``; the dataset is the stable subset.
"""

from __future__ import annotations

import hashlib
import multiprocessing as mp
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import torch
import typer
from tqdm import tqdm

from pipeline.core.errors import InputError, ParamsError
from pipeline.synthesis.optimize import SynthesisConfig, augment_from_seeds, synthesize
from pipeline.grasps.table import grasp_table, hand_meta
from pipeline.hands.store import open_hands_store, read_hand
from pipeline.hands.kinematics import HandKinematics
from pipeline.objects.store import open_objects_store, read_object
from pipeline.core.params import option_or_param, param
from schemas.grasps import ENERGY_COLUMN_NAMES, read_grasps, write_grasps
from stages.common import (
    context,
    echo,
    package_version,
    pick_device,
    reports_errors,
    require_in_stores,
    stderr_is_tty,
    user_path,
)
from stages.filter import default_workers, pose_matrices, q_matrix


def load_config(params: dict[str, Any], root: Path) -> SynthesisConfig:
    raw = param(params, "augment.synthesis", dict, root=root)
    names = {f.name: f for f in fields(SynthesisConfig)}
    unknown = sorted(set(raw) - set(names))
    if unknown:
        raise ParamsError(f"unknown augment.synthesis key(s) {unknown}",
                          path=root / "params.yaml",
                          fix="use the fields of SynthesisConfig in pipeline/synthesis/optimize.py")
    try:
        cfg = SynthesisConfig(**{k: type(getattr(SynthesisConfig(), k))(v)
                                 for k, v in raw.items()})
    except (TypeError, ValueError) as e:
        raise ParamsError(f"bad augment.synthesis value ({e})", path=root / "params.yaml",
                          fix="give numbers for every augment.synthesis key") from None
    try:
        cfg.check()
    except InputError as e:
        raise ParamsError(e.what, path=root / "params.yaml", fix=e.fix) from None
    return cfg


def pair_seed(seed: int, hand: str, object_id: str) -> int:
    """A pair's generator seed: independent of which other pairs run (``--hand`` / ``--object``
    give the same grasps as a full run)."""
    d = hashlib.sha256(f"{seed}\0{hand}\0{object_id}".encode()).digest()
    return int.from_bytes(d[:8], "little") & (2 ** 63 - 1)


@dataclass(frozen=True)
class PairTask:
    """One (hand, object) pair to synthesise (``seeds``: None, or (root_pose, q) seeds)."""

    hands_store: str
    objects_store: str
    hand: str
    object_id: str
    n: int
    config: SynthesisConfig
    seed: int
    device: str
    seeds: Any = None


_KINEMATICS: dict[tuple[str, str], HandKinematics] = {}


def run_pair(task: PairTask) -> tuple[str, str, Any, float]:
    """Synthesise one pair (in this process or a worker). Torch runs on one thread so that the
    numbers do not depend on how many pairs run at once: ``--workers`` never changes the
    output."""
    torch.set_num_threads(1)
    sh = read_hand(Path(task.hands_store), task.hand)
    key = (task.hands_store, task.hand)
    if key not in _KINEMATICS:
        _KINEMATICS[key] = HandKinematics(sh.kinematic_spec(), device=task.device)
    kin = _KINEMATICS[key]
    obj = read_object(Path(task.objects_store), task.object_id)
    t = time.perf_counter()
    if task.seeds is None:
        res = synthesize(kin, sh, obj, task.n, task.config, seed=task.seed, device=task.device)
    else:
        res = augment_from_seeds(kin, sh, obj, task.seeds[0], task.seeds[1], task.n,
                                 task.config, seed=task.seed, device=task.device)
    return task.hand, task.object_id, res, time.perf_counter() - t


def _energy_columns(energy: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    out = {}
    for name in ENERGY_COLUMN_NAMES:
        key = name[len("energy_"):]
        if key in energy:
            out[name] = np.asarray(energy[key], dtype=np.float32)
    return out


def _seed_groups(path: Path, hands_store: Path) -> tuple[pa.Table, dict]:
    table, meta = read_grasps(path, hands_store)
    if "stable" in table.column_names:
        table = table.filter(table.column("stable"))
        if not table.num_rows:
            raise InputError("the seed file has no stable grasps", path=path,
                             fix="filter more grasps first, or seed from another file")
    return table, meta


@reports_errors
def augment(hand: Annotated[list[str] | None, typer.Option(
                help="only these hands (repeatable) [default: every hand in the store]")] = None,
            object_id: Annotated[list[str] | None, typer.Option(
                "--object", help="only these objects (repeatable)")] = None,
            per_object: Annotated[int | None, typer.Option(
                help="grasps per (hand, object) from scratch [params: augment.per_object]")]
            = None,
            from_file: Annotated[Path | None, typer.Option(
                "--from", help="seed grasps (a filter output: its stable rows)")] = None,
            copies: Annotated[int | None, typer.Option(
                help="perturbed copies per seed grasp with --from [params: augment.copies]")]
            = None,
            out: Annotated[Path | None, typer.Option(
                help="output grasps Parquet [params: augment.out]")] = None,
            seed: Annotated[int | None, typer.Option(help="[params: seed]")] = None,
            workers: Annotated[int | None, typer.Option(
                help="processes, one (hand, object) pair each at a time "
                     "[params: augment.workers; 0 = every core; CUDA: 1]")] = None,
            device: Annotated[str | None, typer.Option(
                help="auto | cpu | cuda [params: augment.device]")] = None,
            ) -> None:
    """The ``augment`` stage: synthesise grasps (or grow a seed set) by energy optimisation."""
    t0 = time.perf_counter()
    root, params = context()
    hands_store = param(params, "hands.store", Path, root=root)
    objects_store = param(params, "objects.store", Path, root=root)
    dst = user_path(out, root) if out is not None else param(params, "augment.out", Path,
                                                             root=root)
    seed_ = option_or_param(seed, params, "seed", int, root=root)
    cfg = load_config(params, root)
    dev = pick_device(device or param(params, "augment.device", str, root=root))
    n_workers = option_or_param(workers, params, "augment.workers", int, root=root)
    n_workers = n_workers if n_workers > 0 else default_workers()
    hand_names = open_hands_store(hands_store)
    object_names = open_objects_store(objects_store)
    require_in_stores(hand, hand_names, hands_store, object_id, object_names, objects_store)

    jobs: list[tuple[str, str, Any]] = []   # (hand, object, None | (root_pose, q))
    if from_file is not None:
        m = option_or_param(copies, params, "augment.copies", int, root=root)
        if m < 1:
            raise ParamsError(f"--copies must be >= 1, got {m}", fix="pass a positive --copies")
        src = user_path(from_file, root)
        seeds, _ = _seed_groups(src, hands_store)
        if hand:
            seeds = seeds.filter(pc.is_in(seeds.column("hand"), pa.array(hand)))
        if object_id:
            seeds = seeds.filter(pc.is_in(seeds.column("object"), pa.array(object_id)))
        if not seeds.num_rows:
            raise InputError("no seed grasps for the chosen hands/objects", path=src,
                             fix="choose hands/objects the file has")
        missing = sorted(set(seeds.column("object").to_pylist()) - set(object_names))
        if missing:
            raise InputError(f"seed object(s) {missing[:5]} are not in the objects store",
                             path=src, fix="add them to data/objects/ and rerun objects build")
        hc = seeds.column("hand").to_numpy(zero_copy_only=False)
        oc = seeds.column("object").to_numpy(zero_copy_only=False)
        for h, o in sorted(set(zip(hc.tolist(), oc.tolist()))):
            sub = seeds.filter(pc.and_(pc.equal(seeds.column("hand"), h),
                                       pc.equal(seeds.column("object"), o)))
            jobs.append((h, o, (pose_matrices(sub), q_matrix(sub))))
        fmt, n_per, label = "augment", m, f"{m} copies per seed"
    else:
        n_per = option_or_param(per_object, params, "augment.per_object", int, root=root)
        if n_per < 1:
            raise ParamsError(f"--per-object must be >= 1, got {n_per}",
                              fix="pass a positive --per-object")
        for h in hand or hand_names:
            for o in object_id or object_names:
                jobs.append((h, o, None))
        fmt, label = "synth", f"{n_per} per (hand, object)"

    total = sum(n_per * (len(j[2][1]) if j[2] is not None else 1) for j in jobs)
    echo(f"augment: {len(jobs)} (hand, object) pairs, {label}, {total} grasps on {dev}")
    bar = tqdm(total=total, unit="grasp", desc="augment", disable=not stderr_is_tty(),
               dynamic_ncols=True)
    tables, metas = [], {}
    per_hand: dict[str, list[float]] = {}
    version = package_version("augment/1")
    tasks = [PairTask(str(hands_store), str(objects_store), h, o, n_per, cfg,
                      pair_seed(seed_, h, o), str(dev), seeds_arr) for h, o, seeds_arr in jobs]
    n_workers = 1 if dev.type == "cuda" else min(n_workers, len(tasks))
    results: list[Any] = [None] * len(tasks)

    def done(i: int, r: tuple) -> None:
        results[i] = r
        h, o, res, dt = r
        per_hand.setdefault(h, []).append(dt)
        bar.update(len(res.q))
        bar.set_postfix_str(f"{h} × {o}: {len(res.q) / max(dt, 1e-9):.1f} grasps/s")

    if n_workers <= 1:
        for i, task in enumerate(tasks):
            done(i, run_pair(task))
    else:
        ctx = mp.get_context("spawn")
        with ProcessPoolExecutor(max_workers=n_workers, mp_context=ctx) as pool:
            futures = {pool.submit(run_pair, task): i for i, task in enumerate(tasks)}
            for f in as_completed(futures):
                done(futures[f], f.result())
    for h, o, res, _ in results:
        metas[h] = hand_meta(read_hand(hands_store, h))
        tables.append(grasp_table(h, o, res.root_pose, res.q, source=f"augment:{fmt}",
                                  source_format=fmt, version=version,
                                  extra=_energy_columns(res.energy)))
    bar.close()
    table = pa.concat_tables(tables)
    info = {"augment": {"mode": fmt, "seed": seed_, "n": n_per, "device": str(dev),
                        "synthesis": {f.name: getattr(cfg, f.name) for f in fields(cfg)},
                        "from": str(from_file) if from_file else None}}
    write_grasps(table, dst, metas, extra=info)
    e = {c: table.column(c).to_numpy() for c in table.column_names if c.startswith("energy_")}
    echo(f"  wrote {table.num_rows} grasps → {dst}")
    for h, times in per_hand.items():
        n_h = int(np.sum(table.column("hand").to_numpy(zero_copy_only=False) == h))
        echo(f"  {h:<24} {n_h:>6} grasps in {sum(times):6.1f} s "
             f"({n_h / max(sum(times), 1e-9):6.1f} grasps/s)")
    if e:
        echo("  median energies: " + ", ".join(f"{k[7:]} {np.median(v):.4g}"
                                                for k, v in e.items()))
    echo(f"  total {time.perf_counter() - t0:.1f} s")
