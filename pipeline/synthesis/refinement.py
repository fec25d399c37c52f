"""Refinement of a grasps table (beyond the paper): each grasp a model proposed (after IK)
optimised for a few steps under the synthesis energy that ``augment`` uses — contact distance,
penetration, self-penetration, joint limits, force closure — started from it
(:func:`pipeline.synthesis.optimize.refine`). The model proposes in milliseconds; a few
optimiser steps finish. ``sample.refine.steps`` (0 = off: the paper's pipeline) and the
``refine`` conditions of ``evaluate``.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pyarrow as pa

from pipeline.grasps.table import grasp_table, pose_matrices, q_matrix
from pipeline.synthesis.optimize import SynthesisConfig
from pipeline.synthesis.pairs import PairTask, pair_seed, run_pairs
from schemas.grasps import OPTIONAL_COLUMNS

REFINE_KEEP = tuple(f.name for f, _ in OPTIONAL_COLUMNS
                    if f.name not in ("refine_steps", "refine_seconds"))


def refine_table(table: pa.Table, steps: int, *, hands_store: Path, objects_store: Path,
                 config: SynthesisConfig, seed: int, workers: int
                 ) -> tuple[pa.Table, np.ndarray, np.ndarray]:
    """Every row of ``table`` refined by ``steps`` optimiser steps, one (hand, object) pair per
    worker task (``workers`` processes).

    Returns (the refined table — the same rows in the same order, new poses and joint values,
    the optional columns kept, ``refine_steps`` and ``refine_seconds`` added; wall seconds per
    row (n,): the refinement's wall time split among the pairs by worker time, within a pair
    equally; CPU-seconds per row (n,)). ``steps`` 0 returns the rows' grasps unchanged.
    """
    n = table.num_rows
    if steps == 0:                       # off: the rows as they are, nothing run
        return (table.append_column("refine_steps", pa.array(np.zeros(n, np.int32)))
                .append_column("refine_seconds", pa.array(np.zeros(n, np.float32))),
                np.zeros(n), np.zeros(n))
    hand = np.asarray(table.column("hand").to_pylist())
    obj = np.asarray(table.column("object").to_pylist())
    pairs = list(dict.fromkeys(zip(hand.tolist(), obj.tolist())))
    rows = [np.flatnonzero((hand == h) & (obj == o)) for h, o in pairs]
    subs = [table.take(pa.array(r)) for r in rows]
    tasks = [PairTask(str(hands_store), str(objects_store), h, o, 1, config,
                      pair_seed(seed, h, o), "cpu", (pose_matrices(s), q_matrix(s)),
                      refine_steps=steps) for (h, o), s in zip(pairs, subs)]
    t0 = time.perf_counter()
    results = run_pairs(tasks, max(1, min(workers, len(tasks))))
    wall_total = time.perf_counter() - t0
    busy = sum(r.seconds for r in results)
    wall, cpu = np.zeros(n), np.zeros(n)
    parts = []
    for r, idx, sub in zip(results, rows, subs):
        w = wall_total * r.seconds / max(busy, 1e-12) / len(idx)
        wall[idx], cpu[idx] = w, r.cpu_seconds / len(idx)
        extra = {c: sub.column(c) for c in REFINE_KEEP if c in sub.column_names}
        extra["refine_steps"] = np.full(len(idx), steps, np.int32)
        extra["refine_seconds"] = np.full(len(idx), w, np.float32)
        parts.append(grasp_table(
            r.hand, r.object_id, r.result.root_pose, r.result.q,
            source=sub.column("source")[0].as_py(),
            source_format=sub.column("source_format")[0].as_py(),
            version=sub.column("importer_version")[0].as_py(),
            split=sub.column("split")[0].as_py(), extra=extra))
    out = pa.concat_tables(parts)
    order = np.argsort(np.concatenate(rows), kind="stable")     # back to the input's row order
    return out.take(pa.array(order)), wall, cpu
