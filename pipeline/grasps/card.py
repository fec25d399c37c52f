"""The dataset card: what a grasps dataset holds, read before training on it.

From the filter output(s) of a dataset — the synthesised grasps and, when the pipeline grew it,
the grown ones (``origin``: which file a row came from) — per hand and per (hand, object): grasps
tested, stable grasps, yield (stable / tested), diversity of the stable grasps (SOMO's Div.:
:func:`pipeline.grasps.diversity.diversity`, rad, and metres for prismatic joints); the growth's
own yield (stable grown grasps / grown grasps) and diversity; the distributions of the input
grasps' penetration and of the test's displacement (histograms, stable and not); the simulator,
the protocol and its hash; the CPU time the files record for their stages.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pyarrow as pa

from pipeline.grasps.diversity import diversity
from pipeline.grasps.table import q_matrix

PENETRATION_BINS_MM = (0.0, 0.5, 1.0, 2.0, 3.0, 5.0, 10.0, 20.0, np.inf)
DISPLACEMENT_BINS_MM = (0.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0, 500.0, np.inf)


def _rate(num: int, den: int) -> float | None:
    return round(100.0 * num / den, 2) if den else None


def _finite(v: float) -> float | None:
    return None if not np.isfinite(v) else round(float(v), 5)


def _histogram(values_mm: np.ndarray, stable: np.ndarray, bins: tuple[float, ...]) -> dict:
    edges = np.asarray(bins, np.float64)
    return {"edges_mm": [None if not np.isfinite(e) else e for e in bins],
            "stable": np.histogram(values_mm[stable], edges)[0].tolist(),
            "not_stable": np.histogram(values_mm[~stable], edges)[0].tolist()}


def _div(table: pa.Table, mask: np.ndarray, hand: dict[str, Any]) -> tuple[float, float]:
    if mask.sum() < 2:
        return float("nan"), float("nan")
    q = q_matrix(table.filter(pa.array(mask)))
    names = hand["joint_names"]
    dof = [names.index(n) for n in hand["dof_names"]]
    return diversity(q, hand["joint_types"], dof)


def dataset_card(table: pa.Table, origin: np.ndarray, hands: dict[str, dict[str, Any]], *,
                 files: list[dict[str, Any]], filter_meta: dict[str, Any]) -> dict[str, Any]:
    """The card (a JSON-able dict) of the filtered ``table``.

    Args:
        origin: (n,) per row the index of the file it came from (0: the synthesised set,
            1: the grown set, ...), in ``files`` order.
        hands: hand → {"joint_names", "joint_types", "dof_names"} (the hands store's).
        files: per file {"file", "role", "rows", "kept", "cpu_seconds"...} as gathered.
        filter_meta: the ``filter`` metadata of the first file (simulator, protocol, hash).
    """
    stable = np.asarray(table.column("stable").to_pylist(), bool)
    hand = np.asarray(table.column("hand").to_pylist())
    obj = np.asarray(table.column("object").to_pylist())
    grown = origin > 0
    out_hands = {}
    for h in sorted(set(hand.tolist())):
        m = hand == h
        d_rad, d_m = _div(table, m & stable, hands[h])
        s_rad, _ = _div(table, m & stable & ~grown, hands[h])
        g_rad, _ = _div(table, m & stable & grown, hands[h])
        objects = {o: {"grasps": int((m & (obj == o)).sum()),
                       "stable": int((m & (obj == o) & stable).sum())}
                   for o in sorted(set(obj[m].tolist()))}
        for v in objects.values():
            v["yield_pct"] = _rate(v["stable"], v["grasps"])
        out_hands[h] = {
            "grasps": int(m.sum()), "stable": int((m & stable).sum()),
            "yield_pct": _rate(int((m & stable).sum()), int(m.sum())),
            "synthesised": {"grasps": int((m & ~grown).sum()),
                            "stable": int((m & ~grown & stable).sum()),
                            "yield_pct": _rate(int((m & ~grown & stable).sum()),
                                               int((m & ~grown).sum())),
                            "diversity_rad": _finite(s_rad)},
            "grown": {"grasps": int((m & grown).sum()), "stable": int((m & grown & stable).sum()),
                      "yield_pct": _rate(int((m & grown & stable).sum()), int((m & grown).sum())),
                      "diversity_rad": _finite(g_rad)},
            "diversity_rad": _finite(d_rad), "diversity_m": _finite(d_m),
            "objects": objects}
    pen = np.asarray(table.column("penetration").to_pylist(), np.float64) * 1e3
    disp = np.asarray(table.column("displacement").to_pylist(), np.float64) * 1e3
    cpu = sum(float(f.get("cpu_seconds") or 0.0) for f in files)
    n_stable = int(stable.sum())
    return {
        "grasps": int(table.num_rows), "stable": n_stable,
        "yield_pct": _rate(n_stable, int(table.num_rows)),
        "hands": out_hands, "files": files,
        "cpu_seconds": round(cpu, 1) if cpu else None,
        "stable_per_cpu_minute": round(60.0 * n_stable / cpu, 2) if cpu else None,
        "penetration": _histogram(pen, stable, PENETRATION_BINS_MM),
        "displacement": _histogram(disp, stable, DISPLACEMENT_BINS_MM),
        "simulator": filter_meta.get("simulator"), "protocol": filter_meta.get("protocol"),
        "protocol_hash": filter_meta.get("protocol_hash"),
        "dataset_mode": filter_meta.get("dataset_mode"),
    }
