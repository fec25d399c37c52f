"""The CMap-era grasp layouts as pure functions over arrays (no file I/O; ``stages/grasps.py``
reads and writes the torch files).

Three layouts (``../shared/reference/cmap_formats.md``), one grasp per ``metadata`` tuple:

- ``cmap`` (GenDexGrasp CMapDataset): ``(cmap (P, 1), q, object, robot)``,
  q = ``[t, rot6d, joints]``, length 9 + J;
- ``cmap-filtered`` (D(R,O) CMapDataset_filtered, post-simulation poses): ``(q, object, robot)``,
  q = ``[t, euler, joints]``, length 6 + J;
- ``multidex`` (MultiDex, MultiDex_filtered): ``(q, object, robot)``, q = ``[t, rot6d, joints]``,
  length 9 + J.

``t`` (3,) m is the root-frame origin in the object frame; the root rotation R (root frame →
object frame, ``p_obj = R · p_root + t``) is stored as intrinsic XYZ Euler angles
(``R = Rx(roll) · Ry(pitch) · Rz(yaw)``, what six virtual root joints compute) or as rot6d = the
first two columns of R, ``[R00, R10, R20, R01, R11, R21]``, decoded by the symmetric
Gram–Schmidt of the CMap code. ``joints`` (J,) are in the canonical (pytorch-kinematics) order
of the hand the data was made with, mimic joints included. Conversions between rotation forms
always go through matrices (never by adding angles), batched in float64.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from pipeline.core.errors import InputError
from pipeline.geometry import rotations as rt

# Bump when the importer's output for the same input changes.
IMPORTER_REVISION = 1


@dataclass(frozen=True)
class Layout:
    """One source layout: tuple arity, root rotation form, provenance flags."""

    name: str
    arity: int              # tuple length in ``metadata``
    rotation: str           # "rot6d" | "euler_xyz"
    is_post_sim: bool       # q is a post-simulation pose (D(R,O) filtered data)
    has_contact_map: bool   # the tuple starts with a (P, 1) contact map

    @property
    def rot_len(self) -> int:
        return ROT_LEN[self.rotation]

    @property
    def root_len(self) -> int:
        """Values before the joints: translation (3) + rotation (3 or 6)."""
        return 3 + self.rot_len

    def length(self, n_joints: int) -> int:
        return self.root_len + n_joints


ROT_LEN = {"rot6d": 6, "euler_xyz": 3}
LAYOUTS: dict[str, Layout] = {
    "cmap": Layout("cmap", 4, "rot6d", False, True),
    "cmap-filtered": Layout("cmap-filtered", 3, "euler_xyz", True, False),
    "multidex": Layout("multidex", 3, "rot6d", False, False),
}
VARIANTS = tuple(LAYOUTS)
# A file whose second most common layout covers more than this share of the rows that fit a
# layout is ambiguous (a few odd rows are rejected instead).
AMBIGUOUS_FRACTION = 0.25


# --------------------------------------------------------------------------- variant


def fitting_layouts(arity: np.ndarray, length: np.ndarray, n_joints: np.ndarray) -> np.ndarray:
    """(N, 3) bool: row i fits layout k (order :data:`VARIANTS`) by tuple arity and q length.

    Args:
        arity: (N,) tuple lengths; length: (N,) q element counts; n_joints: (N,) J of the row's
            hand, < 0 where the robot has no hand (fits nothing).
    """
    cols = [(arity == L.arity) & (length == L.root_len + n_joints) & (n_joints >= 0)
            for L in LAYOUTS.values()]
    return np.stack(cols, axis=1) if len(arity) else np.zeros((0, len(LAYOUTS)), bool)


def choose_layout(arity: np.ndarray, length: np.ndarray, n_joints: np.ndarray,
                  forced: str | None, *, path: Path | None = None
                  ) -> tuple[Layout | None, np.ndarray]:
    """The file's layout and which rows fit it.

    ``forced`` (``--format``) wins. Otherwise the layout most rows fit; if no row fits any
    layout, ``None``; if a second layout covers more than :data:`AMBIGUOUS_FRACTION` of the
    fitting rows, :class:`InputError` asking for ``--format``.

    Returns:
        (layout or None, (N,) bool rows that fit it).
    """
    fits = fitting_layouts(arity, length, n_joints)
    if forced is not None:
        if forced not in LAYOUTS:
            raise InputError(f"unknown format {forced!r}", path=path,
                             fix=f"use one of {', '.join(VARIANTS)}")
        return LAYOUTS[forced], fits[:, VARIANTS.index(forced)]
    counts = fits.sum(axis=0)
    if counts.sum() == 0:
        return None, np.zeros(len(arity), bool)
    order = np.argsort(-counts, kind="stable")
    top, second = int(counts[order[0]]), int(counts[order[1]])
    if second > AMBIGUOUS_FRACTION * (top + second):
        seen = ", ".join(f"{int(counts[k])} rows fit {VARIANTS[k]}" for k in order if counts[k])
        raise InputError(f"the layout is ambiguous ({seen})", path=path,
                         fix="pass --format cmap, cmap-filtered or multidex")
    k = int(order[0])
    return LAYOUTS[VARIANTS[k]], fits[:, k]


def expected_lengths(n_joints: int) -> str:
    """Human-readable lengths a robot with J joints may have, for error messages."""
    return (f"{9 + n_joints} (cmap / multidex: 3 + 6 rot6d + {n_joints} joints) or "
            f"{6 + n_joints} (cmap-filtered: 3 + 3 Euler + {n_joints} joints)")


# --------------------------------------------------------------------------- vectors


def split_vectors(qfull: np.ndarray, layout: Layout) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, root_len + J) source vectors → t (N, 3) m, rot (N, 3 | 6), joints (N, J); views."""
    r = layout.root_len
    return qfull[:, :3], qfull[:, 3:r], qfull[:, r:]


def join_vectors(t: np.ndarray, rot: np.ndarray, joints: np.ndarray) -> np.ndarray:
    """Inverse of :func:`split_vectors`: (N, 3 + rot + J) float32."""
    return np.concatenate([t, rot, joints], axis=1).astype(np.float32, copy=False)


# --------------------------------------------------------------------------- rotations


def _t64(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float64))


def rotation_to_matrix(rot: np.ndarray, rotation: str) -> np.ndarray:
    """(N, 3) Euler XYZ or (N, 6) rot6d → (N, 3, 3) float64 (object ← root)."""
    if rotation == "euler_xyz":
        return rt.euler_xyz_to_matrix(_t64(rot)).numpy()
    if rotation == "rot6d":
        return rt.rot6d_to_matrix(_t64(rot)).numpy()
    raise ValueError(f"unknown rotation form {rotation!r}")


def matrix_to_rotation(R: np.ndarray, rotation: str) -> np.ndarray:
    """(N, 3, 3) → (N, 3) Euler XYZ or (N, 6) rot6d, float64 (export side:
    :mod:`pipeline.geometry.rotations`)."""
    if rotation == "euler_xyz":
        return rt.matrix_to_euler_xyz(_t64(R)).numpy()
    if rotation == "rot6d":
        return rt.matrix_to_rot6d(_t64(R)).numpy()
    raise ValueError(f"unknown rotation form {rotation!r}")


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """(N, 3, 3) → (N, 4) float32 unit quaternions wxyz, w >= 0 (computed in float64)."""
    return rt.matrix_to_quaternion(_t64(R)).numpy().astype(np.float32)


def quat_to_matrix(quat: np.ndarray) -> np.ndarray:
    """(N, 4) wxyz → (N, 3, 3) float64."""
    return rt.quaternion_to_matrix(_t64(quat)).numpy()


def root_quaternions(rot: np.ndarray, rotation: str) -> np.ndarray:
    """Stored root rotations (N, 3 | 6) → (N, 4) float32 wxyz, the canonical stored form."""
    return matrix_to_quat(rotation_to_matrix(rot, rotation))


@dataclass(frozen=True)
class Rot6dReport:
    """How far stored rot6d values are from two orthonormal columns (they are decoded anyway)."""

    bad: np.ndarray          # (N,) bool: degenerate, cannot be decoded into a rotation
    norm_error: np.ndarray   # (N,) max |‖a‖ − 1|, |‖b‖ − 1|
    dot: np.ndarray          # (N,) |a · b| / (‖a‖ ‖b‖)


def rot6d_report(rot: np.ndarray, *, eps: float = 1e-6) -> Rot6dReport:
    """Check (N, 6) rot6d values: a column shorter than ``eps`` or the two columns parallel to
    within ``eps`` (the symmetric Gram–Schmidt then has no unique answer) is ``bad``."""
    r = rot.astype(np.float64)
    a, b = r[:, :3], r[:, 3:]
    na, nb = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        cos = np.abs((a * b).sum(1)) / (na * nb)
    bad = (na < eps) | (nb < eps) | ~(cos < 1.0 - eps)
    return Rot6dReport(bad, np.maximum(np.abs(na - 1.0), np.abs(nb - 1.0)),
                       np.where(bad, np.nan, cos))


def not_rotation(R: np.ndarray, tol: float = 1e-5) -> np.ndarray:
    """(N, 3, 3) → (N,) bool: columns not orthonormal to ``tol``, det not +1, or not finite."""
    c = R.transpose(2, 1, 0).reshape(9, -1)           # c[3 * j + i] = R[:, i, j]: columns
    x, y, z = c[0:3], c[3:6], c[6:9]
    err = np.stack([(x * x).sum(0) - 1, (y * y).sum(0) - 1, (z * z).sum(0) - 1,
                    (x * y).sum(0), (x * z).sum(0), (y * z).sum(0)])
    det = (x[0] * (y[1] * z[2] - y[2] * z[1]) - x[1] * (y[0] * z[2] - y[2] * z[0])
           + x[2] * (y[0] * z[1] - y[1] * z[0]))
    return ~(np.abs(err).max(axis=0) <= tol) | ~(np.abs(det - 1) <= tol)


def export_rotation(root_quat: np.ndarray, source_root: np.ndarray, source_rotation: np.ndarray,
                    rotation: str, *, tol: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """Rotation values to write in a target form, bit-exact where possible.

    A row keeps its stored ``source_root`` when that is in the target form **and** still
    describes ``root_quat`` (the quaternion re-derived from it agrees to ``tol``; a root changed
    after import is never overwritten by stale provenance). Other rows go quaternion → matrix →
    target form (float64, then float32).

    Args:
        root_quat: (N, 4) float32 wxyz.
        source_root: (N, 6) float32, the stored values left-aligned (padding past their length
            is ignored); source_rotation: (N,) "euler_xyz" | "rot6d", the stored form.
        rotation: the target form.

    Returns:
        ((N, 3 | 6) float32 values, (N,) bool rows that reused ``source_root``).
    """
    k = ROT_LEN[rotation]
    out = np.empty((len(root_quat), k), dtype=np.float32)
    reuse = source_rotation == rotation
    if reuse.any():
        idx = np.flatnonzero(reuse)
        again = root_quaternions(source_root[idx, :k], rotation).astype(np.float64)
        q = root_quat[idx].astype(np.float64)
        d = np.minimum(np.abs(again - q).max(axis=1), np.abs(again + q).max(axis=1))
        reuse[idx[~(d <= tol)]] = False
    out[reuse] = source_root[reuse, :k]
    conv = ~reuse
    if conv.any():
        out[conv] = matrix_to_rotation(quat_to_matrix(root_quat[conv]), rotation)
    return out, reuse


# --------------------------------------------------------------------------- joints


def limit_excess(q: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                 checked: np.ndarray) -> np.ndarray:
    """(N, J) amount (rad or m) by which each value lies outside [lower, upper]; 0 inside and
    for unchecked (continuous) joints. NaN compares as 0 (non-finite rows are rejected apart)."""
    q = q.astype(np.float64)
    ex = np.maximum(lower[None] - q, q - upper[None])
    ex = np.where(np.isfinite(ex) & (ex > 0), ex, 0.0)
    return ex * checked[None]


def mimic_residuals(q: np.ndarray, joint_names: list[str] | tuple[str, ...],
                    mimic: dict[str, tuple[str, float, float]]) -> dict[str, np.ndarray]:
    """``|q_m − (k · q_leader + b)|`` (N,) per mimic joint, for values stored as free DOF."""
    idx = {n: i for i, n in enumerate(joint_names)}
    q = q.astype(np.float64)
    return {m: np.abs(q[:, idx[m]] - (k * q[:, idx[lead]] + b))
            for m, (lead, k, b) in mimic.items()}


# --------------------------------------------------------------------------- export info


def export_info(robots: list[str], objects: list[str]) -> dict:
    """The ``info`` dict D(R,O)'s ``post_process`` writes, per robot in first-seen order:
    ``{'robot_name', 'num_total', 'num_upper_object' (largest per-object count),
    'num_per_object': {object: count}}``."""
    per: dict[str, Counter] = {}
    for r, o in zip(robots, objects):
        per.setdefault(r, Counter())[o] += 1
    return {r: {"robot_name": r, "num_total": int(sum(c.values())),
                "num_upper_object": int(max(c.values())),
                "num_per_object": {o: int(n) for o, n in c.items()}} for r, c in per.items()}
