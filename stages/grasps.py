"""``somo-data import`` / ``export`` / ``grasps validate|stats``: CMap-era torch files in and out.

Import reads a ``torch.save`` file of ``{'info': ..., 'metadata': [tuple, ...]}`` (GenDexGrasp
CMapDataset, D(R,O) CMapDataset_filtered, MultiDex; ``pipeline/grasps/cmap_formats.py``) into one
grasps Parquet (``schemas/grasps.py``), a rejects Parquet that lists every row not imported and
why, and — for 4-tuple sources — the contact maps in ``<out stem>.cmap.zarr``. Export writes the
torch layout back; import → export → import is bit-identical in q for every layout.

Files are read by :mod:`pipeline.grasps.torch_file` (as safe as ``torch.load(weights_only=True)``,
about 10× faster on 10⁵ small tensors).
"""

from __future__ import annotations

import json
import math
import shutil
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import pyarrow as pa
import torch
import typer
import zarr

from pipeline.core.atomic import atomic_path
from pipeline.grasps.cmap_formats import (
    IMPORTER_REVISION,
    LAYOUTS,
    VARIANTS,
    Layout,
    choose_layout,
    expected_lengths,
    export_info,
    export_rotation,
    join_vectors,
    limit_excess,
    matrix_to_quat,
    mimic_residuals,
    not_rotation,
    rot6d_report,
    rotation_to_matrix,
    split_vectors,
)
from pipeline.core.errors import InputError, ParamsError
from pipeline.hands.store import StoredHand, open_hands_store, read_hand
from pipeline.core.params import option_or_param, param, resolve_path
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
from pipeline.store.zarr_groups import raw_chunk_writer
from schemas.core import validate_group
from schemas.grasps import (
    CMAP_STORE,
    GRASPS_SCHEMA,
    REJECT_REASONS,
    REJECTS_SCHEMA,
    SPLITS,
    check_rows,
    grasp_digests,
    list_column,
    open_cmap_store,
    read_grasps,
    validate_grasps,
    write_grasps,
    write_rejects,
)
from stages.common import (
    context,
    echo,
    package_version,
    reports_errors,
    user_path,
    warn,
)

app = typer.Typer(no_args_is_help=True, help="Imported grasp files: validate, stats.")

# Contact maps per Zarr chunk (64 MB at 2048 points; 25 files for 200k grasps). Sharded
# 1024-row chunks write at half the speed (measured: 0.30 vs 0.16 s per 128 MB), which alone
# would take 4 s of the 10 s import budget for 200k maps.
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


def _rel(path: Path, root: Path) -> str:
    try:
        return path.resolve().relative_to(root.resolve()).as_posix()
    except ValueError:
        return path.resolve().as_posix()


def read_split(path: Path) -> dict[str, str]:
    """``{"train": [...], "validate": [...]}`` → object → split (InputError when malformed)."""
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError("split file does not exist", path=path,
                         fix="pass --split FILE.json or set grasps.split in params.yaml") from None
    except json.JSONDecodeError as e:
        raise InputError(f"not valid JSON ({e.msg})", path=path, line=e.lineno,
                         fix="fix the JSON syntax") from None
    allowed = [s for s in SPLITS if s != "unassigned"]
    if not isinstance(data, dict) or not set(data) <= set(allowed) or not all(
            isinstance(v, list) and all(isinstance(o, str) for o in v) for v in data.values()):
        raise InputError(f"must be an object with lists of object names under {allowed}",
                         path=path, fix='write {"train": ["ycb+pear", ...], "validate": [...]}')
    out: dict[str, str] = {}
    for split, names in data.items():
        for o in names:
            if out.setdefault(o, split) != split:
                raise InputError(f"object {o!r} is in both {out[o]!r} and {split!r}", path=path,
                                 fix="list every object in one split only")
    return out


def parse_pairs(entries: list[str] | None, what: str) -> dict[str, str]:
    """``["A=B", ...]`` → ``{A: B}``."""
    out: dict[str, str] = {}
    for e in entries or []:
        a, sep, b = e.partition("=")
        if not sep or not a.strip() or not b.strip():
            raise ParamsError(f"--hand-map {e!r} is not {what}",
                              fix=f"write --hand-map {what}, e.g. allegro=cmap_allegro")
        out[a.strip()] = b.strip()
    return out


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
    source = _rel(path, project_root)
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


def _take(names: list[str] | tuple[str, ...], codes: np.ndarray) -> pa.Array:
    """(N,) codes into ``names`` → an Arrow string array (no Python strings per row)."""
    return pa.array(list(names), pa.string()).take(pa.array(codes.astype(np.int64)))


def _list_array(values: np.ndarray, offsets: np.ndarray) -> pa.ListArray:
    return pa.ListArray.from_arrays(pa.array(offsets.astype(np.int32)),
                                    pa.array(values, type=pa.float32()))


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
        "hand": _take(hand_names, hand_code[k]),
        "object": _take(rows.objects, obj_code[k]),
        "split": _take(SPLITS, split_code[k]),
        "root_t": pa.FixedSizeListArray.from_arrays(pa.array(t[k].ravel(), pa.float32()), 3),
        "root_quat": pa.FixedSizeListArray.from_arrays(pa.array(quat[k].ravel(), pa.float32()),
                                                       4),
        "q": _list_array(qvals, qoff),
        "source": _take([source], zero),
        "source_index": pa.array(idx, pa.int64()),
        "source_format": _take([layout.name], zero),
        "source_robot": _take(rows.robots, rows.robot[idx]),
        "source_root": _list_array(rot[k].ravel(), np.arange(M + 1) * kr),
        "is_post_sim": pa.array(np.full(M, layout.is_post_sim), pa.bool_()),
        "importer_version": _take([importer_version()], zero),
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
        "source": _take([source], np.zeros(len(bad), np.int64)),
        "source_index": pa.array(bad, pa.int64()),
        "source_robot": _take(rows.robots, rows.robot[bad]),
        "object": _take(rows.objects, rows.obj[bad]),
        "reason": _take(REJECT_REASONS, reason[bad].astype(np.int64) - 1),
        "detail": pa.array([detail.get(int(i), "") for i in bad.tolist()], pa.string()),
    }, schema=REJECTS_SCHEMA)
    write_rejects(rej, rejects)


def print_import_report(rep: ImportReport, root: Path) -> None:
    L = rep.layout
    rot = {"rot6d": "rot6d root", "euler_xyz": "Euler XYZ root"}[L.rotation]
    echo(f"import {rep.source}: {rep.rows} rows, format {L.name} ({L.arity}-tuples, {rot}"
         f"{', post-simulation poses' if L.is_post_sim else ''}"
         f"{', contact maps' if L.has_contact_map else ''})")
    for r, (h, n, k) in rep.robots.items():
        echo(f"  robot {r or '<unreadable>'!r:24s} → {h or 'no hand':24s} {n:8d} rows, "
             f"{k:8d} imported")
    echo(f"  imported {rep.imported} → {_rel(rep.out, root)}"
         + (f" (+ {rep.contact_maps} contact maps in {_rel(rep.cmap_path, root)})"
            if rep.cmap_path is not None else ""))
    total = sum(rep.rejected.values())
    parts = ", ".join(f"{r} {rep.rejected[r]}" for r in REJECT_REASONS if rep.rejected[r])
    echo(f"  rejected {total} → {_rel(rep.rejects, root)}" + (f": {parts}" if parts else ""))
    echo("  split: " + ", ".join(f"{s} {rep.splits.get(s, 0)}" for s in SPLITS)
         + (f" ({len(rep.unassigned_objects)} object(s) not in the split file, e.g. "
            f"{rep.unassigned_objects[:3]})" if rep.unassigned_objects else ""))
    for h, st in rep.hands.items():
        if st.near_limit_values:
            echo(f"  {h}: {st.near_limit_values} joint values in {st.near_limit_rows} rows "
                 f"outside the limits within tolerance (max {st.near_limit_max:.3g}); kept as "
                 "stored")
        for m, (mx, total, seen, cnt) in st.mimic.items():
            echo(f"  {h}: mimic {m}: |q − (k·q_leader + b)| max {mx:.3g}, mean "
                 f"{total / max(seen, 1):.3g}, {cnt} rows > {MIMIC_TOL:g} (kept as stored)")
    n_off, nerr, dot = rep.rot6d_off
    if n_off:
        echo(f"  rot6d: {n_off} rows are not two orthonormal columns (max |‖c‖−1| {nerr:.3g}, "
             f"max |cos| {dot:.3g}); decoded by the symmetric Gram–Schmidt")
    if rep.cast_rows:
        warn(f"{rep.cast_rows} rows store q in another float type than float32: cast to "
             "float32 (export will not reproduce them bit for bit)")
    unknown = {r: n for r, (h, n, _) in rep.robots.items() if h is None and r}
    if unknown:
        warn(f"robot(s) {sorted(unknown)} have no hand: their rows are in the rejects file; "
             "pass --hand-map ROBOT=HAND to import them")
    echo(f"  {rep.seconds:.2f} s" + ("" if rep.fast_reader else " (read with torch.load)"))


# =========================================================================== export


@dataclass
class ExportReport:
    rows: int
    layout: Layout
    reused_root: int
    converted_root: int
    robots: dict[str, int]
    out: Path


def export_file(path: Path, *, target: str | None, out: Path, hand_map: dict[str, str]
                ) -> ExportReport:
    """Write a grasps file back as a torch file of ``target`` layout (default: the rows' own).

    q joints and translation are copied bit for bit; the root rotation reuses ``source_root``
    where it is in the target form (see :func:`pipeline.grasps.cmap_formats.export_rotation`)."""
    path = Path(path)
    table, meta = read_grasps(path)
    check_rows(table, meta, path=path, recompute_ids=False)
    fmts = sorted(set(table.column("source_format").to_pylist()))
    if target is None:
        if len(fmts) != 1:
            raise InputError(f"rows come from several formats {fmts}", path=path,
                             fix="pass --format cmap, cmap-filtered or multidex")
        target = fmts[0]
    if target not in LAYOUTS:
        raise InputError(f"unknown format {target!r}", path=path,
                         fix=f"use one of {', '.join(VARIANTS)}")
    layout = LAYOUTS[target]
    N = table.num_rows
    hand = table.column("hand").to_numpy(zero_copy_only=False)
    obj = table.column("object").to_pylist()
    robot = np.array(table.column("source_robot").to_pylist(), dtype=object)
    for h, name in hand_map.items():
        if h not in meta["hands"]:
            raise InputError(f"--hand-map {h}={name}: the file has no hand {h!r} (it has "
                             f"{sorted(meta['hands'])})", path=path,
                             fix="map a hand of the file: --hand-map HAND=ROBOT")
        robot[hand == h] = name
    t = table.column("root_t").combine_chunks().flatten().to_numpy().reshape(N, 3)
    quat = table.column("root_quat").combine_chunks().flatten().to_numpy().reshape(N, 4)
    rvals, roff = list_column(table.column("source_root"))
    rlen = np.diff(roff)
    padded = np.full((N, 6), np.nan, np.float32)
    for k in range(6):
        m = rlen > k
        padded[m, k] = rvals[roff[:-1][m] + k]
    src_rot = np.where(rlen == 3, "euler_xyz", "rot6d")
    rot, reused = export_rotation(quat, padded, src_rot, layout.rotation)
    qvals, qoff = list_column(table.column("q"))
    qs: list = [None] * N
    for h in np.unique(hand).tolist():
        rows_h = np.flatnonzero(hand == h)
        J = len(meta["hands"][h]["joint_names"])
        joints = qvals[qoff[:-1][rows_h][:, None] + np.arange(J)]
        full = torch.from_numpy(join_vectors(t[rows_h], rot[rows_h], joints))
        for i, v in zip(rows_h.tolist(), full.unbind(0)):
            qs[i] = v
    cmaps: list | None = None
    if layout.has_contact_map:
        cmaps = _contact_maps_for_export(path, meta, table)
    info: dict[str, Any] = export_info(robot.tolist(), obj)
    funcs = {json.dumps(s["cmap_func"]) for s in meta.get("sources", []) if "cmap_func" in s}
    if layout.has_contact_map and len(funcs) == 1:
        info["cmap_func"] = json.loads(funcs.pop())
    rnames = robot.tolist()
    if cmaps is not None:
        md = list(zip(cmaps, qs, obj, rnames))
    else:
        md = list(zip(qs, obj, rnames))
    with atomic_path(out) as tmp:
        torch.save({"info": info, "metadata": md}, tmp)
    return ExportReport(N, layout, int(reused.sum()), int((~reused).sum()),
                        dict(Counter(rnames)), out)


def _contact_maps_for_export(path: Path, meta: dict[str, Any], table: pa.Table) -> list:
    name = meta.get("contact_maps")
    if not name:
        raise InputError("has no contact maps (its rows came from a 3-tuple source), so it "
                         "cannot be written as cmap 4-tuples", path=path,
                         fix="export with --format cmap-filtered or multidex")
    arrays, attrs = open_cmap_store(path.parent / name)
    row = arrays["row"][...]
    have = np.full(table.num_rows, -1, np.int64)
    have[row] = np.arange(len(row))
    missing = int((have < 0).sum())
    if missing:
        raise InputError(f"{missing} of {table.num_rows} rows have no contact map", path=path,
                         fix="export with --format cmap-filtered or multidex")
    maps = arrays["cmap"][...]
    shape = tuple(attrs["point_shape"])
    T = torch.from_numpy(maps[have].reshape((table.num_rows,) + shape))
    return list(T.unbind(0))


# =========================================================================== commands


FORMAT_HELP = "cmap | cmap-filtered | multidex"


@reports_errors
def import_grasps(
        source: Annotated[Path, typer.Option(help="CMap-style torch file (.pt)")],
        split: Annotated[Path | None, typer.Option(
            help='split JSON {"train": [...], "validate": [...]} by object name '
                 "[params: grasps.split; '' = none]")] = None,
        hand_map: Annotated[list[str] | None, typer.Option(
            help="ROBOT=HAND: the store hand of a robot name in the file (repeatable) "
                 "[params: grasps.hand_map; default: the same name]")] = None,
        format: Annotated[str | None, typer.Option(
            help=f"force a layout: {FORMAT_HELP} [params: grasps.format; auto = detect]")]
        = None,
        out: Annotated[Path | None, typer.Option(
            help="grasps Parquet [default: <grasps.dir>/<source stem>.parquet]")] = None,
        rejects: Annotated[Path | None, typer.Option(
            help="rejects Parquet [default: <out stem>.rejects.parquet]")] = None,
        store: Annotated[Path | None, typer.Option(
            help="hands store [params: hands.store]")] = None,
        tolerance: Annotated[float | None, typer.Option(
            help="joint-limit tolerance, rad or m; beyond it a row is rejected "
                 "[params: grasps.tolerance]")] = None,
) -> None:
    """CMapDataset / CMapDataset_filtered / MultiDex torch file → grasps Parquet + rejects."""
    root, params = context()
    src = user_path(source, root)
    store_p = resolve_path(store, params, "hands.store", root)
    tol = option_or_param(tolerance, params, "grasps.tolerance", float, root=root)
    if not (tol >= 0):
        raise ParamsError(f"tolerance must be >= 0, got {tol}", fix="pass --tolerance 1e-3")
    fmt = option_or_param(format, params, "grasps.format", str, root=root)
    if fmt not in ("auto",) + VARIANTS:
        raise ParamsError(f"unknown format {fmt!r}", fix=f"use auto, {FORMAT_HELP}")
    mapping = dict(param(params, "grasps.hand_map", dict, root=root))
    if not all(isinstance(k, str) and isinstance(v, str) for k, v in mapping.items()):
        raise ParamsError("grasps.hand_map must map robot names to hand names (strings)",
                          path=root / "params.yaml", fix="write grasps.hand_map: {ROBOT: HAND}")
    mapping.update(parse_pairs(hand_map, "ROBOT=HAND"))
    split_p: Path | None
    if split is not None:
        split_p = user_path(split, root) if str(split) else None
    else:
        s = param(params, "grasps.split", str, root=root)
        split_p = root / s if s else None
    out_p = (user_path(out, root) if out is not None
             else param(params, "grasps.dir", Path, root=root) / f"{src.stem}.parquet")
    rej_p = (user_path(rejects, root) if rejects is not None
             else out_p.parent / f"{out_p.name.removesuffix('.parquet')}.rejects.parquet")
    if rej_p.resolve() == out_p.resolve():
        raise ParamsError("--rejects and --out are the same file", fix="pass another --rejects")
    rep = import_file(src, hands_store=store_p, hand_map=mapping,
                      forced=None if fmt == "auto" else fmt, tolerance=tol,
                      split=read_split(split_p) if split_p else None, out=out_p,
                      rejects=rej_p, project_root=root)
    print_import_report(rep, root)


@reports_errors
def export_grasps(
        grasps: Annotated[Path, typer.Option(help="grasps Parquet written by `import`")],
        out: Annotated[Path, typer.Option(help="torch file to write (.pt)")],
        format: Annotated[str | None, typer.Option(
            help=f"{FORMAT_HELP} [default: the format the rows came from]")] = None,
        hand_map: Annotated[list[str] | None, typer.Option(
            help="HAND=ROBOT: robot name to write for a hand (repeatable) "
                 "[default: the robot name of the source]")] = None,
) -> None:
    """Grasps Parquet → CMap-style torch file ({'info', 'metadata'}), bit-exact round trip."""
    root, _ = context()
    rep = export_file(user_path(grasps, root), target=format, out=user_path(out, root),
                      hand_map=parse_pairs(hand_map, "HAND=ROBOT"))
    echo(f"export: {rep.rows} grasps → {_rel(rep.out, root)} as {rep.layout.name} "
         f"({rep.layout.arity}-tuples); root rotation as stored for {rep.reused_root} rows, "
         f"converted for {rep.converted_root}")
    for r, n in rep.robots.items():
        echo(f"  robot {r!r}: {n}")


@app.command("validate")
@reports_errors
def validate(file: Annotated[Path, typer.Argument(help="grasps Parquet")],
             store: Annotated[Path | None, typer.Option(
                 help="hands store [params: hands.store]")] = None) -> None:
    """Re-derive every invariant of a grasps file against the hands store (exit 2 if broken)."""
    root, params = context()
    store_p = resolve_path(store, params, "hands.store", root)
    p = user_path(file, root)
    s = validate_grasps(p, store_p)
    echo(f"ok: {_rel(p, root)}: {s['rows']} grasps, "
         + ", ".join(f"{h} {n}" for h, n in s["hands"].items())
         + (f"; {s['contact_maps']} contact maps" if s["contact_maps"] else "")
         + (f"; {s['duplicate_ids']} duplicate grasp ids (identical grasps)"
            if s["duplicate_ids"] else ""))


@app.command("stats")
@reports_errors
def stats(file: Annotated[Path, typer.Argument(help="grasps Parquet")]) -> None:
    """Counts per hand × object × split."""
    root, _ = context()
    p = user_path(file, root)
    table, _meta = read_grasps(p)
    g = table.group_by(["hand", "object", "split"]).aggregate([("grasp_id", "count")])
    g = g.sort_by([("hand", "ascending"), ("object", "ascending"), ("split", "ascending")])
    echo(f"{_rel(p, root)}: {table.num_rows} grasps")
    echo(f"{'hand':24s} {'object':32s} {'split':10s} {'grasps':>8s}")
    for h, o, s, c in zip(*(g.column(k).to_pylist() for k in
                            ("hand", "object", "split", "grasp_id_count"))):
        echo(f"{h:24s} {o:32s} {s:10s} {c:8d}")
    for key in ("hand", "split"):
        t = table.group_by([key]).aggregate([("grasp_id", "count")]).sort_by(key)
        echo(f"per {key}: " + ", ".join(f"{a} {b}" for a, b in zip(
            t.column(key).to_pylist(), t.column("grasp_id_count").to_pylist())))
