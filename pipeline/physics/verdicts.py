"""From per-grasp simulation results to the filter columns of a grasps file
(:data:`schemas.grasps.FILTER_COLUMNS`): ``stable`` by the protocol's rules, settled poses as
``root_t`` + ``root_quat``, the simulator and protocol hash."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import torch

from pipeline.core.arrow_columns import fixed_list_array
from pipeline.core.errors import SchemaError
from pipeline.geometry.rotations import matrix_to_quaternion
from pipeline.physics.stability import Protocol, simulator_name
from schemas.grasps import FILTER_COLUMN_NAMES, N_PUSHES


def assemble(table: pa.Table, parts: list[pa.Table], protocol: Protocol, dataset_mode: bool,
             simulator: str = "pybullet") -> pa.Table:
    """The input rows + the filter columns, in input order.

    ``stable`` = simulated ok, penetration of the input grasp ≤ ``max_penetration`` and
    displacement ≤ ``max_displacement`` (and, in dataset mode, drift ≤ ``max_drift``);
    ``stable_per_direction`` = the same with every push's displacement within it.
    """
    res = pa.concat_tables(parts).sort_by("row")
    rows = res.column("row").to_numpy()
    if not np.array_equal(rows, np.arange(table.num_rows)):
        raise SchemaError("the filter's unit results do not cover every row exactly once",
                          fix="delete the .parts folder beside the output and rerun")
    if res.column("grasp_id").to_pylist() != table.column("grasp_id").to_pylist():
        raise SchemaError("the filter's unit results belong to other grasps",
                          fix="delete the .parts folder beside the output and rerun")
    disp = res.column("displacement").to_numpy(zero_copy_only=False)
    drift = res.column("drift").to_numpy(zero_copy_only=False)
    push = res.column("push_displacement").combine_chunks().flatten().to_numpy(
        zero_copy_only=False).reshape(-1, N_PUSHES)
    ok = np.asarray(res.column("sim_status").to_pylist()) == "ok"
    ok &= res.column("penetration").to_numpy(zero_copy_only=False) <= protocol.max_penetration
    thr = protocol.max_displacement
    stable = ok & (disp <= thr)
    if dataset_mode:
        stable &= drift <= protocol.max_drift
    per_dir = ok & np.all(push <= thr, axis=1)
    T = res.column("root_settled").combine_chunks().flatten().to_numpy(
        zero_copy_only=False).reshape(-1, 4, 4).astype(np.float64)
    finite = np.isfinite(T).all(axis=(1, 2))
    quat = np.full((len(T), 4), np.nan, dtype=np.float32)
    if finite.any():
        quat[finite] = matrix_to_quaternion(torch.as_tensor(T[finite, :3, :3])).numpy()
    t = T[:, :3, 3].astype(np.float32)
    n = table.num_rows
    cols = {
        "stable": pa.array(stable),
        "stable_per_direction": pa.array(per_dir),
        "displacement": res.column("displacement"),
        "push_displacement": res.column("push_displacement"),
        "max_displacement": res.column("max_displacement"),
        "drift": res.column("drift"),
        "penetration": res.column("penetration"),
        "closing_sign": res.column("closing_sign"),
        "q_settled": res.column("q_settled"),
        "root_t_settled": fixed_list_array(t, 3),
        "root_quat_settled": fixed_list_array(quat, 4),
        "contacts_settled": res.column("contacts_settled"),
        "sim_status": res.column("sim_status"),
        "sim_message": res.column("sim_message"),
        "simulator": pa.array([simulator_name(simulator)] * n),
        "protocol_hash": pa.array([protocol.digest(simulator)] * n),
    }
    base = table.drop_columns([c for c in table.column_names if c in FILTER_COLUMN_NAMES])
    for name in FILTER_COLUMN_NAMES:
        base = base.append_column(name, cols[name])
    return base
