"""``somo-data filter``: the ``filter`` DVC stage — every grasp through the pybullet stability
test (protocol: :mod:`pipeline.physics.stability`, parameters ``filter.protocol`` in ``params.yaml``).

Reads a grasps Parquet (``schemas/grasps.py``), the hands store and the objects store; writes a
grasps Parquet with every selected input row kept and the filter columns added
(``FILTER_COLUMNS``; ``stable`` marks the dataset). Work is split into units of ``filter.chunk``
grasps of one (hand, object) pair; each finished unit is written at once to
``.<out>.parts/`` (atomically), so a run that is killed resumes where it stopped and the final
file equals an uninterrupted run's (every test starts from the same saved world state). The
parts folder is removed when the output is written.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import torch
import typer
from tqdm import tqdm

from pipeline.core.atomic import atomic_path
from pipeline.core.errors import InputError, ParamsError, SchemaError
from pipeline.physics.runner import PairAssets, RowResult, Unit, run_units
from pipeline.physics.closing_targets import (
    closing_geometry,
    closing_signs,
    closing_targets,
    penetration_depth,
)
from pipeline.hands.folder import content_hash
from pipeline.hands.model import load_hand
from pipeline.hands.store import StoredHand, open_hands_store, read_hand
from pipeline.hands.kinematics import HandKinematics
from pipeline.objects.store import StoredObject, open_objects_store, read_object
from pipeline.core.params import option_or_param, param
from pipeline.physics.assets import (
    object_body_parts,
    physics_hand_urdf,
    write_parts_obj,
)
from pipeline.geometry.rotations import matrix_to_quaternion, quaternion_to_matrix
from pipeline.physics.stability import PUSH_ORDER, Protocol, simulator_name
from schemas.grasps import (
    FILTER_COLUMN_NAMES,
    N_PUSHES,
    list_column,
    read_grasps,
    write_grasps,
)
from stages.common import context, echo, reports_errors, stderr_is_tty, user_path, warn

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
SIGN_POINTS = 32          # surface samples per link for the closing-direction test
TARGET_BATCH = 64         # grasps per batch for closing signs / penetration


# --------------------------------------------------------------------------- inputs


def load_protocol(params: dict[str, Any], root: Path) -> Protocol:
    raw = param(params, "filter.protocol", dict, root=root)
    try:
        return Protocol.from_dict(raw)
    except KeyError as e:
        raise ParamsError(f"unknown filter.protocol key(s) {e.args[0]}", path=root / "params.yaml",
                          fix="use the keys of Protocol in pipeline/physics/stability.py") from None
    except (TypeError, ValueError) as e:
        raise ParamsError(f"bad filter.protocol value ({e})", path=root / "params.yaml",
                          fix="give numbers for every filter.protocol key") from None


def hand_folder(sh: StoredHand, hands_dir: Path, root: Path, store: Path) -> Path:
    """The folder the hands store built ``sh`` from, checked by content hash."""
    urdf = (root / sh.attrs["urdf"]).resolve()
    candidates = [hands_dir / sh.name] + [p for p in urdf.parents if p.name == sh.name]
    for c in candidates:
        if c.is_dir() and content_hash(c) == sh.attrs["content_hash"]:
            return c
    raise SchemaError(f"hand {sh.name!r}: no folder with the content the hands store was built "
                      f"from (looked at {', '.join(str(c) for c in candidates[:3])})",
                      path=store, fix="rerun `somo-data hands build` after changing a hand folder")


def pose_matrices(table: pa.Table) -> np.ndarray:
    """(N, 4, 4) float64 root poses in the object frame from root_t / root_quat."""
    t = table.column("root_t").combine_chunks().flatten().to_numpy().reshape(-1, 3)
    qu = table.column("root_quat").combine_chunks().flatten().to_numpy().reshape(-1, 4).copy()
    T = np.tile(np.eye(4), (len(t), 1, 1))
    T[:, :3, :3] = quaternion_to_matrix(torch.as_tensor(qu, dtype=torch.float64)).numpy()
    T[:, :3, 3] = t
    return T


def q_matrix(table: pa.Table) -> np.ndarray:
    """(N, J) float64 from the q column (every row of one hand has the same J)."""
    v, o = list_column(table.column("q"))
    return v.astype(np.float64).reshape(len(o) - 1, -1) if len(o) > 1 else np.zeros((0, 0))


def run_key(grasp_ids: np.ndarray, selection: dict, protocol: Protocol, chunk: int,
            sign_points: int) -> str:
    """What the parts on disk were computed for: rows, protocol, unit size."""
    h = hashlib.sha256()
    h.update("\0".join(grasp_ids.tolist()).encode())
    h.update(json.dumps({"sel": selection, "protocol": protocol.digest(), "chunk": chunk,
                         "sign_points": sign_points, "parts": PART_SCHEMA.to_string()},
                        sort_keys=True).encode())
    return h.hexdigest()


# --------------------------------------------------------------------------- parts


def _part_table(rows: list[tuple[RowResult, np.ndarray, float, str, int]]) -> pa.Table:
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


def _read_parts(parts_dir: Path) -> list[pa.Table]:
    out = []
    for p in sorted(parts_dir.glob("unit-*.parquet")):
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


# --------------------------------------------------------------------------- assembling


def assemble(table: pa.Table, parts: list[pa.Table], protocol: Protocol, dataset_mode: bool
             ) -> pa.Table:
    """The input rows + the filter columns, in input order."""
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
        "root_t_settled": pa.FixedSizeListArray.from_arrays(pa.array(t.ravel()), 3),
        "root_quat_settled": pa.FixedSizeListArray.from_arrays(pa.array(quat.ravel()), 4),
        "contacts_settled": res.column("contacts_settled"),
        "sim_status": res.column("sim_status"),
        "sim_message": res.column("sim_message"),
        "simulator": pa.array([simulator_name()] * n),
        "protocol_hash": pa.array([protocol.digest()] * n),
    }
    base = table.drop_columns([c for c in table.column_names if c in FILTER_COLUMN_NAMES])
    for name in FILTER_COLUMN_NAMES:
        base = base.append_column(name, cols[name])
    return base


# --------------------------------------------------------------------------- the stage


def _closer(sh: StoredHand) -> tuple[HandKinematics, Any, np.ndarray]:
    """(kinematics, closing geometry, all surface points (L, K, 3)) of a hand, built once."""
    kin = HandKinematics(sh.kinematic_spec())
    pts = np.asarray(sh.arrays["link_points"][..., :3], dtype=np.float32)      # (L, K, 3)
    step = max(1, pts.shape[1] // SIGN_POINTS)
    geom = closing_geometry(kin, pts[:, ::step], sh.arrays["joint_axis"], sh.attrs["joint_types"])
    return kin, geom, pts


def _targets(closer: tuple, sh: StoredHand, obj: StoredObject, q: np.ndarray,
             root_pose: np.ndarray, protocol: Protocol
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(sign (n, J), penetration (n,), outer_q (n, J), inner_q (n, J)) for one pair."""
    kin, geom, pts = closer
    sdf = obj.sdf()
    signs, pens = [], []
    for i in range(0, len(q), TARGET_BATCH):
        sl = slice(i, i + TARGET_BATCH)
        signs.append(closing_signs(geom, q[sl], root_pose[sl], sdf, protocol.closing_min_cos))
        pens.append(penetration_depth(kin, pts, q[sl], root_pose[sl], sdf))
    sign = np.concatenate(signs) if signs else np.zeros(q.shape, np.int8)
    pen = np.concatenate(pens) if pens else np.zeros(len(q), np.float32)
    outer, inner = closing_targets(q, sign, sh.arrays["joint_lower"], sh.arrays["joint_upper"],
                                   protocol.open_fraction, protocol.squeeze_fraction)
    return sign, pen, outer, inner


def default_workers() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


@reports_errors
def filter_grasps(grasps: Annotated[Path | None, typer.Option(
                      help="grasps Parquet to test [params: filter.input]")] = None,
                  out: Annotated[Path | None, typer.Option(
                      help="output Parquet [params: filter.out; with --hand/--object/--limit "
                           "a suffixed name beside it]")] = None,
                  hand: Annotated[str | None, typer.Option(help="only this hand's grasps")]
                  = None,
                  object_id: Annotated[str | None, typer.Option(
                      "--object", help="only grasps of this object (<dataset>+<name>)")] = None,
                  limit: Annotated[int | None, typer.Option(
                      help="only the first N selected grasps")] = None,
                  workers: Annotated[int | None, typer.Option(
                      help="worker processes [params: filter.workers; 0 = every core]")] = None,
                  dataset_mode: Annotated[bool | None, typer.Option(
                      "--dataset-mode/--no-dataset-mode",
                      help="also require the object within max_drift of its start "
                           "[params: filter.dataset_mode]")] = None,
                  ) -> None:
    """The ``filter`` stage: simulate every grasp (pybullet) and mark the stable ones."""
    t0 = time.perf_counter()
    root, params = context()
    src = user_path(grasps, root) if grasps is not None else param(params, "filter.input",
                                                                   Path, root=root)
    hands_store = param(params, "hands.store", Path, root=root)
    objects_store = param(params, "objects.store", Path, root=root)
    hands_dir = param(params, "hands.dir", Path, root=root)
    cache = param(params, "filter.cache", Path, root=root)
    chunk = param(params, "filter.chunk", int, root=root)
    protocol = load_protocol(params, root)
    n_workers = option_or_param(workers, params, "filter.workers", int, root=root)
    n_workers = n_workers if n_workers > 0 else default_workers()
    ds_mode = option_or_param(dataset_mode, params, "filter.dataset_mode", bool, root=root)
    if limit is not None and limit < 1:
        raise ParamsError(f"--limit must be >= 1, got {limit}", fix="pass a positive --limit")
    if chunk < 1:
        raise ParamsError(f"filter.chunk must be >= 1, got {chunk}", path=root / "params.yaml",
                          fix="set a positive filter.chunk")

    table, meta = read_grasps(src, hands_store)
    hand_names = open_hands_store(hands_store)
    if hand is not None:
        if hand not in hand_names:
            raise SchemaError(f"hand {hand!r} is not in the hands store (it has {hand_names})",
                              path=hands_store, fix="add its folder to data/hands/ and run "
                                                    "`somo-data hands build`")
        table = table.filter(pc.equal(table.column("hand"), hand))
        if not table.num_rows:
            raise InputError(f"no grasps of hand {hand!r}", path=src,
                             fix="choose a hand the file has: "
                                 f"{sorted(meta['hands'])}")
    if object_id is not None:
        table = table.filter(pc.equal(table.column("object"), object_id))
        if not table.num_rows:
            raise InputError(f"no grasps of object {object_id!r}"
                             + (f" for hand {hand!r}" if hand else ""), path=src,
                             fix="choose an object id the file has (somo-data grasps stats)")
    if limit is not None:
        table = table.slice(0, limit)
    if out is not None:
        dst = user_path(out, root)
    else:
        dst = param(params, "filter.out", Path, root=root)
        suffix = "".join(f".{s}" for s in (hand, object_id, f"first{limit}" if limit else None)
                         if s)
        if suffix:
            dst = dst.with_name(dst.stem + suffix.replace("+", "_") + dst.suffix)

    objects = sorted(set(table.column("object").to_pylist()))
    known = set(open_objects_store(objects_store))
    missing = [o for o in objects if o not in known]
    if missing:
        raise InputError(f"object(s) {missing[:5]} of the grasps are not in the objects store "
                         f"{objects_store}", path=src,
                         fix="add their mesh folders to data/objects/ and run "
                             "`somo-data objects build`")
    selection = {"hand": hand, "object": object_id, "limit": limit, "dataset_mode": ds_mode,
                 "source": str(src)}
    ids = table.column("grasp_id").to_numpy(zero_copy_only=False)
    key = run_key(ids, selection, protocol, chunk, SIGN_POINTS)
    parts_dir = dst.parent / f".{dst.name}.parts"
    run_file = parts_dir / "run.json"
    if parts_dir.exists():
        try:
            same = json.loads(run_file.read_text()).get("key") == key
        except (OSError, ValueError):
            same = False
        if not same:
            shutil.rmtree(parts_dir)
    parts_dir.mkdir(parents=True, exist_ok=True)
    if not run_file.exists():
        tmp = run_file.with_suffix(".tmp")
        tmp.write_text(json.dumps({"key": key, "selection": selection,
                                   "protocol": protocol.__dict__}, sort_keys=True))
        tmp.replace(run_file)
    done_parts = _read_parts(parts_dir)
    done_rows = set(np.concatenate([p.column("row").to_numpy() for p in done_parts]).tolist()) \
        if done_parts else set()

    # units: rows grouped by (hand, object), in input order within a pair, chunked
    hand_col = table.column("hand").to_numpy(zero_copy_only=False)
    obj_col = table.column("object").to_numpy(zero_copy_only=False)
    pairs = sorted(set(zip(hand_col.tolist(), obj_col.tolist())))
    unit_rows: list[tuple[tuple[str, str], np.ndarray]] = []
    for pr in pairs:
        idx = np.flatnonzero((hand_col == pr[0]) & (obj_col == pr[1]))
        for i in range(0, len(idx), chunk):
            unit_rows.append((pr, idx[i:i + chunk]))
    todo = [(uid, pr, r) for uid, (pr, r) in enumerate(unit_rows)
            if not set(r.tolist()) <= done_rows]
    n_done = table.num_rows - sum(len(r) for _, _, r in todo)
    if done_rows:
        echo(f"resuming: {n_done} of {table.num_rows} grasps already tested "
             f"({len(unit_rows) - len(todo)} of {len(unit_rows)} units)")

    # assets and targets for the units still to run
    T_all = pose_matrices(table)
    units: list[Unit] = []
    extras: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}  # uid -> sign, pen, ids
    assets: dict[tuple[str, str], PairAssets] = {}
    stored_hands: dict[str, StoredHand] = {}
    stored_objects: dict[str, StoredObject] = {}
    physics_dir = cache
    physics_hands: dict[str, Any] = {}
    hull_cap = param(params, "filter.hull_vertices", int, root=root)
    t_prep = time.perf_counter()
    for pr in sorted({p for _, p, _ in todo}):
        h, o = pr
        if h not in stored_hands:
            stored_hands[h] = read_hand(hands_store, h)
        if o not in stored_objects:
            stored_objects[o] = read_object(objects_store, o)
        sh, so = stored_hands[h], stored_objects[o]
        if h not in physics_hands:
            folder = hand_folder(sh, hands_dir, root, hands_store)
            physics_hands[h] = physics_hand_urdf(load_hand(folder, h), physics_dir, hull_cap)
        body = object_body_parts(so.arrays["hull_vertices"][...], so.arrays["hull_faces"][...],
                                 so.arrays["hull_offsets"][...], float(so.attrs["density"]),
                                 hull_cap)
        if body.mass <= 0 or not body.parts:
            raise InputError(f"object {o!r} has no collision volume in the objects store",
                             path=objects_store,
                             fix="check its mesh (somo-data objects build reports it)")
        assets[pr] = PairAssets(physics_hands[h], body, write_parts_obj(body, physics_dir))
        units += [Unit(uid, pr, r) for uid, p, r in todo if p == pr]
    closers: dict[str, Any] = {}

    def prepare(u: Unit) -> Unit:
        """Closing signs, start/target joints and penetration of one unit (main process)."""
        h, o = u.pair
        sh, so = stored_hands[h], stored_objects[o]
        if h not in closers:
            closers[h] = _closer(sh)
        q = q_matrix(table.take(pa.array(u.rows)))
        sign, pen, outer, inner = _targets(closers[h], sh, so, q, T_all[u.rows], protocol)
        extras[u.uid] = (sign, pen, ids[u.rows])
        return Unit(u.uid, u.pair, u.rows, outer, inner, np.linalg.inv(T_all[u.rows]))
    t_prep = time.perf_counter() - t_prep

    n_todo = sum(len(u.rows) for u in units)
    buffers: dict[int, list[RowResult]] = {u.uid: [] for u in units}
    by_uid = {u.uid: u for u in units}
    counts = {"ok": 0, "error": 0, "crashed": 0}
    bar = tqdm(total=n_todo, unit="grasp", desc="filter", disable=not stderr_is_tty() or not
               n_todo, dynamic_ncols=True)

    def on_row(uid: int, res: RowResult) -> None:
        buffers[uid].append(res)
        counts[res.status] += 1
        if res.status != "ok":
            warn(f"grasp row {res.row} ({ids[res.row]}, {by_uid[uid].pair[0]} on "
                 f"{by_uid[uid].pair[1]}): {res.status}: {res.message}")
        bar.update(1)

    def on_unit(uid: int) -> None:
        u = by_uid[uid]
        sign, pen, gids = extras[uid]
        pos = {int(r): i for i, r in enumerate(u.rows.tolist())}
        rows = [(res, sign[pos[res.row]], float(pen[pos[res.row]]), str(gids[pos[res.row]]),
                 sign.shape[1]) for res in sorted(buffers.pop(uid), key=lambda x: x.row)]
        with atomic_path(parts_dir / f"unit-{uid:06d}.parquet") as tmp:
            pq.write_table(_part_table(rows), tmp)

    t_sim = time.perf_counter()
    if units:
        threads = torch.get_num_threads()
        torch.set_num_threads(1)          # the main process shares the cores with the workers
        try:
            run_units(units, assets, protocol.__dict__, workers=n_workers, log_dir=parts_dir,
                      prepare=prepare, on_row=on_row, on_unit=on_unit)
        finally:
            torch.set_num_threads(threads)
    bar.close()
    t_sim = time.perf_counter() - t_sim

    result = assemble(table, _read_parts(parts_dir), protocol, ds_mode)
    filt_meta = {"protocol": protocol.__dict__, "protocol_hash": protocol.digest(),
                 "simulator": simulator_name(), "dataset_mode": ds_mode,
                 "push_order": list(PUSH_ORDER), "input": str(src), "selection": selection}
    extra = {k: v for k, v in meta.items() if k not in ("schema", "schema_version", "pose_repr",
                                                         "frames", "hands")}
    extra["filter"] = filt_meta
    write_grasps(result, dst, meta["hands"], extra=extra)
    shutil.rmtree(parts_dir, ignore_errors=True)

    stable = result.column("stable").to_numpy(zero_copy_only=False)
    echo(f"filter: {result.num_rows} grasps → {dst}")
    for h in sorted(set(hand_col.tolist())):
        m = hand_col == h
        echo(f"  {h:<24} stable {int(stable[m].sum()):>6} / {int(m.sum()):<6} "
             f"({100 * stable[m].mean():.1f} %)")
    rate = n_todo / t_sim if t_sim > 0 and n_todo else 0.0
    echo(f"  simulated {n_todo} grasps in {t_sim:.1f} s ({rate:.2f} grasps/s, {n_workers} "
         f"worker(s)); setup {t_prep:.1f} s; total {time.perf_counter() - t0:.1f} s; "
         f"errors {counts['error']}, crashed {counts['crashed']}")
