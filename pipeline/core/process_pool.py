"""Worker processes for a list of independent jobs: ``spawn``-started (no state inherited from a
parent that may hold threads, torch or a simulator), each ending itself when its parent is gone
(a SIGKILLed driver leaves no worker running), results in the order of the jobs."""

from __future__ import annotations

import multiprocessing as mp
import os
import threading
import time
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor
from typing import TypeVar

T = TypeVar("T")
R = TypeVar("R")


def exit_with_parent(parent: int) -> None:
    """Worker initialiser: a daemon thread that ends the worker once ``parent`` is gone (a
    killed driver would otherwise leave its workers running, reparented)."""
    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, daemon=True, name="exit-with-parent").start()


def ordered_map(fn: Callable[[T], R], items: Iterable[T], workers: int,
                on_result: Callable[[int, R], None] | None = None) -> list[R]:
    """``[fn(x) for x in items]`` on ``workers`` spawned processes (a plain loop in this process
    for one worker or one item). ``fn`` and the items must pickle; an exception of ``fn`` is
    raised here, the first in the order of the items. ``on_result(i, result)`` is called in this
    process as each result arrives (progress)."""
    items = list(items)
    if workers <= 1 or len(items) <= 1:
        out = []
        for i, x in enumerate(items):
            out.append(fn(x))
            if on_result is not None:
                on_result(i, out[-1])
        return out
    ctx = mp.get_context("spawn")
    with ProcessPoolExecutor(max_workers=min(workers, len(items)), mp_context=ctx,
                             initializer=exit_with_parent, initargs=(os.getpid(),)) as pool:
        futures = [pool.submit(fn, x) for x in items]
        out = []
        for i, f in enumerate(futures):
            out.append(f.result())
            if on_result is not None:
                on_result(i, out[-1])
        return out
