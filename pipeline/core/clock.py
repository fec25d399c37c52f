"""CPU time of this process and of the worker processes it has waited for (``getrusage``),
so a stage can say what its output cost in CPU-seconds, workers included. Work done on other
machines (Ray nodes) is not counted."""

from __future__ import annotations

import resource


def process_tree_cpu() -> float:
    """User + system CPU seconds of this process and of its reaped children, so far."""
    total = 0.0
    for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN):
        r = resource.getrusage(who)
        total += r.ru_utime + r.ru_stime
    return total
