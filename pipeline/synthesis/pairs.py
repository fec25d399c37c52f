"""Synthesis over (hand, object) pairs: one task per pair, run in this process or in spawn
worker processes; each pair draws from its own generator, seeded by (seed, hand, object), and
torch runs on one thread per pair, so the grasps never depend on which other pairs run or on
the number of workers.

A run given a :class:`~pipeline.store.resume_parts.ResumeFolder` publishes each finished pair
there at once (:func:`result_table`, lossless) and takes the pairs already there from it: a
killed run resumes, and ends with the same grasps as an uninterrupted one. Workers watch their
parent and exit when it is gone (a killed driver leaves no process behind). The same tasks can
run on Ray instead (:mod:`pipeline.synthesis.ray_pairs`)."""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import os
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from pipeline.core.devices import torch_threads
from pipeline.core.errors import InputError
from pipeline.core.executors import check_executor
from pipeline.core.process_pool import exit_with_parent
from pipeline.core.seeding import digest_seed
from pipeline.grasps.table import pose_matrices, q_matrix
from pipeline.hands.kinematics import HandKinematics
from pipeline.hands.store import read_hand
from pipeline.objects.store import read_object
from pipeline.store.resume_parts import ResumeFolder
from pipeline.synthesis.optimize import (
    SynthesisConfig,
    SynthesisResult,
    augment_from_seeds,
    refine,
    synthesize,
)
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
    refine_steps: int | None = None    # with seeds: refine them (pipeline.synthesis.optimize.refine)


@dataclass(frozen=True)
class PairResult:
    """A finished pair: the optimiser's result (``root_pose``, ``q``, ``energy``), its wall
    seconds and its CPU seconds (the pair runs on one thread: ``time.thread_time``)."""

    hand: str
    object_id: str
    result: Any
    seconds: float
    cpu_seconds: float = float("nan")


_KINEMATICS: dict[tuple[str, str], HandKinematics] = {}


def run_pair(task: PairTask) -> PairResult:
    """Synthesise one pair (in this process or a worker) on one torch thread; the caller's
    thread count is restored after (in the main process it decides other stages' numbers: a
    GEMM's rounding depends on its thread count, so a leaked count made a second ``evaluate``
    in the same process sample differently from the first)."""
    with torch_threads(1):
        return _synthesise_pair(task)


def _synthesise_pair(task: PairTask) -> PairResult:
    sh = read_hand(Path(task.hands_store), task.hand)
    key = (task.hands_store, task.hand)
    if key not in _KINEMATICS:
        _KINEMATICS[key] = HandKinematics(sh.kinematic_spec(), device=task.device)
    kin = _KINEMATICS[key]
    obj = read_object(Path(task.objects_store), task.object_id)
    t, c = time.perf_counter(), time.thread_time()
    if task.seeds is None:
        res = synthesize(kin, sh, obj, task.n, task.config, seed=task.seed, device=task.device)
    elif task.refine_steps is not None:
        res = refine(kin, sh, obj, task.seeds[0], task.seeds[1], task.refine_steps,
                     task.config, seed=task.seed, device=task.device)
    else:
        res = augment_from_seeds(kin, sh, obj, task.seeds[0], task.seeds[1], task.n,
                                 task.config, seed=task.seed, device=task.device)
    return PairResult(task.hand, task.object_id, res, time.perf_counter() - t,
                      time.thread_time() - c)


def pairs_key(tasks: list[PairTask]) -> str:
    """What a run's parts are computed for: every task's pair, count, configuration, seed,
    device and seed grasps (bytes), in order."""
    h = hashlib.sha256()
    for t in tasks:
        h.update(json.dumps([t.hands_store, t.hand, t.object_id, t.n, asdict(t.config), t.seed,
                             t.device] + ([t.refine_steps] if t.refine_steps is not None else []),
                            sort_keys=True, default=str).encode())
        if t.seeds is not None:
            for a in t.seeds:
                h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def result_table(r: PairResult) -> pa.Table:
    """A finished pair as one part table, lossless (dtypes kept): root_pose (N, 16) float64,
    q (N, J), energy.* / init_energy.* per term, contact_index (N, K), seed_index (N,); the
    pair, its seconds and the array shapes in the schema metadata."""
    res: SynthesisResult = r.result
    n = len(res.q)

    def fixed(a: np.ndarray) -> pa.Array:
        a = np.ascontiguousarray(a).reshape(n, -1)
        return pa.FixedSizeListArray.from_arrays(pa.array(a.ravel()), a.shape[1])

    cols = {"root_pose": fixed(res.root_pose), "q": fixed(res.q),
            "contact_index": fixed(res.contact_index), "seed_index": pa.array(res.seed_index)}
    cols.update({f"energy.{k}": pa.array(v) for k, v in res.energy.items()})
    cols.update({f"init_energy.{k}": pa.array(v) for k, v in res.init_energy.items()})
    meta = {"hand": r.hand, "object": r.object_id, "seconds": repr(r.seconds),
            "cpu_seconds": repr(r.cpu_seconds),
            "contact_shape": json.dumps(list(res.contact_index.shape))}
    return pa.table(cols).replace_schema_metadata({k: str(v) for k, v in meta.items()})


def result_from_table(t: pa.Table) -> PairResult:
    """The inverse of :func:`result_table`."""
    meta = {k.decode(): v.decode() for k, v in t.schema.metadata.items()}
    n = t.num_rows

    def arr(name: str) -> np.ndarray:
        c = t.column(name).combine_chunks()
        return c.flatten().to_numpy(zero_copy_only=False).reshape(n, -1)

    res = SynthesisResult(
        root_pose=arr("root_pose").reshape(n, 4, 4), q=arr("q"),
        energy={c[len("energy."):]: t.column(c).to_numpy() for c in t.column_names
                if c.startswith("energy.")},
        init_energy={c[len("init_energy."):]: t.column(c).to_numpy() for c in t.column_names
                     if c.startswith("init_energy.")},
        contact_index=arr("contact_index").reshape(json.loads(meta["contact_shape"])),
        seed_index=t.column("seed_index").to_numpy())
    return PairResult(meta["hand"], meta["object"], res, float(meta["seconds"]),
                      float(meta.get("cpu_seconds", "nan")))


def run_pairs(tasks: list[PairTask], workers: int,
              on_done: Callable[[PairResult], None] | None = None,
              parts: ResumeFolder | None = None, executor: str = "local",
              address: str | None = None) -> list[PairResult]:
    """Every task, in task order; ``workers`` > 1 runs them in spawn processes. With ``parts``
    (opened with :func:`pairs_key` of ``tasks``), pairs found there are not run again and each
    finished pair is published there; ``on_done`` is called for those too. ``executor`` ray:
    the pairs still to run are Ray tasks on the cluster at ``address``
    (:mod:`pipeline.synthesis.ray_pairs`; ``workers``: the CPUs of a local Ray instance started
    for the run) — the same parts and results."""
    check_executor(executor)
    results: list[PairResult | None] = [None] * len(tasks)

    def done(i: int, r: PairResult, fresh: bool = True) -> None:
        results[i] = r
        if fresh and parts is not None:
            parts.write(f"pair-{i:06d}", result_table(r))
        if on_done is not None:
            on_done(r)

    if parts is not None:
        for name, t in parts.parts().items():
            i = int(name.split("-")[1])
            if 0 <= i < len(tasks):
                done(i, result_from_table(t), fresh=False)
    todo = [i for i in range(len(tasks)) if results[i] is None]
    if executor == "ray":
        from pipeline.synthesis.ray_pairs import run_pairs_ray
        for k, r in run_pairs_ray([tasks[i] for i in todo], address=address,
                                  num_cpus=max(1, workers)):
            done(todo[k], r)
    elif workers <= 1 or len(todo) <= 1:
        for i in todo:
            done(i, run_pair(tasks[i]))
    else:
        ctx = mp.get_context("spawn")
        with ProcessPoolExecutor(max_workers=min(workers, len(todo)), mp_context=ctx,
                                 initializer=exit_with_parent,
                                 initargs=(os.getpid(),)) as pool:
            futures = {pool.submit(run_pair, tasks[i]): i for i in todo}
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


def seeds_by_pair(seeds: pa.Table) -> list[tuple[str, str, tuple[np.ndarray, np.ndarray],
                                                 list[str]]]:
    """Seed grasps grouped by sorted (hand, object): [(hand, object, (root_pose (S, 4, 4),
    q (S, J)), their S grasp ids), ...]."""
    hc = seeds.column("hand").to_numpy(zero_copy_only=False)
    oc = seeds.column("object").to_numpy(zero_copy_only=False)
    out = []
    for h, o in sorted(set(zip(hc.tolist(), oc.tolist()))):
        sub = seeds.filter(pc.and_(pc.equal(seeds.column("hand"), h),
                                   pc.equal(seeds.column("object"), o)))
        out.append((h, o, (pose_matrices(sub), q_matrix(sub)),
                    sub.column("grasp_id").to_pylist()))
    return out
