"""Where work runs: the torch device a ``device`` parameter names, and how many cores there are.

torch is imported by the functions that use it, so that a command that only counts cores (the
filter's workers) does not load it."""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING

from pipeline.core.errors import ParamsError

if TYPE_CHECKING:
    import torch

DEVICES = ("auto", "cpu", "cuda")


def pick_device(name: str) -> torch.device:
    """``auto`` → CUDA when present, else CPU; ``cpu`` / ``cuda`` as named (ParamsError when
    CUDA is asked for and absent, or the name is unknown)."""
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ParamsError("device 'cuda' requested but no CUDA device is available",
                          fix="use --device cpu or auto")
    if name not in ("cpu", "cuda"):
        raise ParamsError(f"unknown device {name!r}", fix="use auto, cpu or cuda")
    return torch.device(name)


def default_workers() -> int:
    """The cores this process may run on (its CPU affinity), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


@contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run the block on ``n`` torch intra-op threads, then restore the caller's count (a GEMM's
    rounding depends on its thread count: a leaked count changes later stages' numbers)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(threads)
