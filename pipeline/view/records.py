"""Rows of a grasps file (``schemas/grasps.py``, any stage's: import, augment, filter, sample,
evaluate) as plain records, and the verdict a viewer colours them by.

A :class:`GraspRecord` holds what one row says about one grasp, with the columns a file may
lack as None: the filter's verdict columns (``stable``, displacement, penetration, the settled
pose), the sampler's (predicted link poses, IK convergence and residuals). Poses are in the
object frame (the object mesh's own coordinates), metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import torch

from pipeline.core.arrow_columns import fixed_column, list_column
from pipeline.geometry.rotations import quaternion_to_matrix
from pipeline.grasps.table import pose_matrices

# verdicts, in legend order
STABLE = "stable"
PENETRATION = "penetration failure"
DISPLACEMENT = "displacement failure"
IK_FAILURE = "IK failure"
SIM_ERROR = "simulation error"
UNTESTED = "not simulated"
VERDICTS = (STABLE, PENETRATION, DISPLACEMENT, IK_FAILURE, SIM_ERROR, UNTESTED)


@dataclass(frozen=True)
class GraspRecord:
    """One row of a grasps file.

    ``root_pose`` (4, 4) places the hand's root frame in the object frame (m); ``q`` (J,) the
    joints in canonical order as stored (rad | m). Optional parts are None when the file has no
    such column: ``stable`` … ``root_pose_settled`` come from the filter, ``ik_converged`` …
    ``link_pose_pred`` from the sampler.
    """

    row: int                                  # row number in the file
    grasp_id: str
    hand: str
    object_id: str
    source: str                               # e.g. the import's file, ``augment``, ``evaluate:full-s1.25``
    source_format: str
    root_pose: np.ndarray                     # (4, 4) float64
    q: np.ndarray                             # (J,) float64
    stable: bool | None = None
    sim_status: str | None = None
    displacement: float | None = None         # m
    penetration: float | None = None          # m, deepest hand sample inside the object
    q_settled: np.ndarray | None = None       # (J,) after the test
    root_pose_settled: np.ndarray | None = None  # (4, 4) after the test
    ik_converged: bool | None = None
    ik_position_error_mean: float | None = None  # mm
    link_pose_pred: np.ndarray | None = None  # (L, 6) [t m, axis-angle rad], object frame
    guidance: float | None = None
    partial_view: int | None = None

    @property
    def condition(self) -> str:
        """The grasp's condition label: the evaluation's condition key for evaluate files
        (``source`` = ``evaluate:<key>``), else the source (the stage or the imported file)."""
        return self.source.removeprefix("evaluate:")


def _opt(table: pa.Table, name: str) -> list | None:
    return table.column(name).to_pylist() if name in table.column_names else None


def _poses(t: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """(n, 3) m + (n, 4) wxyz → (n, 4, 4) float64."""
    T = np.tile(np.eye(4), (len(t), 1, 1))
    T[:, :3, :3] = quaternion_to_matrix(torch.as_tensor(quat, dtype=torch.float64)).numpy()
    T[:, :3, 3] = t
    return T


def grasp_records(table: pa.Table) -> list[GraspRecord]:
    """Every row of a grasps table (one or several hands), in file order."""
    n = table.num_rows
    if n == 0:
        return []
    poses = pose_matrices(table)
    qv, qo = list_column(table.column("q"))
    q = [qv[qo[i]:qo[i + 1]].astype(np.float64) for i in range(n)]
    cols = {c: _opt(table, c) for c in ("stable", "sim_status", "displacement", "penetration",
                                         "ik_converged", "ik_position_error_mean", "guidance",
                                         "partial_view")}
    settled_q = settled_T = None
    if "q_settled" in table.column_names:
        sv, so = list_column(table.column("q_settled"))
        settled_q = [sv[so[i]:so[i + 1]].astype(np.float64) for i in range(n)]
        t = fixed_column(table.column("root_t_settled"), 3)
        quat = fixed_column(table.column("root_quat_settled"), 4)
        ok = np.isfinite(t).all(1) & np.isfinite(quat).all(1)
        settled_T = [None] * n
        if ok.any():
            Ts = _poses(t[ok], quat[ok])
            for k, i in enumerate(np.flatnonzero(ok)):
                settled_T[i] = Ts[k]
    pred = None
    if "link_pose_pred" in table.column_names:
        pv, po = list_column(table.column("link_pose_pred"))
        pred = [pv[po[i]:po[i + 1]].astype(np.float64).reshape(-1, 6) for i in range(n)]
    ids, hands, objs = (table.column(c).to_pylist() for c in ("grasp_id", "hand", "object"))
    srcs, fmts = table.column("source").to_pylist(), table.column("source_format").to_pylist()
    out = []
    for i in range(n):
        def get(c: str, i: int = i):
            v = cols[c]
            return None if v is None else v[i]
        out.append(GraspRecord(
            row=i, grasp_id=ids[i], hand=hands[i], object_id=objs[i], source=srcs[i],
            source_format=fmts[i], root_pose=poses[i], q=q[i], stable=get("stable"),
            sim_status=get("sim_status"), displacement=get("displacement"),
            penetration=get("penetration"),
            q_settled=None if settled_q is None else settled_q[i],
            root_pose_settled=None if settled_T is None else settled_T[i],
            ik_converged=get("ik_converged"),
            ik_position_error_mean=get("ik_position_error_mean"),
            link_pose_pred=None if pred is None else pred[i], guidance=get("guidance"),
            partial_view=get("partial_view")))
    return out


def verdict(rec: GraspRecord, penetration_tolerance: float) -> str:
    """What became of a grasp, one of :data:`VERDICTS`.

    ``IK failure``: the sampler's IK did not converge (the report's PF); otherwise, for a
    simulated grasp, ``stable``, ``simulation error`` (the simulation raised or crashed), or —
    a grasp that did not hold — ``penetration failure`` when its input pose put a hand sample
    deeper than ``penetration_tolerance`` m into the object, else ``displacement failure`` (the
    object moved more than the protocol allows); ``not simulated`` for files without the
    filter's columns (imports, ``augment``, ``sample`` before ``filter``).
    """
    if rec.ik_converged is False:
        return IK_FAILURE
    if rec.stable is None:
        return UNTESTED
    if rec.stable:
        return STABLE
    if rec.sim_status not in (None, "ok"):
        return SIM_ERROR
    if rec.penetration is not None and rec.penetration > penetration_tolerance:
        return PENETRATION
    return DISPLACEMENT

