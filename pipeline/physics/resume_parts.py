"""Resume parts of a filter run: each finished work unit is written at once, atomically, as
``<out folder>/.<out name>.parts/unit-<uid>.parquet`` (:data:`PART_SCHEMA`), so a run that is
killed resumes where it stopped. ``run.json`` in the folder holds the run key — the grasp ids,
selection, protocol and unit size the parts were computed for; parts of another run are
discarded. The folder is removed once the output is written."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.core.atomic import atomic_path
from pipeline.physics.runner import RowResult
from pipeline.physics.stability import Protocol
from schemas.grasps import N_PUSHES

PART_SCHEMA = pa.schema([
    pa.field("row", pa.int64(), nullable=False),
    pa.field("grasp_id", pa.string(), nullable=False),
    pa.field("push_displacement", pa.list_(pa.float32(), N_PUSHES), nullable=False),
    pa.field("displacement", pa.float32(), nullable=False),
    pa.field("max_displacement", pa.float32(), nullable=False),
    pa.field("drift", pa.float32(), nullable=False),
    pa.field("penetration", pa.float32(), nullable=False),
    pa.field("closing_sign", pa.list_(pa.int8()), nullable=False),
    pa.field("q_settled", pa.list_(pa.float32()), nullable=False),
    pa.field("root_settled", pa.list_(pa.float32(), 16), nullable=False),
    pa.field("contacts_settled", pa.int32(), nullable=False),
    pa.field("sim_status", pa.string(), nullable=False),
    pa.field("sim_message", pa.string(), nullable=False),
])


def parts_folder(out: Path) -> Path:
    """Where the parts of the run writing ``out`` live."""
    return out.parent / f".{out.name}.parts"


def run_key(grasp_ids: np.ndarray, selection: dict, protocol: Protocol, chunk: int,
            sign_points: int) -> str:
    """What the parts on disk were computed for: rows, protocol, unit size."""
    h = hashlib.sha256()
    h.update("\0".join(grasp_ids.tolist()).encode())
    h.update(json.dumps({"sel": selection, "protocol": protocol.digest(), "chunk": chunk,
                         "sign_points": sign_points, "parts": PART_SCHEMA.to_string()},
                        sort_keys=True).encode())
    return h.hexdigest()


def part_table(rows: list[tuple[RowResult, np.ndarray, float, str, int]]) -> pa.Table:
    """One unit's rows: (result, closing sign (J,), penetration m, grasp id, J) each."""
    cols: dict[str, list] = {f.name: [] for f in PART_SCHEMA}
    for res, sign, pen, gid, n_j in rows:
        cols["row"].append(res.row)
        cols["grasp_id"].append(gid)
        cols["penetration"].append(pen)
        cols["closing_sign"].append(sign.astype(np.int8).tolist())
        cols["sim_status"].append(res.status)
        cols["sim_message"].append(res.message)
        r = res.result
        if r is not None:
            cols["push_displacement"].append(r.push_displacement.tolist())
            cols["displacement"].append(r.displacement)
            cols["max_displacement"].append(r.max_displacement)
            cols["drift"].append(r.drift)
            cols["q_settled"].append(np.asarray(r.q_settled, np.float32).tolist())
            cols["root_settled"].append(np.asarray(r.root_settled, np.float32).ravel().tolist())
            cols["contacts_settled"].append(int(r.contacts))
        else:
            nan = float("nan")
            cols["push_displacement"].append([nan] * N_PUSHES)
            cols["displacement"].append(nan)
            cols["max_displacement"].append(nan)
            cols["drift"].append(nan)
            cols["q_settled"].append([nan] * n_j)
            cols["root_settled"].append([nan] * 16)
            cols["contacts_settled"].append(-1)
    return pa.table(cols, schema=PART_SCHEMA)


class ResumeParts:
    """The parts folder of one run: opened with its key (parts of another key are discarded),
    written unit by unit, read back whole.

    Args:
        folder: :func:`parts_folder` of the output.
        key: :func:`run_key` of the run.
        record: what ``run.json`` records beside the key (selection, protocol).
    """

    def __init__(self, folder: Path, key: str, record: dict[str, Any]) -> None:
        self.folder = Path(folder)
        run_file = self.folder / "run.json"
        if self.folder.exists():
            try:
                same = json.loads(run_file.read_text()).get("key") == key
            except (OSError, ValueError):
                same = False
            if not same:
                shutil.rmtree(self.folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        if not run_file.exists():
            tmp = run_file.with_suffix(".tmp")
            tmp.write_text(json.dumps({"key": key, **record}, sort_keys=True))
            tmp.replace(run_file)

    def tables(self) -> list[pa.Table]:
        """Every readable part of the current schema (anything else is removed)."""
        out = []
        for p in sorted(self.folder.glob("unit-*.parquet")):
            try:
                t = pq.read_table(p)
            except (pa.ArrowInvalid, OSError):
                p.unlink()            # cannot happen with atomic writes; be safe anyway
                continue
            if t.schema.remove_metadata().equals(PART_SCHEMA):
                out.append(t)
            else:
                p.unlink()
        return out

    def done_rows(self) -> set[int]:
        """Rows some part already holds."""
        parts = self.tables()
        return set(np.concatenate([p.column("row").to_numpy() for p in parts]).tolist()) \
            if parts else set()

    def write(self, uid: int, rows: list[tuple[RowResult, np.ndarray, float, str, int]]) -> None:
        """Publish one finished unit (atomic)."""
        with atomic_path(self.folder / f"unit-{uid:06d}.parquet") as tmp:
            pq.write_table(part_table(rows), tmp)

    @staticmethod
    def remove_folder(folder: Path) -> None:
        """Delete a parts folder (after the output is written)."""
        shutil.rmtree(folder, ignore_errors=True)

