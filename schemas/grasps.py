"""Schema of imported grasps: ``<name>.parquet`` (one row per grasp), its rejects file and the
optional contact-map sidecar ``<name>.cmap.zarr``.

Frames and units (also written into every file's metadata, :data:`FRAMES`):

- The **object frame** is the object mesh file's own coordinates, identity pose, unscaled
  (the CMap convention). ``object`` names it as ``<dataset>+<name>`` (e.g. ``ycb+pear``).
- ``root_t`` (3,) metres and ``root_quat`` (4,) unit quaternion ``wxyz`` with ``w >= 0`` place
  the hand's **root frame** (the link after the six virtual root joints, ``root_link`` in the
  metadata) in the object frame: ``p_obj = R(root_quat) · p_root + root_t``.
- ``q`` (J,) joint values (rad, or m for prismatic joints) in the hand's canonical order
  (``joint_names`` in the metadata = pytorch-kinematics depth-first order), every non-fixed joint,
  mimic joints included **as stored** in the source (they may violate the mimic relation).
- Provenance: ``source`` (path relative to the project root when inside it), ``source_index``
  (tuple index in the source's ``metadata`` list), ``source_format``, ``source_robot`` and
  ``source_root`` — the root rotation exactly as stored (3 intrinsic-XYZ Euler angles or 6 rot6d
  values), which the exporter writes back bit for bit.

``grasp_id`` = the first 16 hex digits of ``sha256(hand NUL object NUL root_t root_quat q)``, the
numbers as little-endian float32 bytes: a content hash, stable across re-imports.

File-level key/value metadata (key :data:`META_KEY`, JSON): ``schema``, ``schema_version``,
``pose_repr`` (``quat_wxyz``), ``frames``, ``hands`` = ``{hand: {joint_names, content_hash,
root_link}}``, ``contact_maps`` (sidecar file name or null), ``sources`` (per source file: path,
format, ``cmap_func`` when the source's ``info`` records one).

This module declares the columns and checks rows (:func:`check_rows`); the files are read and
written by :mod:`pipeline.grasps.store`, whose readers refuse a file whose hands (joint names,
content hash) differ from the hands store.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from pipeline.core.arrow_columns import fixed_column, list_column, string_codes
from pipeline.core.errors import SchemaError
from schemas.core import ArraySpec, AttrSpec, GroupSpec, validate_table

META_KEY = b"somo"
SPLITS = ("train", "validate", "unassigned")
SOURCE_FORMATS = ("cmap", "cmap-filtered", "multidex", "synth", "augment", "somo")
REJECT_REASONS = ("unknown_robot", "wrong_length", "non_finite", "out_of_limits", "bad_rotation",
                  "malformed_row")
# values of the stored root rotation per source format (Euler XYZ or rot6d)
# (synth / augment: the optimiser's root rotation as a wxyz quaternion, = root_quat)
SOURCE_ROOT_LEN = {"cmap": 6, "cmap-filtered": 3, "multidex": 6, "synth": 4, "augment": 4,
                   "somo": 4}
POST_SIM = {"cmap": False, "cmap-filtered": True, "multidex": False, "synth": False,
            "augment": False, "somo": False}
QUAT_TOL = 1e-5

FRAMES = ("object frame = the object mesh file's coordinates, identity pose, unscaled; "
          "root_t (m) and root_quat (wxyz, w >= 0) place the hand root frame (root_link, the link "
          "after the six virtual root joints) in it: p_obj = R(root_quat) @ p_root + root_t; "
          "q in joint_names order (rad or m), mimic joints as stored; source_root = the root "
          "rotation as stored: 3 intrinsic XYZ Euler angles (R = Rx Ry Rz) or rot6d "
          "[R00, R10, R20, R01, R11, R21]")

GRASPS_SCHEMA = pa.schema([
    pa.field("grasp_id", pa.string(), nullable=False),
    pa.field("hand", pa.string(), nullable=False),
    pa.field("object", pa.string(), nullable=False),
    pa.field("split", pa.string(), nullable=False),
    pa.field("root_t", pa.list_(pa.float32(), 3), nullable=False),
    pa.field("root_quat", pa.list_(pa.float32(), 4), nullable=False),
    pa.field("q", pa.list_(pa.float32()), nullable=False),
    pa.field("source", pa.string(), nullable=False),
    pa.field("source_index", pa.int64(), nullable=False),
    pa.field("source_format", pa.string(), nullable=False),
    pa.field("source_robot", pa.string(), nullable=False),
    pa.field("source_root", pa.list_(pa.float32()), nullable=False),
    pa.field("is_post_sim", pa.bool_(), nullable=False),
    pa.field("importer_version", pa.string(), nullable=False),
])

# Optional column groups: a grasps file may carry any of these after the required columns
# (declared here once; readers check their types, writers keep this order).
# The stability filter (`somo-data filter`, pipeline/physics/stability.py) adds FILTER_COLUMNS; grasp
# synthesis (`somo-data augment`) adds ENERGY_COLUMNS; growth from seeds adds GROW_COLUMNS.
N_PUSHES = 6
FILTER_COLUMNS: tuple[tuple[pa.Field, str], ...] = (
    (pa.field("stable", pa.bool_(), nullable=False),
     "displacement <= filter max_displacement (and, in dataset mode, drift <= max_drift); "
     "False for rows whose simulation failed"),
    (pa.field("stable_per_direction", pa.bool_(), nullable=False),
     "every push_displacement <= max_displacement (GenDexGrasp-style, stricter)"),
    (pa.field("displacement", pa.float32(), nullable=False),
     "m, object centre of mass: |end - start|, start = after the grasp phase (D(R,O) rule)"),
    (pa.field("push_displacement", pa.list_(pa.float32(), N_PUSHES), nullable=False),
     "(6,) m, displacement during each push, order +x +y +z -x -y -z (object frame)"),
    (pa.field("max_displacement", pa.float32(), nullable=False),
     "m, largest |p(t) - start| during the push phase"),
    (pa.field("drift", pa.float32(), nullable=False),
     "m, |end - initial|: distance from where the object was placed (dataset-mode rule)"),
    (pa.field("penetration", pa.float32(), nullable=False),
     "m, deepest hand surface sample inside the object at the input grasp (object SDF)"),
    (pa.field("closing_sign", pa.list_(pa.int8()), nullable=False),
     "(J,) per joint: +1/-1 the direction that closes on the object, 0 = held (geometry)"),
    (pa.field("q_settled", pa.list_(pa.float32()), nullable=False),
     "(J,) joint values after the test, canonical order"),
    (pa.field("root_t_settled", pa.list_(pa.float32(), 3), nullable=False),
     "(3,) m, root frame in the object frame after the test (inv(T_object) T_root)"),
    (pa.field("root_quat_settled", pa.list_(pa.float32(), 4), nullable=False),
     "(4,) wxyz, w >= 0, root rotation in the object frame after the test"),
    (pa.field("contacts_settled", pa.int32(), nullable=False),
     "hand links touching the object at the end"),
    (pa.field("sim_status", pa.string(), nullable=False),
     "ok | error (an exception in the simulation) | crashed (the worker process died)"),
    (pa.field("sim_message", pa.string(), nullable=False),
     "what failed; for ok rows '' or the early-exit note (object out of reach for good)"),
    (pa.field("simulator", pa.string(), nullable=False), "engine and version, e.g. pybullet 3.2.7"),
    (pa.field("protocol_hash", pa.string(), nullable=False),
     "sha256[:16] of the protocol parameters, protocol version and simulator (metadata "
     "'filter' holds the parameters)"),
)
SIM_STATUS = ("ok", "error", "crashed")
ENERGY_COLUMNS: tuple[tuple[pa.Field, str], ...] = tuple(
    (pa.field(f"energy_{k}", pa.float32(), nullable=False), doc) for k, doc in (
        ("total", "weighted sum of the terms below (synthesis params)"),
        ("fc", "force-closure residual |G n|^2 over the contacts"),
        ("li", "DFC linear-independence penalty of the contact wrench basis"),
        ("align", "1 - mean alignment of hand and object normals at the contacts (DFC)"),
        ("dis", "m, sum of |sdf| at the contact points"),
        ("pen", "m, hand-into-object penetration (sum of relu(-sdf))"),
        ("opn", "m, object surface samples inside the hand's spheres"),
        ("spen", "m, self-penetration between non-adjacent links"),
        ("joints", "rad | m, joint-limit excess"),
    ))
# `somo-data sample` adds SAMPLE_COLUMNS: what the model predicted and how IK fitted it.
SAMPLE_COLUMNS: tuple[tuple[pa.Field, str], ...] = (
    (pa.field("link_pose_pred", pa.list_(pa.float32()), nullable=False),
     "(L·6,) the sampled link poses [t (3) m, axis-angle (3) rad] per token link, object frame"),
    (pa.field("ik_converged", pa.bool_(), nullable=False),
     "IK met its tolerances within its iteration budget (False: a PF, an IK failure)"),
    (pa.field("ik_iterations", pa.int32(), nullable=False), "IK iterations used"),
    (pa.field("ik_position_error_mean", pa.float32(), nullable=False),
     "mm, mean over links of |t_FK(q) - t_pred|"),
    (pa.field("ik_position_error_max", pa.float32(), nullable=False), "mm, the largest one"),
    (pa.field("ik_rotation_error_mean", pa.float32(), nullable=False),
     "deg, mean over links of the angle of R_pred^T R_FK(q)"),
    (pa.field("ik_rotation_error_max", pa.float32(), nullable=False), "deg, the largest one"),
    (pa.field("guidance", pa.float32(), nullable=False), "classifier-free guidance scale s"),
    (pa.field("ddim_steps", pa.int32(), nullable=False), "DDIM steps S"),
    (pa.field("partial_view", pa.int32(), nullable=False),
     "-1: the full object cloud; v >= 0: the embed stage's one-side partial view v"),
    (pa.field("sample_seconds", pa.float32(), nullable=False),
     "s per grasp of denoising: the sampling run's wall time, its denoising share (by thread "
     "time) spread over every grasp"),
    (pa.field("ik_seconds", pa.float32(), nullable=False),
     "s per grasp of IK: the run's wall time, the hand's IK share spread over its grasps "
     "(sample + ik seconds, summed over a run's grasps, = its wall time)"),
)
REFINE_COLUMNS: tuple[tuple[pa.Field, str], ...] = (
    (pa.field("refine_steps", pa.int32(), nullable=False),
     "optimiser steps of the refinement after IK (sample.refine.steps; the grasp is the "
     "refined one, link_pose_pred and ik_* describe the model's grasp it started from)"),
    (pa.field("refine_seconds", pa.float32(), nullable=False),
     "s per grasp of refinement: the refinement's wall time, split among its (hand, object) "
     "pairs by their worker time and within a pair equally"),
)
GROW_COLUMNS: tuple[tuple[pa.Field, str], ...] = (
    (pa.field("seed_grasp_id", pa.string(), nullable=False),
     "grasp_id of the stable grasp this one was grown from (grow / augment --from)"),
)
OPTIONAL_COLUMNS: tuple[tuple[pa.Field, str], ...] = FILTER_COLUMNS + ENERGY_COLUMNS + \
    GROW_COLUMNS + SAMPLE_COLUMNS + REFINE_COLUMNS
_OPTIONAL = {f.name: f for f, _ in OPTIONAL_COLUMNS}
FILTER_COLUMN_NAMES = tuple(f.name for f, _ in FILTER_COLUMNS)
ENERGY_COLUMN_NAMES = tuple(f.name for f, _ in ENERGY_COLUMNS)
SAMPLE_COLUMN_NAMES = tuple(f.name for f, _ in SAMPLE_COLUMNS)


def file_schema(names: list[str] | tuple[str, ...]) -> pa.Schema:
    """The required columns + the optional ones among ``names``, in registry order."""
    extra = [f for f, _ in OPTIONAL_COLUMNS if f.name in set(names)]
    return pa.schema(list(GRASPS_SCHEMA) + extra)


def validate_columns(table: pa.Table | pa.Schema, *, path: Path | None = None) -> None:
    """Required columns exactly typed; any other column must be a known optional one."""
    got = table.schema if isinstance(table, pa.Table) else table
    unknown = [n for n in got.names if n not in GRASPS_SCHEMA.names and n not in _OPTIONAL]
    if unknown:
        raise SchemaError(f"unexpected column(s) {unknown}", path=path,
                          fix="rebuild the file with this version of somo-data")
    validate_table(got, file_schema(got.names), path=path)


GRASPS_META: dict[str, Any] = {
    "schema": "somo.grasps",
    "schema_version": 1,
    "pose_repr": "quat_wxyz",
    "frames": FRAMES,
    "columns": {
        "grasp_id": "sha256(hand NUL object NUL root_t root_quat q as float32 LE)[:16 hex]",
        "hand": "hand name in the hands store (metadata hands[hand] gives joint_names)",
        "object": "<dataset>+<name>, object frame = mesh coordinates, unscaled",
        "split": "train | validate | unassigned (from the split file, by object name)",
        "root_t": "(3,) float32 m, root-frame origin in the object frame",
        "root_quat": "(4,) float32 wxyz, w >= 0, rotation of the root frame in the object frame",
        "q": "(J,) float32 rad | m, canonical joint order, mimic joints as stored",
        "source": "source file, relative to the project root when inside it",
        "source_index": "tuple index in the source's metadata list",
        "source_format": "cmap | cmap-filtered | multidex | synth | augment | somo",
        "source_robot": "robot name as written in the source",
        "source_root": "(3,) Euler XYZ rad or (6,) rot6d, the root rotation exactly as stored",
        "is_post_sim": "True for cmap-filtered (D(R,O) stores post-simulation poses)",
        "importer_version": "somo-data version and importer revision that wrote the row",
        **{f.name: doc for f, doc in OPTIONAL_COLUMNS},
    },
}

REJECTS_SCHEMA = pa.schema([
    pa.field("source", pa.string(), nullable=False),
    pa.field("source_index", pa.int64(), nullable=False),
    pa.field("source_robot", pa.string(), nullable=False),
    pa.field("object", pa.string(), nullable=False),
    pa.field("reason", pa.string(), nullable=False),
    pa.field("detail", pa.string(), nullable=False),
])

REJECTS_META: dict[str, Any] = {
    "schema": "somo.grasp_rejects",
    "schema_version": 1,
    "reasons": {
        "unknown_robot": "no hand for the robot name (store or --hand-map)",
        "wrong_length": "q length fits no layout for the robot's hand, or another layout than "
                        "the file's",
        "non_finite": "NaN or inf in q or in the contact map",
        "out_of_limits": "a joint beyond its URDF limit by more than the tolerance",
        "bad_rotation": "a degenerate rot6d (zero or parallel columns)",
        "malformed_row": "not a (q, object, robot) / (cmap, q, object, robot) tuple of a "
                         "1-D float tensor and strings",
    },
}

# Contact maps of 4-tuple sources: ``<grasps stem>.cmap.zarr``.
CMAP_STORE = GroupSpec(
    kind="somo.grasp_cmaps",
    version=1,
    arrays=(
        ArraySpec("cmap", "float32", ("M", "P"), "per-point contact value in [0, 1], aligned "
                                                 "with the object's point cloud"),
        ArraySpec("row", "int64", ("M",), "row of the grasps Parquet this map belongs to"),
        ArraySpec("grasp_key", "uint64", ("M",), "grasp_id of that row as an integer (16 hex)"),
    ),
    attrs=(
        AttrSpec("grasps", str, doc="file name of the grasps Parquet"),
        AttrSpec("point_shape", list, doc="shape of one stored map in the source, e.g. [2048, 1]"),
    ),
)


# --------------------------------------------------------------------------- ids


def grasp_digests(hand: np.ndarray, obj: np.ndarray, root_t: np.ndarray, root_quat: np.ndarray,
                  q_values: np.ndarray, q_offsets: np.ndarray) -> tuple[list[str], np.ndarray]:
    """Content hashes of N grasps.

    Args:
        hand, obj: (N,) str.
        root_t: (N, 3) float32 m; root_quat: (N, 4) float32 wxyz.
        q_values: flat float32 joint values; q_offsets: (N + 1,) row boundaries into them.

    Returns:
        (ids, keys): N hex strings of 16 digits, and the same 64 bits as (N,) uint64.
    """
    n = len(hand)
    pose = np.concatenate([np.asarray(root_t, dtype="<f4").reshape(n, 3),
                           np.asarray(root_quat, dtype="<f4").reshape(n, 4)], axis=1)
    pose = np.ascontiguousarray(pose).view(np.uint8)                      # (N, 28)
    pb = pose.tobytes()
    qb = np.ascontiguousarray(q_values, dtype="<f4").tobytes()
    ob = (np.asarray(q_offsets, dtype=np.int64) * 4).tolist()
    prefix: dict[tuple[str, str], bytes] = {}
    ids: list[str] = []
    heads = bytearray()
    sha = hashlib.sha256
    for i, (h, o) in enumerate(zip(hand.tolist(), obj.tolist())):
        p = prefix.get((h, o))
        if p is None:
            p = prefix[(h, o)] = h.encode() + b"\0" + o.encode() + b"\0"
        d = sha(p + pb[28 * i:28 * i + 28] + qb[ob[i]:ob[i + 1]]).digest()[:8]
        ids.append(d.hex())
        heads += d
    return ids, np.frombuffer(bytes(heads), dtype=">u8").astype(np.uint64)


def ids_to_keys(ids: list[str] | np.ndarray) -> np.ndarray:
    """16-hex grasp ids → (N,) uint64."""
    return np.frombuffer(bytes.fromhex("".join(ids)), dtype=">u8").astype(np.uint64)


# --------------------------------------------------------------------------- metadata


def check_hands_meta(hands_meta: Any, path: Path | None) -> None:
    if not isinstance(hands_meta, dict):
        raise SchemaError("metadata 'hands' is not a mapping", path=path,
                          fix="re-import the source with `somo-data import`")
    for h, m in hands_meta.items():
        ok = (isinstance(m, dict) and isinstance(m.get("joint_names"), list)
              and all(isinstance(n, str) for n in m["joint_names"])
              and isinstance(m.get("content_hash"), str) and isinstance(m.get("root_link"), str))
        if not ok:
            raise SchemaError(f"metadata of hand {h!r} needs joint_names (list of str), "
                              "content_hash and root_link (str)", path=path,
                              fix="re-import the source with `somo-data import`")


def file_meta(table_schema: pa.Schema, path: Path) -> dict[str, Any]:
    """The somo metadata of a grasps file, checked for kind, version and required keys."""
    raw = (table_schema.metadata or {}).get(META_KEY)
    if raw is None:
        raise SchemaError("not a somo-data grasps file (no 'somo' metadata)", path=path,
                          fix="point the command at a file written by `somo-data import`")
    try:
        meta = json.loads(raw)
    except ValueError:
        raise SchemaError("the 'somo' metadata is not valid JSON", path=path,
                          fix="re-import the source with `somo-data import`") from None
    if meta.get("schema") != GRASPS_META["schema"]:
        raise SchemaError(f"is a {meta.get('schema')!r} file, expected "
                          f"{GRASPS_META['schema']!r}", path=path,
                          fix="point the command at a grasps file")
    if meta.get("schema_version") != GRASPS_META["schema_version"]:
        raise SchemaError(f"has schema version {meta.get('schema_version')!r}, this somo-data "
                          f"reads version {GRASPS_META['schema_version']}", path=path,
                          fix="re-import the source with this version (`somo-data import`)")
    if meta.get("pose_repr") != "quat_wxyz":
        raise SchemaError(f"pose_repr is {meta.get('pose_repr')!r}, expected 'quat_wxyz'",
                          path=path, fix="re-import the source with `somo-data import`")
    check_hands_meta(meta.get("hands"), path)
    return meta


# --------------------------------------------------------------------------- checks


def _fail(what: str, rows: np.ndarray, table: pa.Table, path: Path | None) -> None:
    bad = np.flatnonzero(rows)
    if len(bad):
        i = int(bad[0])
        idx = table.column("source_index")[i].as_py()
        raise SchemaError(f"{len(bad)} row(s) {what} (first: row {i}, source_index {idx})",
                          path=path, fix="re-import the source with `somo-data import`")


def check_rows(table: pa.Table, meta: dict[str, Any], *, path: Path | None = None,
               recompute_ids: bool = True) -> None:
    """Every per-row invariant: q length = the hand's joint count, unit quaternions with
    w >= 0 (1e-5), finite numbers, allowed split / format values, source_root length and
    is_post_sim consistent with source_format, and (``recompute_ids``) grasp_id = content hash."""
    validate_columns(table, path=path)
    nulls = [n for n in table.column_names if table.column(n).null_count]
    if nulls:
        raise SchemaError(f"null values in column(s) {nulls}", path=path,
                          fix="re-import the source with `somo-data import`")
    hands = meta["hands"]
    hand_code, hand_names = string_codes(table.column("hand"))
    unknown = sorted(set(hand_names) - set(hands))
    if unknown:
        raise SchemaError(f"rows of hand(s) {unknown} but the metadata lists no joint names "
                          "for them", path=path, fix="re-import the source with `somo-data import`")
    for name, allowed in (("split", SPLITS), ("source_format", SOURCE_FORMATS)):
        vals = table.column(name)
        _fail(f"have a {name} outside {list(allowed)}",
              ~pc.is_in(vals, value_set=pa.array(allowed)).to_numpy(zero_copy_only=False),
              table, path)
    qv, qo = list_column(table.column("q"))
    n_j = np.array([len(hands[h]["joint_names"]) for h in hand_names], np.int64)[hand_code]
    _fail("have a q length different from their hand's joint count", np.diff(qo) != n_j,
          table, path)
    t = fixed_column(table.column("root_t"), 3)
    quat = fixed_column(table.column("root_quat"), 4)
    rv, ro = list_column(table.column("source_root"))
    fmt_code, fmt_names = string_codes(table.column("source_format"))
    want = np.array([SOURCE_ROOT_LEN[f] for f in fmt_names], np.int64)[fmt_code]
    _fail("have a source_root length that does not match their source_format",
          np.diff(ro) != want, table, path)
    post = table.column("is_post_sim").to_numpy(zero_copy_only=False)
    want_post = np.array([POST_SIM[f] for f in fmt_names], bool)[fmt_code]
    _fail("have is_post_sim inconsistent with their source_format", post != want_post,
          table, path)
    hand = np.array(hand_names, dtype=object)[hand_code]
    finite = np.isfinite(t).all(1) & np.isfinite(quat).all(1)
    row_of_q = np.repeat(np.arange(len(hand)), np.diff(qo))
    finite &= np.bincount(row_of_q, weights=~np.isfinite(qv), minlength=len(hand)) == 0
    row_of_r = np.repeat(np.arange(len(hand)), np.diff(ro))
    finite &= np.bincount(row_of_r, weights=~np.isfinite(rv), minlength=len(hand)) == 0
    _fail("hold NaN or inf", ~finite, table, path)
    norm = np.linalg.norm(quat.astype(np.float64), axis=1)
    _fail(f"have a root_quat that is not a unit quaternion (tolerance {QUAT_TOL})",
          np.abs(norm - 1.0) > QUAT_TOL, table, path)
    _fail("have a root_quat with w < 0", quat[:, 0] < 0, table, path)
    if recompute_ids:
        obj = table.column("object").to_numpy(zero_copy_only=False)
        ids, _ = grasp_digests(hand, obj, t, quat, qv, qo)
        stored = table.column("grasp_id").to_numpy(zero_copy_only=False)
        _fail("have a grasp_id that does not match their content", stored != np.array(ids),
              table, path)
