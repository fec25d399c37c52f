"""CPU time of this process and of the worker processes it has waited for (``getrusage``),
so a stage can say what its output cost in CPU-seconds, workers included. Work done on other
machines (Ray nodes) is not counted.

The cost of a run is machine- and load-dependent, so it never goes into the artifact itself
(an artifact is a function of its inputs, byte for byte, wherever it ran): it goes into a
sidecar ``<artifact stem>.cost.json`` beside it, which :func:`read_cost` reads back."""

from __future__ import annotations

import json
import resource
from pathlib import Path

from pipeline.core.atomic import atomic_path


def process_tree_cpu() -> float:
    """User + system CPU seconds of this process and of its reaped children, so far."""
    total = 0.0
    for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN):
        r = resource.getrusage(who)
        total += r.ru_utime + r.ru_stime
    return total


def cost_path(artifact: Path) -> Path:
    """The sidecar of ``artifact``: ``grasps.parquet`` → ``grasps.cost.json``."""
    artifact = Path(artifact)
    return artifact.with_name(artifact.stem + ".cost.json")


def write_cost(artifact: Path, record: dict) -> Path:
    """Write ``record`` (stage name → {"cpu_seconds": s, ...}) beside ``artifact``, atomically."""
    dst = cost_path(artifact)
    with atomic_path(dst) as tmp:
        tmp.write_text(json.dumps(record, indent=2, sort_keys=True) + "\n")
    return dst


def read_cost(artifact: Path) -> dict:
    """The sidecar record of ``artifact``, or ``{}`` when there is none (copied file, older run)
    or it cannot be read: the cost is a note about a run, never needed to use the artifact."""
    p = cost_path(artifact)
    try:
        out = json.loads(p.read_text())
    except (OSError, ValueError):
        return {}
    return out if isinstance(out, dict) else {}
