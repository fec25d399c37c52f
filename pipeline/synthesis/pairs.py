"""Synthesis over (hand, object) pairs: one task per pair, run in this process or in spawn
worker processes; each pair draws from its own generator, seeded by (seed, hand, object), and
torch runs on one thread per pair, so the grasps never depend on which other pairs run or on
the number of workers."""

from __future__ import annotations

import multiprocessing as mp
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import torch

from pipeline.core.errors import InputError
from pipeline.core.seeding import digest_seed
from pipeline.grasps.table import pose_matrices, q_matrix
from pipeline.hands.kinematics import HandKinematics
from pipeline.hands.store import read_hand
from pipeline.objects.store import read_object
from pipeline.synthesis.optimize import SynthesisConfig, augment_from_seeds, synthesize
from schemas.grasps import ENERGY_COLUMN_NAMES


def pair_seed(seed: int, hand: str, object_id: str) -> int:
    """A pair's generator seed: independent of which other pairs run (``--hand`` / ``--object``
    give the same grasps as a full run)."""
    return digest_seed(seed, hand, object_id, sep="\0") & (2 ** 63 - 1)


@dataclass(frozen=True)
class PairTask:
    """One (hand, object) pair to synthesise: ``n`` grasps from scratch, or, with ``seeds`` =
    (root_pose (S, 4, 4) object frame, q (S, J)), ``n`` perturbed copies of each seed."""

    hands_store: str
    objects_store: str
    hand: str
    object_id: str
    n: int
    config: SynthesisConfig
    seed: int
    device: str
    seeds: Any = None


@dataclass(frozen=True)
class PairResult:
    """A finished pair: the optimiser's result (``root_pose``, ``q``, ``energy``) and its time."""

    hand: str
    object_id: str
    result: Any
    seconds: float


_KINEMATICS: dict[tuple[str, str], HandKinematics] = {}


def run_pair(task: PairTask) -> PairResult:
    """Synthesise one pair (in this process or a worker) on one torch thread."""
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
    return PairResult(task.hand, task.object_id, res, time.perf_counter() - t)


def run_pairs(tasks: list[PairTask], workers: int,
              on_done: Callable[[PairResult], None] | None = None) -> list[PairResult]:
    """Every task, in task order; ``workers`` > 1 runs them in spawn processes."""
    results: list[PairResult | None] = [None] * len(tasks)

    def done(i: int, r: PairResult) -> None:
        results[i] = r
        if on_done is not None:
            on_done(r)

    if workers <= 1:
        for i, task in enumerate(tasks):
            done(i, run_pair(task))
    else:
        ctx = mp.get_context("spawn")
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
            futures = {pool.submit(run_pair, task): i for i, task in enumerate(tasks)}
            for f in as_completed(futures):
                done(futures[f], f.result())
    return results  # type: ignore[return-value]


def energy_columns(energy: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The optimiser's final energy terms as the grasps schema's ``energy_*`` columns."""
    out = {}
    for name in ENERGY_COLUMN_NAMES:
        key = name[len("energy_"):]
        if key in energy:
            out[name] = np.asarray(energy[key], dtype=np.float32)
    return out


def seed_grasps(table: pa.Table, path: Path) -> pa.Table:
    """The seeds a grasps table offers: its stable rows when it is a filter output, else every
    row (InputError when a filter output has none)."""
    if "stable" in table.column_names:
        table = table.filter(table.column("stable"))
        if not table.num_rows:
            raise InputError("the seed file has no stable grasps", path=path,
                             fix="filter more grasps first, or seed from another file")
    return table


def seeds_by_pair(seeds: pa.Table) -> list[tuple[str, str, tuple[np.ndarray, np.ndarray]]]:
    """Seed grasps grouped by sorted (hand, object): [(hand, object, (root_pose (S, 4, 4),
    q (S, J))), ...]."""
    hc = seeds.column("hand").to_numpy(zero_copy_only=False)
    oc = seeds.column("object").to_numpy(zero_copy_only=False)
    out = []
    for h, o in sorted(set(zip(hc.tolist(), oc.tolist()))):
        sub = seeds.filter(pc.and_(pc.equal(seeds.column("hand"), h),
                                   pc.equal(seeds.column("object"), o)))
        out.append((h, o, (pose_matrices(sub), q_matrix(sub))))
    return out
