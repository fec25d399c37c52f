"""CMap-era torch files in: GenDexGrasp CMapDataset, D(R,O) CMapDataset_filtered and MultiDex
``torch.save`` files of ``{'info': ..., 'metadata': [tuple, ...]}`` (layouts:
:mod:`pipeline.grasps.cmap_formats`) → one grasps Parquet (:mod:`schemas.grasps`), a rejects
Parquet that lists every row not imported and why, and — for 4-tuple sources — the contact maps in
``<out stem>.cmap.zarr``. Nothing is dropped silently.

Files are read by :mod:`pipeline.grasps.torch_file` (as safe as ``torch.load(weights_only=True)``,
about 10× faster on 10⁵ small tensors).
"""

from __future__ import annotations

import math
import shutil
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import zarr

from pipeline.core.arrow_columns import fixed_list_array, list_array, take_strings
from pipeline.core.atomic import atomic_path
from pipeline.core.errors import InputError
from pipeline.core.paths import relative_to_root
from pipeline.core.provenance import package_version
from pipeline.grasps.cmap_formats import (
    IMPORTER_REVISION,
    LAYOUTS,
    Layout,
    choose_layout,
    expected_lengths,
    limit_excess,
    matrix_to_quat,
    mimic_residuals,
    not_rotation,
    rot6d_report,
    rotation_to_matrix,
    split_vectors,
)
from pipeline.grasps.store import write_grasps, write_rejects
from pipeline.grasps.torch_file import (
    REASON_LENGTH,
    REASON_LIMITS,
    REASON_MALFORMED,
    REASON_NONFINITE,
    REASON_ROTATION,
    REASON_UNKNOWN,
    Rows,
    TorchFile,
    no_gc,
    to_plain,
    unpack_rows,
)
from pipeline.hands.store import StoredHand, open_hands_store, read_hand
from pipeline.store.zarr_groups import raw_chunk_writer
from schemas.core import validate_group
from schemas.grasps import (
    CMAP_STORE,
    GRASPS_SCHEMA,
    REJECT_REASONS,
    REJECTS_SCHEMA,
    SPLITS,
    grasp_digests,
)

CMAP_CHUNK = 8192
MIMIC_TOL = 1e-6         # rad / m: a mimic residual above this counts as a violation


def importer_version() -> str:
    return package_version(f"cmap-import/{IMPORTER_REVISION}")


@dataclass
class HandStats:
    """What the importer measured on one hand's imported rows (printed, never acted on)."""

    rows: int = 0
    near_limit_values: int = 0          # outside the limits but within the tolerance
    near_limit_rows: int = 0
    near_limit_max: float = 0.0         # rad or m
    # mimic joint → [max residual, sum of residuals, rows seen, rows above MIMIC_TOL]
    mimic: dict[str, list] = field(default_factory=dict)


@dataclass
class ImportReport:
    source: str
    layout: Layout
    rows: int
    imported: int
    rejected: Counter
    robots: dict[str, tuple[str | None, int, int]]   # robot → (hand, rows, imported)
    hands: dict[str, HandStats]
    splits: Counter
    unassigned_objects: list[str]
    rot6d_off: tuple[int, float, float]              # rows > 1e-4 off, max norm err, max |cos|
    cast_rows: int                                   # q stored in another float type
    contact_maps: int
    out: Path
    rejects: Path
    cmap_path: Path | None
    seconds: float
    fast_reader: bool


def import_file(path: Path, *, hands_store: Path, hand_map: dict[str, str], forced: str | None,
                tolerance: float, split: dict[str, str] | None, out: Path, rejects: Path,
                project_root: Path) -> ImportReport:
    """Import one torch file (see module docstring); writes ``out``, ``rejects`` and, for
    4-tuple sources, ``<out stem>.cmap.zarr`` (a stale one is removed otherwise)."""
    t0 = time.perf_counter()
    path = Path(path)
    if not path.is_file():
        raise InputError("source file does not exist", path=path, fix="pass --source FILE.pt")
    store_names = open_hands_store(hands_store)
    for robot_name, h in hand_map.items():
        if h not in store_names:
            raise InputError(f"--hand-map {robot_name}={h}: hand {h!r} is not in the hands "
                             f"store (it has {store_names})", path=hands_store,
                             fix="map the robot to a hand of the store, or add the hand folder "
                                 "and run `somo-data hands build`")
    with no_gc():
        return _import_file(path, hands_store=hands_store, store_names=store_names,
                            hand_map=hand_map, forced=forced, tolerance=tolerance, split=split,
                            out=out, rejects=rejects, project_root=project_root, t0=t0)


def _import_file(path: Path, *, hands_store: Path, store_names: list[str],
                 hand_map: dict[str, str], forced: str | None, tolerance: float,
                 split: dict[str, str] | None, out: Path, rejects: Path, project_root: Path,
                 t0: float) -> ImportReport:
    tf = TorchFile(path)
    try:
        top = tf.obj
        if not isinstance(top, dict) or "metadata" not in top:
            kind = "a dict without 'metadata'" if isinstance(top, dict) else type(top).__name__
            raise InputError(f"holds {kind}; a CMap-style file is {{'info': ..., 'metadata': "
                             "[tuples]}", path=path,
                             fix="pass a CMapDataset / CMapDataset_filtered / MultiDex .pt file")
        rows_obj = top.pop("metadata")
        if not isinstance(rows_obj, (list, tuple)):
            raise InputError(f"'metadata' is a {type(rows_obj).__name__}, not a list of tuples",
                             path=path, fix="pass a CMapDataset / MultiDex .pt file")
        info = top.get("info")
        rows = unpack_rows(tf, rows_obj)
        del rows_obj, top
        return _import_rows(tf, rows, info, path=path, hands_store=hands_store,
                            store_names=store_names, hand_map=hand_map, forced=forced,
                            tolerance=tolerance, split=split, out=out, rejects=rejects,
                            project_root=project_root, t0=t0)
    finally:
        tf.close()


def _import_rows(tf: TorchFile, rows: Rows, info: Any, *, path: Path, hands_store: Path,
                 store_names: list[str], hand_map: dict[str, str], forced: str | None,
                 tolerance: float, split: dict[str, str] | None, out: Path, rejects: Path,
                 project_root: Path, t0: float) -> ImportReport:
    n = rows.n
    source = relative_to_root(path, project_root)
    if n == 0:
        raise InputError("'metadata' is empty: no grasp to import", path=path,
                         fix="pass a file with grasps")
    reason = np.zeros(n, np.int8)
    detail: dict[int, str] = dict(rows.detail)
    reason[list(rows.detail)] = REASON_MALFORMED

    # ---- robot → hand ------------------------------------------------------------------------
    robot_hand: list[str | None] = []
    for r in rows.robots:
        h = hand_map.get(r, r)
        robot_hand.append(h if h in store_names and r != "" else None)
    hands: dict[str, StoredHand] = {h: read_hand(hands_store, h)
                                    for h in sorted({h for h in robot_hand if h})}
    J = np.array([len(hands[h].attrs["joint_names"]) if h else -1 for h in robot_hand],
                 dtype=np.int64)
    unknown = (reason == 0) & (J[rows.robot] < 0)
    reason[unknown] = REASON_UNKNOWN
    unknown_names = Counter(rows.robots[c] for c in rows.robot[unknown].tolist())
    for i in np.flatnonzero(unknown).tolist():
        detail[i] = f"robot {rows.robots[rows.robot[i]]!r} has no hand"
    live = reason == 0
    if not live.any():
        if unknown_names:
            names = ", ".join(repr(r) for r, _ in unknown_names.most_common(5))
            raise InputError(f"robot(s) {names} have no hand in the hands store (it has "
                             f"{store_names})", path=path,
                             fix="pass --hand-map ROBOT=HAND (or set grasps.hand_map), or add "
                                 "the hand folder and run `somo-data hands build`")
        first = min(rows.detail)
        raise InputError(f"no row is a (q, object, robot) or (cmap, q, object, robot) tuple "
                         f"(row {first}: {rows.detail[first]})", path=path,
                         fix="pass a CMapDataset / CMapDataset_filtered / MultiDex .pt file")

    # ---- layout --------------------------------------------------------------------------------
    n_joints = np.where(live, J[rows.robot], -1)
    layout, fits = choose_layout(rows.arity, rows.q_len, n_joints, forced, path=path)
    if layout is None or not (fits & live).any():
        seen = []
        for c in np.unique(rows.robot[live]).tolist():
            lens = sorted(set(rows.q_len[live & (rows.robot == c)].tolist()))
            seen.append(f"robot {rows.robots[c]!r} (hand {robot_hand[c]}, {J[c]} joints) has "
                        f"q of length {lens[:4]}, expected "
                        + (str(LAYOUTS[forced].length(int(J[c]))) + f" for {forced}"
                           if forced else expected_lengths(int(J[c]))))
        raise InputError("no row has a q length that fits its hand: " + "; ".join(seen[:3]),
                         path=path, fix="attach the hand the data was made with (--hand-map "
                                        "ROBOT=HAND) or pass the right --format")
    bad_len = live & ~fits
    for i in np.flatnonzero(bad_len).tolist():
        c = int(rows.robot[i])
        if rows.arity[i] != layout.arity:
            reason[i] = REASON_MALFORMED
            detail[i] = (f"a {rows.arity[i]}-tuple in a {layout.name} file "
                         f"({layout.arity}-tuples)")
        else:
            reason[i] = REASON_LENGTH
            detail[i] = (f"q has {rows.q_len[i]} values; robot {rows.robots[c]!r} (hand "
                         f"{robot_hand[c]}) needs {layout.length(int(J[c]))} in a "
                         f"{layout.name} file")
    live &= fits

    # ---- per robot: gather, check, convert ---------------------------------------------------
    groups: list[dict[str, Any]] = []
    hand_stats: dict[str, HandStats] = {h: HandStats() for h in hands}
    rot_off = [0, 0.0, 0.0]
    cast_rows = 0
    for c in np.unique(rows.robot[live]).tolist():
        hname = robot_hand[c]
        assert hname is not None
        sh = hands[hname]
        names = list(sh.attrs["joint_names"])
        width = layout.length(len(names))
        idx = np.flatnonzero(live & (rows.robot == c))
        # float64/float16 sources are cast (reported: their round trip is not bit-exact)
        qfull, cast = tf.gather_f32(rows.q, idx, width, free=True)
        cast_rows += cast
        g = _check_group(qfull, idx, layout, sh, names, tolerance, reason, detail,
                         hand_stats[hname], rot_off)
        if g is not None:
            g["hand"] = hname
            groups.append(g)

    # ---- ids, order ------------------------------------------------------------------------------
    ok_idx = np.concatenate([g["idx"] for g in groups]) if groups else np.zeros(0, np.int64)
    order = np.argsort(ok_idx, kind="stable")
    sel = ok_idx[order]                                  # source indices, ascending
    M0 = len(sel)
    pos = np.empty(M0, np.int64)
    pos[order] = np.arange(M0)                           # group row → table row
    t = np.empty((M0, 3), np.float32)
    quat = np.empty((M0, 4), np.float32)
    rot = np.empty((M0, layout.rot_len), np.float32)
    hand_names = list(hands)
    hand_code = np.empty(M0, np.int64)
    lens = np.empty(M0, np.int64)
    start = 0
    for g in groups:
        p = pos[start:start + len(g["idx"])]
        start += len(g["idx"])
        t[p], quat[p], rot[p] = g["t"], g["quat"], g["rot"]
        hand_code[p] = hand_names.index(g["hand"])
        lens[p] = g["joints"].shape[1]
    offsets = np.concatenate([[0], np.cumsum(lens)])
    qv = np.empty(int(offsets[-1]), np.float32)
    start = 0
    for g in groups:
        p = pos[start:start + len(g["idx"])]
        start += len(g["idx"])
        qv[offsets[p][:, None] + np.arange(g["joints"].shape[1])] = g["joints"]
    del groups
    obj_code = rows.obj[sel]

    def digests() -> tuple[list[str], np.ndarray]:
        return grasp_digests(np.array(hand_names, dtype=object)[hand_code],
                             np.array(rows.objects, dtype=object)[obj_code], t, quat, qv,
                             offsets)

    # split of every object name: codes into SPLITS
    split_of_obj = np.array([SPLITS.index(split.get(o, "unassigned") if split else "unassigned")
                             for o in rows.objects], np.int64)

    # ---- contact maps (streamed) and files ---------------------------------------------------
    out_dir = out.parent
    cmap_path = out_dir / f"{out.name.removesuffix('.parquet')}.cmap.zarr"

    def write(keep: np.ndarray, contact_maps: str | None) -> None:
        _write_tables(rows=rows, reason=reason, detail=detail, sel=sel, keep=keep, ids=ids,
                      hand_code=hand_code, hand_names=hand_names, obj_code=obj_code,
                      split_code=split_of_obj[obj_code], t=t, quat=quat, rot=rot, qv=qv,
                      offsets=offsets, layout=layout, hands=hands, source=source,
                      out=out, rejects=rejects, contact_maps=contact_maps, info=info)

    keep = np.ones(M0, bool)
    n_maps = 0
    if not M0:
        _nothing_imported(reason, detail, path)
    if layout.has_contact_map:
        # the sidecar is published right after the Parquet that names it (both atomic); the
        # maps stream (I/O and numpy copies, GIL released) while the ids are hashed
        with atomic_path(cmap_path) as tmp:
            with ThreadPoolExecutor(max_workers=1) as pool:
                streaming = pool.submit(_stream_contact_maps, tf, rows, sel, tmp, out.name,
                                        reason, detail)
                ids, keys = digests()
                keep = streaming.result()
            n_maps = int(keep.sum())
            if not n_maps:
                _nothing_imported(reason, detail, path)
            g = zarr.open_group(str(tmp), mode="r+")
            g.create_array("grasp_key", data=keys[keep].astype(np.uint64),
                           chunks=(max(n_maps, 1),))
            validate_group({k: g[k] for k in g.array_keys()}, dict(g.attrs), CMAP_STORE,
                           path=cmap_path)
            write(keep, cmap_path.name)
    else:
        ids, keys = digests()
        write(keep, None)
    if not n_maps:
        if cmap_path.exists():  # outputs are rewritten completely: no stale sidecar
            shutil.rmtree(cmap_path)
        cmap_path = None  # type: ignore[assignment]

    imported = int(keep.sum())
    splits = Counter()
    unassigned: list[str] = []
    if imported:
        sc = split_of_obj[obj_code[keep]]
        splits = Counter({SPLITS[i]: int(c) for i, c in enumerate(np.bincount(sc, minlength=3))})
        if split is not None:
            gone = np.unique(obj_code[keep][sc == SPLITS.index("unassigned")])
            unassigned = sorted(rows.objects[i] for i in gone.tolist())
    rej = Counter(REJECT_REASONS[r - 1] for r in reason[reason > 0].tolist())
    robots_report = {}
    for c, r in enumerate(rows.robots):
        m = rows.robot == c
        if r == "" and not m.any():
            continue
        robots_report[r] = (robot_hand[c], int(m.sum()), 0)
    kept_src = sel[keep]
    for c, cnt in zip(*np.unique(rows.robot[kept_src], return_counts=True)):
        r = rows.robots[int(c)]
        robots_report[r] = (robots_report[r][0], robots_report[r][1], int(cnt))
    per_hand = np.bincount(hand_code[keep], minlength=len(hand_names))
    for h, st in hand_stats.items():
        st.rows = int(per_hand[hand_names.index(h)])
    return ImportReport(source, layout, n, imported, rej, robots_report, hand_stats, splits,
                        unassigned, (int(rot_off[0]), float(rot_off[1]), float(rot_off[2])),
                        cast_rows, n_maps, out, rejects, cmap_path,
                        time.perf_counter() - t0, tf.fast)


def _nothing_imported(reason: np.ndarray, detail: dict[int, str], path: Path) -> None:
    """Every row was rejected: the file is unusable (InputError, nothing written)."""
    counts = Counter(REJECT_REASONS[r - 1] for r in reason[reason > 0].tolist())
    first = int(np.flatnonzero(reason > 0)[0])
    raise InputError(f"no row can be imported ({', '.join(f'{k} {v}' for k, v in counts.items())};"
                     f" row {first}: {detail.get(first, '')})", path=path,
                     fix="check that the file, --format and --hand-map match the hands the data "
                         "was made with")


def _check_group(qfull: np.ndarray, idx: np.ndarray, layout: Layout, sh: StoredHand,
                 names: list[str], tolerance: float, reason: np.ndarray, detail: dict[int, str],
                 stats: HandStats, rot_off: list) -> dict[str, Any] | None:
    """Checks of one robot's rows (vectorised); marks rejects in ``reason``/``detail`` and
    returns the surviving rows: idx, t, rot (as stored), quat, joints."""
    t, rot, joints = split_vectors(qfull, layout)
    bad = ~np.isfinite(qfull).all(axis=1)
    for i in idx[bad].tolist():
        reason[i], detail[i] = REASON_NONFINITE, "q holds NaN or inf"
    ok = ~bad
    R = np.zeros((len(idx), 3, 3))
    if layout.rotation == "rot6d":
        rep = rot6d_report(rot)
        degenerate = ok & rep.bad
        for k in np.flatnonzero(degenerate).tolist():
            reason[idx[k]] = REASON_ROTATION
            detail[idx[k]] = (f"rot6d {np.round(rot[k].astype(float), 6).tolist()} has a zero or "
                              "two parallel columns")
        ok &= ~degenerate
    R[ok] = rotation_to_matrix(rot[ok], layout.rotation)
    notrot = ok & not_rotation(R)
    for k in np.flatnonzero(notrot).tolist():
        reason[idx[k]] = REASON_ROTATION
        detail[idx[k]] = "the root rotation does not decode to a rotation"
    ok &= ~notrot
    lo, hi = sh.arrays["joint_lower"], sh.arrays["joint_upper"]
    checked = np.array([ty != "continuous" for ty in sh.attrs["joint_types"]], dtype=np.float64)
    ex = limit_excess(joints, lo, hi, checked)
    beyond = ok & (ex > tolerance).any(axis=1)
    for k in np.flatnonzero(beyond).tolist():
        j = int(ex[k].argmax())
        reason[idx[k]] = REASON_LIMITS
        detail[idx[k]] = (f"{names[j]} = {float(joints[k, j]):.6g} is outside "
                          f"[{lo[j]:.6g}, {hi[j]:.6g}] by {ex[k, j]:.3g} (tolerance "
                          f"{tolerance:g})")
    ok &= ~beyond
    if not ok.any():
        return None
    near = ex[ok] > 0
    stats.near_limit_values += int(near.sum())
    stats.near_limit_rows += int(near.any(axis=1).sum())
    stats.near_limit_max = max(stats.near_limit_max, float(ex[ok].max(initial=0.0)))
    mimic = {k: (v[0], float(v[1]), float(v[2])) for k, v in sh.attrs["mimic"].items()}
    for m, res in mimic_residuals(joints[ok], names, mimic).items():
        acc = stats.mimic.setdefault(m, [0.0, 0.0, 0, 0])
        acc[0] = max(acc[0], float(res.max()))
        acc[1] += float(res.sum())
        acc[2] += len(res)
        acc[3] += int((res > MIMIC_TOL).sum())
    if layout.rotation == "rot6d":
        off = np.maximum(rep.norm_error[ok], rep.dot[ok])
        rot_off[0] += int((off > 1e-4).sum())
        rot_off[1] = max(rot_off[1], float(rep.norm_error[ok].max()))
        rot_off[2] = max(rot_off[2], float(np.nanmax(rep.dot[ok])))
    return {"idx": idx[ok], "t": t[ok], "rot": rot[ok], "quat": matrix_to_quat(R[ok]),
            "joints": joints[ok]}


def _stream_contact_maps(tf: TorchFile, rows: Rows, sel: np.ndarray, store: Path,
                         grasps_name: str, reason: np.ndarray,
                         detail: dict[int, str]) -> np.ndarray:
    """Write the contact maps of rows ``sel`` (source order) to a Zarr group at ``store``
    (arrays ``cmap`` (M, P) and ``row`` (M,); the caller adds ``grasp_key``), chunk by chunk
    (memory stays bounded); rows whose map holds NaN/inf are rejected instead.

    Returns:
        (len(sel),) bool: the row kept (its map is row ``keep[:i].sum()`` of the store).
    """
    shape = rows.cmap_shape
    assert shape is not None and rows.cmap is not None
    P = int(math.prod(shape))
    g = zarr.open_group(str(store), mode="w")
    arr = g.create_array("cmap", shape=(max(len(sel), 1), P), dtype="float32",
                         chunks=(CMAP_CHUNK, P), compressors=None)
    keep = np.ones(len(sel), bool)
    ready: list[np.ndarray] = []      # gathered maps not yet written, in order
    n_ready, written = 0, 0
    raw = raw_chunk_writer(arr)

    def flush(block: np.ndarray, at: int) -> None:
        if raw is not None and len(block) == CMAP_CHUNK and at % CMAP_CHUNK == 0:
            raw(at // CMAP_CHUNK, block)
        else:
            arr[at:at + len(block)] = block

    # two buffers, alternately filled and written (a chunk is written while the next is read)
    bufs = [np.empty((min(CMAP_CHUNK, len(sel)), P), np.float32) for _ in range(2)]
    with ThreadPoolExecutor(max_workers=1) as pool:
        pending = None
        for a in range(0, len(sel), CMAP_CHUNK):
            src = sel[a:a + CMAP_CHUNK]
            block, _ = tf.gather_f32(rows.cmap, src, P, free=True,
                                     out=bufs[(a // CMAP_CHUNK) % 2])
            # a row sum is finite when every value is; rows whose float32 sum is not (NaN,
            # inf, or an overflow of huge finite values) are checked value by value
            fin = np.isfinite(np.add.reduce(block, axis=1))
            if not fin.all():
                fin[~fin] = np.isfinite(block[~fin]).all(axis=1)
            if not fin.all():
                for k in np.flatnonzero(~fin).tolist():
                    reason[src[k]] = REASON_NONFINITE
                    detail[int(src[k])] = "contact map holds NaN or inf"
                keep[a:a + len(src)] = fin
                block = block[fin]
            ready.append(block)
            n_ready += len(block)
            last = a + CMAP_CHUNK >= len(sel)
            while n_ready >= CMAP_CHUNK or (last and n_ready):
                take = min(CMAP_CHUNK, n_ready)
                if len(ready[0]) == take:        # the usual case: no copy
                    chunk = ready.pop(0)
                else:
                    joined = np.concatenate(ready)
                    chunk, rest = joined[:take], joined[take:]
                    ready = [rest] if len(rest) else []
                if pending is not None:
                    pending.result()
                pending = pool.submit(flush, chunk, written)
                written += take
                n_ready -= take
        if pending is not None:
            pending.result()
    arr.resize((written, P))
    g.create_array("row", data=np.arange(written, dtype=np.int64), chunks=(max(written, 1),))
    g.attrs.update({"schema": CMAP_STORE.kind, "schema_version": CMAP_STORE.version,
                    "grasps": grasps_name, "point_shape": list(shape)})
    return keep


def _write_tables(*, rows: Rows, reason: np.ndarray, detail: dict[int, str], sel: np.ndarray,
                  keep: np.ndarray, ids: list[str], hand_code: np.ndarray,
                  hand_names: list[str], obj_code: np.ndarray, split_code: np.ndarray,
                  t: np.ndarray, quat: np.ndarray, rot: np.ndarray, qv: np.ndarray,
                  offsets: np.ndarray, layout: Layout, hands: dict[str, StoredHand],
                  source: str, out: Path, rejects: Path, contact_maps: str | None,
                  info: Any) -> None:
    """Build the grasps and rejects tables from the numpy buffers and write both."""
    k = np.flatnonzero(keep)
    M = len(k)
    lens = np.diff(offsets)[k]
    qoff = np.concatenate([[0], np.cumsum(lens)]).astype(np.int64)
    if M == len(keep):
        qvals = qv
    else:
        src = offsets[k][:, None]
        qvals = np.empty(int(qoff[-1]), np.float32)
        for J in np.unique(lens).tolist():
            m = lens == J
            qvals[qoff[:-1][m][:, None] + np.arange(J)] = qv[src[m] + np.arange(J)]
    idx = sel[k]
    kr = layout.rot_len
    zero = np.zeros(M, np.int64)
    cols = {
        "grasp_id": pa.array(ids, pa.string()).take(pa.array(k)),
        "hand": take_strings(hand_names, hand_code[k]),
        "object": take_strings(rows.objects, obj_code[k]),
        "split": take_strings(SPLITS, split_code[k]),
        "root_t": fixed_list_array(t[k], 3),
        "root_quat": fixed_list_array(quat[k], 4),
        "q": list_array(qvals, qoff),
        "source": take_strings([source], zero),
        "source_index": pa.array(idx, pa.int64()),
        "source_format": take_strings([layout.name], zero),
        "source_robot": take_strings(rows.robots, rows.robot[idx]),
        "source_root": list_array(rot[k].ravel(), np.arange(M + 1) * kr),
        "is_post_sim": pa.array(np.full(M, layout.is_post_sim), pa.bool_()),
        "importer_version": take_strings([importer_version()], zero),
    }
    table = pa.table(cols, schema=GRASPS_SCHEMA)
    used = [hand_names[i] for i in np.unique(hand_code[k]).tolist()]
    hands_meta = {h: {"joint_names": list(hands[h].attrs["joint_names"]),
                      "content_hash": hands[h].attrs["content_hash"],
                      "root_link": hands[h].attrs["root_link"]} for h in used}
    src_meta: dict[str, Any] = {"path": source, "format": layout.name, "rows": int(rows.n)}
    if isinstance(info, dict) and "cmap_func" in info:
        src_meta["cmap_func"] = to_plain(info["cmap_func"])
    if info is not None:
        src_meta["info"] = to_plain(info)
    write_grasps(table, out, hands_meta, extra={"contact_maps": contact_maps,
                                                "sources": [src_meta]})

    bad = np.flatnonzero(reason > 0)
    rej = pa.table({
        "source": take_strings([source], np.zeros(len(bad), np.int64)),
        "source_index": pa.array(bad, pa.int64()),
        "source_robot": take_strings(rows.robots, rows.robot[bad]),
        "object": take_strings(rows.objects, rows.obj[bad]),
        "reason": take_strings(REJECT_REASONS, reason[bad].astype(np.int64) - 1),
        "detail": pa.array([detail.get(int(i), "") for i in bad.tolist()], pa.string()),
    }, schema=REJECTS_SCHEMA)
    write_rejects(rej, rejects)
