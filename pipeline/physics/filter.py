"""The stability filter over a grasps table: one call that tests every row and resumes.

Rows are grouped into work units of ``chunk`` grasps of one (hand, object) pair (input order
within a pair). Per unit, in the main process just before it is handed out: closing signs,
start/target joints and penetration (:mod:`pipeline.physics.closing_targets`); in worker
processes (:mod:`pipeline.physics.runner`) or Ray tasks (:mod:`pipeline.physics.ray_units`): the
simulation (:mod:`pipeline.physics.stability`).
Each finished unit is a resume part (:mod:`pipeline.physics.resume_parts`); the result is the
input rows + the filter columns (:mod:`pipeline.physics.verdicts`), equal to an uninterrupted
run's whatever was resumed (every test starts from the same world state).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import asdict, dataclass, field

import numpy as np
import pyarrow as pa

from pipeline.core.devices import torch_threads
from pipeline.core.executors import check_executor
from pipeline.grasps.table import pose_matrices, q_matrix
from pipeline.physics.closing_targets import (
    SIGN_POINTS,
    HandCloser,
    grasp_targets,
    hand_closer,
)
from pipeline.physics.pair_assets import PhysicsAssets
from pipeline.physics.resume_parts import ResumeParts, run_key
from pipeline.physics.runner import (
    PairAssets,
    RowResult,
    Unit,
    WorkerPool,
    pieces_of,
    run_units,
)
from pipeline.physics.stability import Protocol
from pipeline.physics.verdicts import assemble
from pipeline.store.resume_parts import parts_folder


@dataclass
class FilterRun:
    """What :func:`filter_table` did: the result table and its figures."""

    result: pa.Table
    tested: int = 0                 # grasps simulated by this call (not resumed)
    resumed: int = 0                # grasps whose result came from earlier parts
    units: int = 0
    units_resumed: int = 0
    sim_seconds: float = 0.0
    setup_seconds: float = 0.0
    counts: dict[str, int] = field(default_factory=lambda: {"ok": 0, "error": 0, "crashed": 0})


def work_units(table: pa.Table, chunk: int) -> list[tuple[tuple[str, str], np.ndarray]]:
    """Rows grouped by (hand, object) pair, sorted pairs, input order within a pair, in units
    of at most ``chunk`` rows: [((hand, object), rows), ...]."""
    hand_col = table.column("hand").to_numpy(zero_copy_only=False)
    obj_col = table.column("object").to_numpy(zero_copy_only=False)
    out: list[tuple[tuple[str, str], np.ndarray]] = []
    for pr in sorted(set(zip(hand_col.tolist(), obj_col.tolist()))):
        idx = np.flatnonzero((hand_col == pr[0]) & (obj_col == pr[1]))
        for i in range(0, len(idx), chunk):
            out.append((pr, idx[i:i + chunk]))
    return out


def filter_table(table: pa.Table, assets: PhysicsAssets, protocol: Protocol, *,
                 out_path, selection: dict, chunk: int, workers: int, dataset_mode: bool,
                 on_start: Callable[[int, int, int], None] | None = None,
                 on_row: Callable[[tuple[str, str], str, RowResult], None] | None = None,
                 simulator: str = "pybullet", executor: str = "local",
                 address: str | None = None) -> FilterRun:
    """Test every row of ``table`` (one hands-store / objects-store grasps table) and return it
    with the filter columns.

    Args:
        assets: the stores and simulator assets (:class:`PhysicsAssets`).
        out_path: the output file the run is for (its resume parts live beside it and are
            removed by :func:`finish`, after the caller wrote the output).
        selection: what the rows were selected by (part of the resume key).
        chunk: grasps per work unit; workers: simulator processes (with ``executor`` ray:
            the CPUs of a local Ray instance started for the run).
        on_start: ``(to_test, resumed, units_resumed)`` once the parts are read.
        on_row: ``(pair, grasp_id, result)`` as each grasp finishes.
        simulator: the engine (``pybullet`` | ``mujoco``); part of the resume key and recorded
            in the ``simulator`` / ``protocol_hash`` columns.
        executor: where the units run: ``local`` (worker processes,
            :func:`pipeline.physics.runner.run_units`) or ``ray`` (Ray tasks,
            :func:`pipeline.physics.ray_units.run_units_ray`, on the cluster at ``address``);
            the same parts and result either way.
    """
    check_executor(executor)
    ids = table.column("grasp_id").to_numpy(zero_copy_only=False)
    key = run_key(ids, selection, protocol, chunk, SIGN_POINTS, simulator)
    parts = ResumeParts(parts_folder(out_path), key,
                        {"selection": selection, "protocol": asdict(protocol),
                         "simulator": simulator})
    done_rows = parts.done_rows()
    unit_rows = work_units(table, chunk)
    todo = [(uid, pr, r) for uid, (pr, r) in enumerate(unit_rows)
            if not set(r.tolist()) <= done_rows]
    run = FilterRun(table)
    run.units = len(unit_rows)
    run.units_resumed = len(unit_rows) - len(todo)
    run.resumed = table.num_rows - sum(len(r) for _, _, r in todo)

    with ExitStack() as stack:
        pool = None
        n_pieces = pieces_of([len(r) for _, _, r in todo])
        if executor == "local" and n_pieces:
            # the workers spawn and import while the main process builds the assets below
            pool = stack.enter_context(WorkerPool(min(workers, n_pieces), asdict(protocol),
                                                  simulator, parts.folder))
        t_prep = time.perf_counter()
        T_all = pose_matrices(table)
        pair_assets: dict[tuple[str, str], PairAssets] = {}
        units: list[Unit] = []
        for pr in sorted({p for _, p, _ in todo}):
            pair_assets[pr] = assets.pair(*pr)
            units += [Unit(uid, pr, r) for uid, p, r in todo if p == pr]
        run.setup_seconds = time.perf_counter() - t_prep
        run.tested = sum(len(u.rows) for u in units)
        if on_start is not None:
            on_start(run.tested, run.resumed, run.units_resumed)
        _simulate(run, table, assets, protocol, T_all, ids, parts, units, pair_assets,
                  on_row=on_row, simulator=simulator, executor=executor, address=address,
                  workers=workers, pool=pool)
    run.result = assemble(table, parts.tables(), protocol, dataset_mode, simulator)
    return run


def _simulate(run: FilterRun, table: pa.Table, assets: PhysicsAssets, protocol: Protocol,
              T_all: np.ndarray, ids: np.ndarray, parts: ResumeParts, units: list[Unit],
              pair_assets: dict[tuple[str, str], PairAssets], *, on_row, simulator: str,
              executor: str, address: str | None, workers: int, pool: WorkerPool | None
              ) -> None:
    """The simulation phase of :func:`filter_table`: prepare, run and write every unit's part,
    filling ``run``'s counts and ``sim_seconds``."""
    closers: dict[str, HandCloser] = {}
    extras: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}  # uid -> sign, pen, ids

    def prepare(u: Unit) -> Unit:
        """Closing signs, start/target joints and penetration of one unit (main process)."""
        h, o = u.pair
        sh, so = assets.hand(h), assets.object(o)
        if h not in closers:
            closers[h] = hand_closer(sh)
        q = q_matrix(table.take(pa.array(u.rows)))
        sign, pen, outer, inner = grasp_targets(
            closers[h], sh, so, q, T_all[u.rows], min_cos=protocol.closing_min_cos,
            open_fraction=protocol.open_fraction, squeeze_fraction=protocol.squeeze_fraction)
        extras[u.uid] = (sign, pen, ids[u.rows])
        return Unit(u.uid, u.pair, u.rows, outer, inner, np.linalg.inv(T_all[u.rows]))

    buffers: dict[int, list[RowResult]] = {u.uid: [] for u in units}
    by_uid = {u.uid: u for u in units}

    def row_done(uid: int, res: RowResult) -> None:
        buffers[uid].append(res)
        run.counts[res.status] += 1
        if on_row is not None:
            on_row(by_uid[uid].pair, str(ids[res.row]), res)

    def unit_done(uid: int) -> None:
        u = by_uid[uid]
        sign, pen, gids = extras[uid]
        pos = {int(r): i for i, r in enumerate(u.rows.tolist())}
        parts.write(uid, [(res, sign[pos[res.row]], float(pen[pos[res.row]]),
                           str(gids[pos[res.row]]), sign.shape[1])
                          for res in sorted(buffers.pop(uid), key=lambda x: x.row)])

    t_sim = time.perf_counter()
    if units:
        with torch_threads(1):            # the main process shares the cores with the workers
            if executor == "ray":
                from pipeline.physics.ray_units import run_units_ray
                run_units_ray(units, pair_assets, asdict(protocol), prepare=prepare,
                              on_row=row_done, on_unit=unit_done, simulator=simulator,
                              address=address, num_cpus=workers)
            else:
                run_units(units, pair_assets, asdict(protocol), workers=workers,
                          log_dir=parts.folder, prepare=prepare, on_row=row_done,
                          on_unit=unit_done, simulator=simulator, pool=pool)
    run.sim_seconds = time.perf_counter() - t_sim


def finish(out_path) -> None:
    """Remove the resume parts of the run that wrote ``out_path`` (call after writing it)."""
    ResumeParts.remove_folder(parts_folder(out_path))
