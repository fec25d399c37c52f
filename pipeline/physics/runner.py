"""Run stability tests in worker processes: one simulator world per worker (pybullet or MuJoCo:
:func:`pipeline.physics.stability.make_world`), work units of one
(hand, object) pair each, a dead worker reported and replaced while the run goes on.

The main process prepares :class:`Unit` s (contiguous chunks of one pair's grasps: the unit of
resume) and hands them out to idle workers in pieces of at most ``piece`` grasps, preferring a
piece of the pair the worker already has loaded (a world is built once per pair and worker and
reset between grasps, never reloaded); small pieces keep every worker busy to the end of a run
(whole units of 20 grasps on 2 workers left one idle for a fifth of a 100-grasp run). Each worker writes the unit and row
it is simulating into shared memory *before* each test, so when a worker dies (a segfault in the
engine, the OOM killer) the main process knows which grasp killed it: that row is marked
``crashed``, the unit's remaining rows go back to the queue, and a fresh worker takes the slot.
An exception inside one test marks that row ``error`` and the worker goes on.

Workers are started with ``spawn`` (no inherited torch/OpenMP state) and import only numpy and
the engine (``somo-data``'s console script imports nothing they would re-run:
``stages/launcher.py``); their C-level output (pybullet prints warnings to stdout) goes to a log
file. A caller may start them (:class:`WorkerPool`) before its own setup, so that their spawn
overlaps it.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue
import signal
import time
import traceback
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.physics.bodies import ObjectBody, PhysicsHand

_POLL = 0.2            # s between liveness checks while waiting for results
PIECE = 4              # grasps per dispatch (≈ 1 s of simulation)


@dataclass(frozen=True)
class PairAssets:
    """What a worker needs to build the world of one (hand, object) pair."""

    hand: PhysicsHand
    object_body: ObjectBody
    object_file: Path


@dataclass
class Unit:
    """Grasps of one pair. ``rows``: (n,) indices of the caller's choosing; filled in by the
    caller's ``prepare`` just before the unit is handed out: ``q_start``, ``q_target``:
    (n, J); ``object_pose``: (n, 4, 4) object frame in the hand's root frame."""

    uid: int
    pair: tuple[str, str]
    rows: np.ndarray
    q_start: np.ndarray | None = None
    q_target: np.ndarray | None = None
    object_pose: np.ndarray | None = None

    @property
    def prepared(self) -> bool:
        return self.q_start is not None

    def subset(self, keep: np.ndarray | slice) -> "Unit":
        if not self.prepared:
            return Unit(self.uid, self.pair, self.rows[keep])
        return Unit(self.uid, self.pair, self.rows[keep], self.q_start[keep],
                    self.q_target[keep], self.object_pose[keep])

    def pieces(self, size: int) -> list["Unit"]:
        """The unit as consecutive pieces of at most ``size`` rows (same ``uid``)."""
        return [self.subset(slice(i, i + size)) for i in range(0, len(self.rows), size)]


@dataclass(frozen=True)
class RowResult:
    """One row's outcome: ``status`` ok | error | crashed; ``result`` a
    :class:`~pipeline.physics.stability.TestResult` when ok."""

    row: int
    status: str
    message: str
    result: object | None = None


def _signal_name(code: int | None) -> str:
    if code is None:
        return "unknown"
    if code < 0:
        try:
            return f"signal {signal.Signals(-code).name}"
        except ValueError:
            return f"signal {-code}"
    return f"exit code {code}"


def redirect_native_output(path: str | Path) -> tuple[int, int]:
    """Point file descriptors 1 and 2 (what pybullet's C code prints to: ``argv[0]=``,
    ``processing …``) at ``path`` (appended); returns the previous descriptors (duplicates)
    for :func:`restore_native_output`."""
    saved = os.dup(1), os.dup(2)
    fd = os.open(str(path), os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    return saved


def restore_native_output(saved: tuple[int, int]) -> None:
    """Undo :func:`redirect_native_output`."""
    for target, fd in zip((1, 2), saved):
        os.dup2(fd, target)
        os.close(fd)


class UnitSimulator:
    """One process's simulator world, kept while units of its pair keep coming (a world is built
    once per pair and reset between grasps, never reloaded): what a local worker process and a
    Ray task (:mod:`pipeline.physics.ray_units`) share to simulate one unit's rows.

    Args:
        simulator: the engine (``pybullet`` | ``mujoco``).
        protocol: :class:`~pipeline.physics.stability.Protocol` fields (a dict).
    """

    def __init__(self, simulator: str, protocol: dict) -> None:
        from pipeline.physics.stability import Protocol

        self.simulator = simulator
        self.protocol = Protocol(**protocol)
        self._world = None
        self._key: tuple | None = None

    def rows(self, unit: Unit, assets: PairAssets,
             on_row_start: Callable[[int], None] | None = None) -> Iterator[RowResult]:
        """Simulate ``unit`` (prepared) in its pair's world, yielding one result per row in
        row order. ``on_row_start(row)`` is called before each test (-1 before a world is
        built). A world that cannot be built makes every row an ``error`` saying why; an
        exception inside one test makes that row an ``error`` and the next row goes on."""
        from pipeline.physics.stability import make_world

        key = (unit.pair, assets.hand.urdf, assets.hand.bodies, assets.object_file)
        if self._key != key:
            self.close()
            if on_row_start is not None:
                on_row_start(-1)
            try:
                self._world = make_world(self.simulator, self.protocol, assets.hand,
                                         assets.object_body, assets.object_file)
                self._key = key
            except Exception as e:  # the pair cannot be simulated: every row says why
                why = f"building the world failed: {type(e).__name__}: {e}"
                for row in unit.rows.tolist():
                    yield RowResult(int(row), "error", why)
                return
        for i, row in enumerate(unit.rows.tolist()):
            if on_row_start is not None:
                on_row_start(int(row))
            try:
                r = self._world.test(unit.q_start[i], unit.q_target[i], unit.object_pose[i])
                note = "" if r.exited_at is None else (
                    f"object out of the hand's reach for good at t = {r.exited_at:.2f} s: the "
                    "rest of its flight integrated, q/root_settled taken then")
                res = RowResult(int(row), "ok", note, r)
            except Exception as e:
                tb = traceback.format_exception_only(type(e), e)[-1].strip()
                res = RowResult(int(row), "error", tb[:500])
            yield res

    def close(self) -> None:
        """Close the world (if any)."""
        if self._world is not None:
            self._world.close()
        self._world, self._key = None, None


def _worker_main(slot: int, protocol: dict, simulator: str, inbox, outbox, current,
                 log_path: str) -> None:
    """Worker loop: keep one world (:class:`UnitSimulator`), simulate each unit's rows, report
    every row."""
    redirect_native_output(log_path)    # pybullet's C-level chatter (stdout and stderr)
    sim = UnitSimulator(simulator, protocol)
    parent = os.getppid()
    while True:
        try:
            msg = inbox.get(timeout=1.0)
        except queue.Empty:
            if os.getppid() != parent:     # the main process is gone (killed): stop
                break
            continue
        if msg is None:
            break
        unit, assets = msg
        current[2 * slot] = unit.uid
        current[2 * slot + 1] = -1

        def mark(row: int, uid: int = unit.uid) -> None:
            current[2 * slot] = uid
            current[2 * slot + 1] = row

        for res in sim.rows(unit, assets, mark):
            outbox.put(("row", unit.uid, res))
        current[2 * slot + 1] = -1
        outbox.put(("done", slot, unit.uid))
    sim.close()


class _Slot:
    def __init__(self, ctx, slot: int, protocol: dict, simulator: str, outbox, current,
                 log_dir: Path) -> None:
        self.slot = slot
        self.inbox = ctx.Queue()
        self.unit: Unit | None = None
        self.pair: tuple[str, str] | None = None
        self.proc = ctx.Process(target=_worker_main, name=f"somo-filter-{slot}", daemon=True,
                                args=(slot, protocol, simulator, self.inbox, outbox, current,
                                      str(log_dir / f"worker-{slot}.log")))
        self.proc.start()


class _Pending:
    """Work not yet handed out, per (hand, object) pair in input order; within a pair, the
    prepared pieces come first, then the units still to prepare."""

    def __init__(self, units: list[Unit], prepare: Callable[[Unit], Unit], piece: int) -> None:
        self.queues: dict[tuple[str, str], deque[Unit]] = {}
        for u in units:
            self.queues.setdefault(u.pair, deque()).append(u)
        self.ready = dict.fromkeys(self.queues, 0)       # prepared pieces at each queue's front
        self.n_ready = 0
        self.n_pieces = sum(-(-len(u.rows) // piece) for u in units)
        self._prepare, self._piece = prepare, piece

    def __bool__(self) -> bool:
        return bool(self.queues)

    def _prepare_in(self, pair: tuple[str, str]) -> bool:
        q, k = self.queues[pair], self.ready[pair]
        if k == len(q):
            return False
        q.rotate(-k)
        pieces = self._prepare(q.popleft()).pieces(self._piece)
        q.extendleft(reversed(pieces))
        q.rotate(k)
        self.ready[pair] += len(pieces)
        self.n_ready += len(pieces)
        return True

    def prepare_next(self, prefer: list) -> bool:
        """Prepare one unit: of a pair in ``prefer`` that has none ready, else the first one
        still unprepared. False when everything is prepared."""
        for pair in prefer:
            if pair in self.queues and not self.ready[pair] and self._prepare_in(pair):
                return True
        return any(self._prepare_in(pair) for pair in list(self.queues))

    def choose(self, current: tuple[str, str] | None, held: set) -> tuple[str, str]:
        """The pair to take from: ``current`` (the worker's loaded world), else the first pair
        no other worker holds (fewer world builds), else the first."""
        if current in self.queues:
            return current
        return next((p for p in self.queues if p not in held), next(iter(self.queues)))

    def take(self, pair: tuple[str, str]) -> Unit:
        if not self.ready[pair]:
            self._prepare_in(pair)
        q = self.queues[pair]
        u = q.popleft()
        self.ready[pair] -= 1
        self.n_ready -= 1
        if not q:
            del self.queues[pair], self.ready[pair]
        return u

    def put_back(self, u: Unit) -> None:
        """A prepared piece returned (its worker died): first of its pair."""
        self.queues.setdefault(u.pair, deque()).appendleft(u)
        self.ready[u.pair] = self.ready.get(u.pair, 0) + 1
        self.n_ready += 1


class WorkerPool:
    """The worker processes of one run, started before the work is known in full: their spawn
    and imports (≈ 0.4 s on 2 cores) overlap the caller's setup instead of delaying the first
    test. ``with WorkerPool(…) as pool:`` stops every worker on exit (those still alive after
    5 s are killed); :func:`run_units` uses the pool and replaces a worker that died.

    Args:
        workers: processes to start (≥ 1).
        protocol: :class:`~pipeline.physics.stability.Protocol` fields (a dict).
        simulator: the engine (``pybullet`` | ``mujoco``).
        log_dir: where each worker's C-level output goes (``worker-<slot>.log``).
    """

    def __init__(self, workers: int, protocol: dict, simulator: str, log_dir: Path) -> None:
        self.protocol, self.simulator = protocol, simulator
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.ctx = mp.get_context("spawn")
        self.outbox = self.ctx.Queue()
        self.current = self.ctx.Array("q", [-1] * (2 * max(1, workers)), lock=False)
        self.slots = [self._start(i) for i in range(max(1, workers))]

    def _start(self, slot: int) -> _Slot:
        return _Slot(self.ctx, slot, self.protocol, self.simulator, self.outbox, self.current,
                     self.log_dir)

    def replace(self, slot: int) -> _Slot:
        """A fresh worker in ``slot`` (the one there died)."""
        self.slots[slot] = self._start(slot)
        return self.slots[slot]

    def close(self) -> None:
        """Ask every worker to stop; kill those still alive after 5 s."""
        for s in self.slots:
            if s.proc.is_alive():
                s.inbox.put(None)
        deadline = time.monotonic() + 5
        for s in self.slots:
            s.proc.join(max(0.0, deadline - time.monotonic()))
            if s.proc.is_alive():
                s.proc.kill()
                s.proc.join()

    def __enter__(self) -> "WorkerPool":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def pieces_of(row_counts: list[int], piece: int = PIECE) -> int:
    """How many dispatches units of these row counts make (``piece`` rows each): more workers
    than that would idle."""
    return sum(-(-n // max(1, piece)) for n in row_counts if n)


def run_units(units: list[Unit], assets: dict[tuple[str, str], PairAssets], protocol: dict, *,
              workers: int, log_dir: Path,
              prepare: Callable[[Unit], Unit],
              on_row: Callable[[int, RowResult], None],
              on_unit: Callable[[int], None], piece: int = PIECE,
              simulator: str = "pybullet", pool: WorkerPool | None = None) -> None:
    """Simulate every unit's rows in ``workers`` processes, ``piece`` rows per dispatch, each
    worker's world in the engine ``simulator`` (``pybullet`` | ``mujoco``).

    ``prepare(unit)`` returns the unit with its start/target/pose arrays; it runs in the main
    process, ahead of need (two pieces per worker are kept ready while the workers simulate),
    so the preparation overlaps the simulation. ``on_row(uid, result)`` is called in the main
    process for every row (also for crashed rows); ``on_unit(uid)`` once all rows of a unit
    have been reported. ``pool``: workers started earlier (:class:`WorkerPool`, same
    ``protocol`` and ``simulator``; ``workers`` and ``log_dir`` are then its own), which the
    caller closes; without it a pool of ``min(workers, pieces)`` is started and closed here.
    Returns when every row of every unit has a result.
    """
    if pool is None:
        n = min(workers, max(1, pieces_of([len(u.rows) for u in units], piece)))
        with WorkerPool(n, protocol, simulator, log_dir) as own:
            run_units(units, assets, protocol, workers=n, log_dir=log_dir, prepare=prepare,
                      on_row=on_row, on_unit=on_unit, piece=piece, simulator=simulator,
                      pool=own)
        return
    outbox, current = pool.outbox, pool.current
    remaining = {u.uid: set(u.rows.tolist()) for u in units}
    pending = _Pending([u for u in units if len(u.rows)], prepare, max(1, piece))
    for u in units:
        if not len(u.rows):
            on_unit(u.uid)
    slots = pool.slots

    def dispatch(s: _Slot) -> None:
        if not pending:
            s.unit = None
            return
        held = {o.pair for o in slots if o is not s and o.unit is not None}
        u = pending.take(pending.choose(s.pair, held))
        s.unit, s.pair = u, u.pair
        s.inbox.put((u, assets[u.pair]))

    def prefetch() -> bool:
        """Prepare one more unit if fewer than two pieces per worker are ready."""
        if pending.n_ready >= 2 * len(slots):
            return False
        return pending.prepare_next([s.pair for s in slots])

    def record(uid: int, res: RowResult) -> None:
        left = remaining.get(uid)
        if left is None or res.row not in left:
            return                                   # a re-run row already reported
        left.discard(res.row)
        on_row(uid, res)
        if not left:
            del remaining[uid]
            on_unit(uid)

    def handle(msg) -> None:
        if msg[0] == "row":
            record(msg[1], msg[2])
        elif msg[0] == "done":
            s = slots[msg[1]]
            if s.unit is not None and s.unit.uid == msg[2]:
                dispatch(s)

    for s in slots:
        dispatch(s)
    while remaining:
        try:
            handle(outbox.get_nowait())
            continue
        except queue.Empty:
            pass
        if prefetch():
            continue
        try:
            handle(outbox.get(timeout=_POLL))
            continue
        except queue.Empty:
            pass
        for s in slots:
            if s.proc.is_alive() or s.unit is None:
                continue
            while True:                          # what the dead worker did get out
                try:
                    handle(outbox.get_nowait())
                except queue.Empty:
                    break
            unit = s.unit
            left = remaining.get(unit.uid, set())
            todo = np.array([r in left for r in unit.rows.tolist()], dtype=bool)
            crashed = None
            if current[2 * s.slot] == unit.uid and current[2 * s.slot + 1] in left:
                crashed = int(current[2 * s.slot + 1])
            elif todo.any():
                crashed = int(unit.rows[todo][0])
            why = f"the worker process died ({_signal_name(s.proc.exitcode)}) on this grasp"
            if crashed is not None:
                todo &= unit.rows != crashed
                record(unit.uid, RowResult(crashed, "crashed", why))
            if todo.any():
                pending.put_back(unit.subset(todo))
            dispatch(pool.replace(s.slot))
        if pending and all(s.unit is None for s in slots):
            for s in slots:
                dispatch(s)
