"""Training corpus for self-supervised pretraining of the shape VAE (TripoSG-style encoder + SDF
decoder; see ``reference/shape_encoder.md`` §4).

Every shape becomes a :class:`ShapeRecord` in the **unit-ball frame** of
:mod:`pipeline.shape.frames` (``x_unit = (x - center) / scale``; rotation not normalised), with
area-uniform surface samples and SDF-labelled query points. All lengths in a record are in
unit-ball units except :attr:`ShapeRecord.scale` (the mesh's own unit, usually m).

Sources (:func:`build_corpus`), all pinned by installed packages or the project's code, never by
``data/hands`` or ``data/objects`` (adding a hand does not change the corpus); the only input
from the project's data is what to leave *out*: the held-out (evaluation) shapes and their
near-duplicates (``held_out``, :mod:`pipeline.shape.similarity`):

1. ``pybullet_data`` objects: the first ``n_random_objects`` of ``random_urdfs/NNN/NNN.obj``
   (sorted) and the named real meshes in :data:`PYBULLET_OBJECTS` (kind ``object``).
2. ``pybullet_data`` robot link meshes, :data:`PYBULLET_LINKS` (kind ``link``): arm, gripper,
   legged-robot and servo/bracket parts. One file per shape: of ``.obj``/``.stl`` twins, of
   visual/collision pairs and of left/right mirror pairs only one is listed; low-resolution and
   V-HACD copies, vehicles (husky, racecar, bicycle), the differential's gears, furniture,
   planes, terrain, stadium, cloth and samurai are left out.
3. ``n_generated_hands`` seeded random variants of the :mod:`pipeline.hands.generator` presets
   (palm, finger radius and phalanx lengths scaled by 0.8–1.25, ±1 phalanx), written as real
   URDF + STL and read back through :func:`pipeline.hands.model.load_hand` /
   :func:`pipeline.hands.links.link_mesh`; one shape per token link (kind ``link``).
4. :func:`pipeline.objects.generator.default_objects` plus ``n_object_variants`` seeded
   anisotropic scalings of each (factors log-uniform in [0.5, 2] per axis; kind ``object``).

Mesh rules (:func:`normalise_mesh`): vertices are merged (ignoring UVs and normals: OBJ files
otherwise fall apart into one body per face), degenerate and duplicate faces removed, winding and
normals fixed per body (``trimesh.repair.fix_normals(multibody=True)``), faces buried inside
the solid dropped (:func:`_drop_buried_faces`). A mesh is *skipped* when
it cannot be read, has fewer than :data:`MIN_FACES` faces, or is flat: its smallest principal
(PCA) extent is below :data:`FLAT_RATIO` of its largest (a plane or sheet, whose SDF has no
inside). Thin but solid parts (1 % thick) are kept. A shape whose normalised content equals an
earlier one (same :attr:`ShapeRecord.content_hash`) is dropped as a *duplicate*; the first in
source order is kept. So is a *near-duplicate*: a shape with the vertex and face counts of a kept
one whose SDF at :data:`N_PROBES` fixed probe points in [-1, 1]³ is within
:data:`NEAR_DUPLICATE_TOL` of that one's everywhere. This catches
copies that differ only by float rounding (the generator's STL files store float32, so its
fingertip spheres of different radii normalise to the same sphere up to 1e-7, with different
hashes).

SDF: unsigned distance from ``igl.point_mesh_squared_distance`` (exact, AABB tree), sign from the
generalised winding number ``w`` (``igl.fast_winding_number``): inside iff ``|w| > 0.5``, which is
robust to holes and does not depend on the face orientation (libigl's own convention). Outside
positive. ``igl.signed_distance(..., SIGNED_DISTANCE_TYPE_FAST_WINDING_NUMBER)`` is *not* used: it
returns ``(1 - 2|w|) · d``, not ``±d`` (0.9991 instead of 1.0 one unit outside a cube, −0.67
instead of −1 inside a box with one face missing).

Determinism: a shape's random stream is seeded from ``(seed, content_hash)``, so its samples do not
depend on its name, its source or its position in the corpus; :func:`shape_record` and
:func:`build_corpus` give identical arrays for the same mesh and seed.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
import time
import zipfile
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import pybullet_data
import trimesh

from pipeline.core.errors import InputError
from pipeline.core.seeding import digest_seed
from pipeline.geometry.winding import inside_mesh
from pipeline.hands.generator import (
    PRESETS,
    HandSpec,
    change_phalanges,
    preset,
    validate_spec,
    write_hand,
)
from pipeline.hands.links import MeshCache, link_mesh
from pipeline.hands.mesh_paths import MeshResolver
from pipeline.hands.model import load_hand
from pipeline.objects.generator import default_objects
from pipeline.shape.frames import unit_ball_frame
from pipeline.shape.similarity import (
    N_PROBES,
    NEAR_DUPLICATE,
    near_duplicates,
    probe_points,
    shape_signature,
    signed_distance,
)

CORPUS_VERSION = 1  # bump when anything that changes a record's arrays changes
KINDS = ("link", "object")
MIN_FACES = 4
FLAT_RATIO = 1e-3  # smallest / largest principal extent below this: flat, skipped
UNIFORM_HALF_WIDTH = 1.05  # uniform queries in [-1.05, 1.05]^3 (unit-ball units)
NEAR_SIGMAS = (0.005, 0.02)  # near-surface noise std per axis, half the near queries each
QUERY_FRACTIONS = (0.4, 0.5, 0.1)  # uniform, near-surface, on-surface
QUERY_UNIFORM, QUERY_NEAR, QUERY_SURFACE = 0, 1, 2
HAND_FACTOR_RANGE = (0.8, 1.25)  # generated hands: palm / radius / length factors
OBJECT_FACTOR_RANGE = (0.5, 2.0)  # generated object variants: per-axis scale (log-uniform)
NEAR_DUPLICATE_TOL = 1e-5  # unit-ball units; float32 rounding of a mesh moves its SDF ~1e-7
SIDE_OFFSET = 1e-3  # unit-ball units: where each side of a face is probed for buried faces

#: Named real object meshes in ``pybullet_data`` (relative paths). ``jenga/jenga.obj`` is the
#: unit cube of ``cube.obj`` with other diagonals and is reported as a near-duplicate.
PYBULLET_OBJECTS: tuple[str, ...] = (
    "bunny.obj", "duck.obj", "teddy2_VHACD_CHs.obj", "soccerball.obj", "sphere_smooth.obj",
    "cube.obj", "stone.obj", "domino/domino.obj", "jenga/jenga.obj", "lego/lego.obj",
    "objects/mug.obj", "torus/torus_textured.obj", "toys/concave_box.obj", "toys/cube.obj",
    "toys/cylinder.obj", "toys/prism.obj", "toys/shape_sorter.obj", "tray/tray_textured.obj",
    "racecar/meshes/cone.obj",
)

#: Robot link meshes in ``pybullet_data`` (relative paths), see the module docstring.
PYBULLET_LINKS: tuple[str, ...] = (
    *(f"franka_panda/meshes/visual/{n}.obj"
      for n in ("finger", "hand", "link1", "link2", "link3", "link4", "link5", "link6")),
    "franka_panda/meshes/collision/link0.obj", "franka_panda/meshes/collision/link7.obj",
    *(f"kuka_iiwa/meshes/link_{i}.stl" for i in range(8)),
    "kuka_iiwa/meshes/finger_base_left.stl", "kuka_iiwa/meshes/finger_tip_left.stl",
    "gripper/meshes/GUIDE_WSG50_110.stl", "gripper/meshes/WSG-FMF.stl",
    "gripper/meshes/WSG50_110.stl", "gripper/meshes/l_gripper_tip_scaled.stl",
    "l_finger.stl", "l_finger_tip.stl",  # the PR2 gripper's
    *(f"{robot}/meshes/{n}.obj" for robot in ("a1", "aliengo")
      for n in ("calf", "hip", "thigh", "trunk")),
    "laikago/chassis.stl", "laikago/hip_motor.stl", "laikago/lower_leg_3.stl",
    "laikago/upper_leg.stl",
    *(f"mini_cheetah/meshes/mini_{n}.obj" for n in ("abad", "body", "lower_link", "upper_link")),
    *(f"xarm/xarm_description/meshes/xarm6/visual/{n}.stl"
      for n in ("base", "link1", "link2", "link3", "link4", "link5", "link6")),
    *(f"xarm/xarm_gripper/meshes/{n}.STL"
      for n in ("base_link", "left_finger", "left_inner_knuckle", "left_outer_knuckle")),
    *(f"quadruped/microtaur/{n}.stl"
      for n in ("fr12_h101", "fr12_h103_lowres", "fr13_s102_lowerscaled", "xm430w210",
                "toe_brake", "plate", "channel_4inch")),
)

SOURCES = ("pybullet_objects", "pybullet_random", "pybullet_links", "generated_hands",
           "generated_objects")


@dataclass(frozen=True)
class ShapeRecord:
    """One training shape, unit-ball frame (S surface samples, Q queries).

    surface: (S, 6) float32, area-uniform surface points + unit outward face normals.
    queries: (Q, 3) float32, in order: uniform in [-1.05, 1.05]³, near-surface, on-surface.
    sdf: (Q,) float32 signed distance to the surface, outside positive, unit-ball units
    (0 for on-surface queries). query_kind: (Q,) int8, 0 uniform / 1 near / 2 on the surface.
    scale: the unit-ball scale in the mesh's own unit (m for links and generated objects).
    watertight: ``is_watertight`` of the cleaned mesh (the SDF sign does not rely on it).
    """

    name: str
    kind: str
    content_hash: str
    surface: np.ndarray
    queries: np.ndarray
    sdf: np.ndarray
    query_kind: np.ndarray
    scale: float
    watertight: bool


@dataclass(frozen=True)
class CorpusConfig:
    """What :func:`build_corpus` builds (counts; S = ``n_surface``, Q = ``n_queries``)."""

    n_random_objects: int = 300
    n_generated_hands: int = 12
    n_object_variants: int = 2
    n_surface: int = 8192
    n_queries: int = 16384
    seed: int = 0
    include_pybullet_meshes: bool = True  # PYBULLET_OBJECTS and PYBULLET_LINKS

    def __post_init__(self) -> None:
        for f in ("n_random_objects", "n_generated_hands", "n_object_variants", "seed"):
            v = getattr(self, f)
            if not isinstance(v, int) or v < 0:
                raise InputError(f"CorpusConfig.{f} must be an int >= 0, got {v!r}")
        for f in ("n_surface", "n_queries"):
            v = getattr(self, f)
            if not isinstance(v, int) or v < 1:
                raise InputError(f"CorpusConfig.{f} must be an int >= 1, got {v!r}")


@dataclass(frozen=True)
class CorpusReport:
    """What happened in one :func:`build_corpus` call.

    kept: records per source (:data:`SOURCES`). skipped: (name, reason) of meshes that could
    not be read or are degenerate. duplicates: (name, name of the kept record with the same
    content or, for near-duplicates, the same probe SDF). cache_hits / computed: records read
    from the cache / sampled now. not_watertight: kept records whose cleaned mesh is not
    watertight. seconds: wall time. excluded: (name, held-out shape, signature distance) of the
    candidates dropped as near-duplicates of a held-out shape (see :func:`build_corpus`).
    """

    n_candidates: int
    kept: dict[str, int]
    skipped: tuple[tuple[str, str], ...]
    duplicates: tuple[tuple[str, str], ...]
    cache_hits: int
    computed: int
    not_watertight: int
    seconds: float
    excluded: tuple[tuple[str, str, float], ...] = ()

    @property
    def n_skipped(self) -> int:
        return len(self.skipped)


class Corpus(list[ShapeRecord]):
    """The records of :func:`build_corpus` (a plain list) plus its ``config`` and ``report``."""

    def __init__(self, records: Iterable[ShapeRecord], config: CorpusConfig,
                 report: CorpusReport) -> None:
        super().__init__(records)
        self.config = config
        self.report = report


@dataclass(frozen=True)
class NormalisedMesh:
    """A cleaned mesh in its unit-ball frame, in canonical vertex/face order.

    mesh: vertices (V, 3) float64 holding float32 values, unit-ball units; faces (F, 3).
    center: (3,) float64 and scale (float) in the input's unit, ``x_unit = (x - center) / scale``.
    content_hash: sha256 hex of (V, F) counts + float32 vertices + int32 faces.
    """

    mesh: trimesh.Trimesh
    center: np.ndarray
    scale: float
    content_hash: str
    watertight: bool


# --------------------------------------------------------------------------- mesh handling


def load_mesh_file(path: str | Path) -> trimesh.Trimesh:
    """Read one mesh file (anything trimesh reads) as a single Trimesh; InputError if unusable."""
    path = Path(path)
    if not path.is_file():
        raise InputError("mesh file not found", path=path)
    try:
        m = trimesh.load(path, force="mesh", process=True, skip_materials=True)
    except Exception as e:  # noqa: BLE001 - trimesh's loaders raise any type; re-raised below
        raise InputError(f"cannot read mesh ({type(e).__name__}: {e})", path=path,
                         fix="re-export it as STL/OBJ/GLB") from None
    if not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0:
        raise InputError("mesh has no usable triangles (none, or only ones with non-finite "
                         "vertices)", path=path, fix="re-export it with its faces")
    return m


def _to_frame(v: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    center, scale = unit_ball_frame(v)
    return (v - center) / scale, center, scale


def _winding_sides(m: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    """(F,) bools: is the point a small offset in front of / behind each face's centroid inside
    the mesh (``|w| > 0.5``)? Offset: :data:`SIDE_OFFSET`, or a tenth of the face's size for
    smaller faces (slivers in creases would otherwise probe the neighbouring solid)."""
    c = m.triangles_center
    n = m.face_normals * np.minimum(SIDE_OFFSET, 0.1 * np.sqrt(m.area_faces))[:, None]
    inside = inside_mesh(m.vertices, m.faces, np.concatenate([c + n, c - n]))
    return inside[: len(m.faces)], inside[len(m.faces):]


def _drop_buried_faces(m: trimesh.Trimesh) -> trimesh.Trimesh:
    """``m`` without the faces that lie inside the solid (unit-ball frame).

    Meshes made of overlapping or touching parts (convex pieces, CAD bodies, the blobs of
    ``random_urdfs``) carry faces buried inside other parts (10-48 % of the area in many
    ``pybullet_data`` meshes); left in, they would be sampled as "surface" and would shorten the
    distances inside. A face is buried when the points just in front of and behind its
    centroid are both inside (``|w| > 0.5``; see :func:`_winding_sides`). Deciding per face by
    its centroid leaves up to ~1.5 % of the area misclassified where parts cross (and may drop a
    sliver in a crease). Welded vertices can make crossing parts one closed body, so every mesh
    is tested.
    """
    front, back = _winding_sides(m)
    if not np.any(front & back):
        return m
    out = trimesh.Trimesh(vertices=m.vertices, faces=np.asarray(m.faces)[~(front & back)],
                          process=False)
    out.remove_unreferenced_vertices()
    return out


def normalise_mesh(mesh: trimesh.Trimesh) -> NormalisedMesh:
    """Clean ``mesh``, move it into its unit-ball frame and put it in canonical order.

    Cleaning happens in a provisional unit-ball frame (tolerances relative to the shape's size);
    the final frame is computed from the cleaned vertices. Raises InputError for a mesh with
    fewer than :data:`MIN_FACES` usable faces or a flat one (see the module docstring).
    """
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int64)
    if f.ndim != 2 or f.shape[1] != 3 or len(f) < MIN_FACES or not np.all(np.isfinite(v)):
        raise InputError(f"mesh has {len(f)} triangles (needs >= {MIN_FACES}) or non-finite "
                         "vertices")
    used = np.unique(f)
    try:
        _, c0, s0 = _to_frame(v[used])
    except ValueError as e:
        raise InputError(f"degenerate mesh: {e}") from None
    m = trimesh.Trimesh(vertices=(v - c0) / s0, faces=f, process=False)
    m.merge_vertices(merge_tex=True, merge_norm=True)
    m.update_faces(m.nondegenerate_faces())
    m.update_faces(m.unique_faces())
    m.remove_unreferenced_vertices()
    if len(m.faces) < MIN_FACES:
        raise InputError(f"mesh has {len(m.faces)} non-degenerate triangles "
                         f"(needs >= {MIN_FACES})")
    centred = m.vertices - m.vertices.mean(axis=0)
    axes = np.linalg.svd(centred, full_matrices=False)[2]
    ext = np.ptp(centred @ axes.T, axis=0)
    if ext.min() < FLAT_RATIO * ext.max():
        raise InputError(f"mesh is flat (principal extents {np.round(ext, 6).tolist()} in "
                         "unit-ball units): its SDF has no inside")
    trimesh.repair.fix_normals(m, multibody=True)
    m = _drop_buried_faces(m)
    if len(m.faces) < MIN_FACES:
        raise InputError(f"mesh has {len(m.faces)} boundary triangles (needs >= {MIN_FACES})")
    u, c1, s1 = _to_frame(np.asarray(m.vertices))
    center, scale = c0 + s0 * c1, float(s0 * s1)
    # canonical order: vertices sorted by float32 (x, y, z); each face rolled to start at its
    # smallest index (orientation kept); faces sorted
    v32 = u.astype(np.float32)
    order = np.lexsort((v32[:, 2], v32[:, 1], v32[:, 0]))
    inv = np.empty_like(order)
    inv[order] = np.arange(len(order))
    faces = inv[np.asarray(m.faces)]
    k = np.argmin(faces, axis=1)
    faces = np.take_along_axis(faces, (k[:, None] + np.arange(3)) % 3, axis=1)
    faces = faces[np.lexsort((faces[:, 2], faces[:, 1], faces[:, 0]))].astype(np.int32)
    return _from_canonical(v32[order], faces, center, scale)


def _from_canonical(v32: np.ndarray, faces: np.ndarray, center: np.ndarray, scale: float
                    ) -> NormalisedMesh:
    """NormalisedMesh from canonical float32 vertices (V, 3) and int32 faces (F, 3)."""
    v32 = np.ascontiguousarray(v32, dtype=np.float32)
    faces = np.ascontiguousarray(faces, dtype=np.int32)
    h = hashlib.sha256(np.array([len(v32), len(faces)], dtype=np.int64).tobytes())
    h.update(v32.tobytes())
    h.update(faces.tobytes())
    out = trimesh.Trimesh(vertices=v32.astype(np.float64), faces=faces.astype(np.int64),
                          process=False)
    return NormalisedMesh(out, np.asarray(center, dtype=np.float64), float(scale),
                          h.hexdigest(), bool(out.is_watertight))


def shape_seed(seed: int, content_hash: str) -> int:
    """The per-shape random seed: a function of the base seed and the content only."""
    return digest_seed(seed, content_hash)


def query_counts(n_queries: int) -> tuple[int, int, int]:
    """(uniform, near-surface, on-surface) query counts for Q = ``n_queries``."""
    n_uni = round(QUERY_FRACTIONS[0] * n_queries)
    n_on = round(QUERY_FRACTIONS[2] * n_queries)
    return n_uni, n_queries - n_uni - n_on, n_on


def _sample(nm: NormalisedMesh, n_surface: int, n_queries: int, seed: int
            ) -> dict[str, np.ndarray]:
    m = nm.mesh
    rng = np.random.default_rng(shape_seed(seed, nm.content_hash))
    pts, fi = trimesh.sample.sample_surface(m, n_surface, seed=rng)
    surface = np.concatenate([pts, m.face_normals[fi]], axis=1).astype(np.float32)
    n_uni, n_near, n_on = query_counts(n_queries)
    uni = rng.uniform(-UNIFORM_HALF_WIDTH, UNIFORM_HALF_WIDTH, size=(n_uni, 3))
    base = trimesh.sample.sample_surface(m, n_near, seed=rng)[0]
    sigma = np.where(np.arange(n_near) < n_near // 2, NEAR_SIGMAS[0], NEAR_SIGMAS[1])
    near = base + rng.normal(size=(n_near, 3)) * sigma[:, None]
    on = trimesh.sample.sample_surface(m, n_on, seed=rng)[0]
    queries = np.concatenate([uni, near, on]).astype(np.float32)
    sdf = np.zeros(n_queries, dtype=np.float32)
    sdf[: n_uni + n_near] = signed_distance(queries[: n_uni + n_near], m)
    kind = np.repeat(np.array([QUERY_UNIFORM, QUERY_NEAR, QUERY_SURFACE], dtype=np.int8),
                     [n_uni, n_near, n_on])
    return {"surface": surface, "queries": queries, "sdf": sdf, "query_kind": kind}


def _check_kind(kind: str) -> None:
    if kind not in KINDS:
        raise InputError(f"shape kind must be one of {KINDS}, got {kind!r}")


def _record(nm: NormalisedMesh, name: str, kind: str, arrays: dict[str, np.ndarray]
            ) -> ShapeRecord:
    return ShapeRecord(name, kind, nm.content_hash, arrays["surface"], arrays["queries"],
                       arrays["sdf"], arrays["query_kind"], nm.scale, nm.watertight)


def shape_record(mesh: trimesh.Trimesh | str | Path, name: str, kind: str, *,
                 n_surface: int = 8192, n_queries: int = 16384, seed: int = 0) -> ShapeRecord:
    """One mesh (a Trimesh or a mesh file) → its :class:`ShapeRecord` (S = ``n_surface``,
    Q = ``n_queries``). Raises InputError for an unreadable, too small or flat mesh."""
    _check_kind(kind)
    if n_surface < 1 or n_queries < 1:
        raise InputError(f"n_surface and n_queries must be >= 1, got {n_surface}, {n_queries}")
    if not isinstance(mesh, trimesh.Trimesh):
        if not isinstance(mesh, (str, Path)):
            raise InputError(f"{name}: expected a trimesh.Trimesh or a mesh file, got "
                             f"{type(mesh).__name__}")
        mesh = load_mesh_file(mesh)
    nm = normalise_mesh(mesh)
    return _record(nm, name, kind, _sample(nm, n_surface, n_queries, seed))


# --------------------------------------------------------------------------- disk cache

_ARRAYS = ("surface", "queries", "sdf", "query_kind")


def cache_path(cache_dir: Path, content_hash: str, n_surface: int, n_queries: int,
               seed: int) -> Path:
    """Where the arrays of one shape live in ``cache_dir``."""
    return Path(cache_dir) / (f"{content_hash}-s{n_surface}-q{n_queries}-seed{seed}"
                              f"-v{CORPUS_VERSION}.npz")


def _read_cached(path: Path, n_surface: int, n_queries: int) -> dict[str, np.ndarray] | None:
    """The cached arrays, or None when absent or not what this version writes."""
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in _ARRAYS}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        return None
    want = {"surface": ((n_surface, 6), np.float32), "queries": ((n_queries, 3), np.float32),
            "sdf": ((n_queries,), np.float32), "query_kind": ((n_queries,), np.int8)}
    for k, (shape, dtype) in want.items():
        if arrays[k].shape != shape or arrays[k].dtype != dtype:
            return None
    return arrays


def _raw_key(mesh: trimesh.Trimesh) -> str:
    """sha256 hex of a mesh as given (float64 vertices, int64 faces) and CORPUS_VERSION."""
    h = hashlib.sha256(f"normalise v{CORPUS_VERSION}".encode())
    h.update(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    return h.hexdigest()


def _read_normalised(path: Path) -> NormalisedMesh | None:
    """A cached normalisation, or None when absent or corrupt (its hash is re-checked)."""
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            nm = _from_canonical(z["vertices"], z["faces"], z["center"], float(z["scale"]))
            ok = str(z["content_hash"]) == nm.content_hash
    except (OSError, ValueError, KeyError, EOFError, TypeError, zipfile.BadZipFile):
        return None
    return nm if ok else None


def _normalised(mesh: trimesh.Trimesh, cache_dir: Path | None) -> NormalisedMesh:
    """:func:`normalise_mesh`, cached under ``cache_dir/meshes`` by the input mesh's bytes."""
    if cache_dir is None:
        return normalise_mesh(mesh)
    path = cache_dir / "meshes" / f"{_raw_key(mesh)}.npz"
    nm = _read_normalised(path)
    if nm is None:
        nm = normalise_mesh(mesh)
        _write_cached(path, {"vertices": nm.mesh.vertices.astype(np.float32),
                             "faces": np.asarray(nm.mesh.faces, dtype=np.int32),
                             "center": nm.center, "scale": np.float64(nm.scale),
                             "content_hash": np.array(nm.content_hash)})
    return nm


def _write_cached(path: Path, arrays: dict[str, np.ndarray]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **arrays)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


# --------------------------------------------------------------------------- sources


@dataclass(frozen=True)
class _Candidate:
    name: str
    kind: str
    source: str
    load: Callable[[], trimesh.Trimesh]


def _sub_rng(seed: int, *key: object) -> np.random.Generator:
    return np.random.default_rng(digest_seed(seed, *key))


def pybullet_data_dir() -> Path:
    return Path(pybullet_data.getDataPath())


def random_object_files(n: int) -> list[Path]:
    """The first ``n`` ``random_urdfs/NNN/NNN.obj`` (sorted by folder name)."""
    root = pybullet_data_dir() / "random_urdfs"
    dirs = sorted(d for d in root.iterdir() if d.is_dir()) if root.is_dir() else []
    return [d / f"{d.name}.obj" for d in dirs[:n]]


def hand_variant(index: int, seed: int = 0) -> HandSpec:
    """Seeded random variant ``index`` of preset ``PRESETS[index % 4]``: palm size (per axis),
    finger radius (per finger) and phalanx lengths scaled by factors in
    :data:`HAND_FACTOR_RANGE`, articulated hands with −1, 0 or +1 phalanx per finger."""
    rng = _sub_rng(seed, "hand", index)
    lo, hi = HAND_FACTOR_RANGE
    spec = preset(PRESETS[index % len(PRESETS)])
    if spec.kind != "parallel_jaw":
        spec = change_phalanges(spec, int(rng.integers(-1, 2)))
    pf = rng.uniform(lo, hi, size=3)
    fingers = []
    for f in spec.fingers:
        rf = float(rng.uniform(lo, hi))
        lf = rng.uniform(lo, hi, size=len(f.lengths))
        fingers.append(replace(
            f, radius=round(f.radius * rf, 6),
            lengths=tuple(round(float(x * y), 6) for x, y in zip(f.lengths, lf)),
            base_xyz=tuple(round(float(x * y), 6) for x, y in zip(f.base_xyz, pf))))
    out = replace(spec, name=f"corpus_hand_{index}", fingers=tuple(fingers),
                  palm_size=tuple(round(float(x * y), 6) for x, y in zip(spec.palm_size, pf)),
                  jaw_width=round(spec.jaw_width * float(rng.uniform(lo, hi)), 6))
    validate_spec(out)
    return out


def _hand_candidates(config: CorpusConfig, tmp: Path) -> list[_Candidate]:
    out = []
    for i in range(config.n_generated_hands):
        folder = write_hand(hand_variant(i, config.seed), tmp / f"hand_{i}").parent
        hand = load_hand(folder)
        cache = MeshCache(MeshResolver(hand.source.hand_dir, hand.source.urdf_path))
        for link in hand.token_links:
            mesh = link_mesh(hand.robot.link_map[link], cache)
            if mesh is not None:
                out.append(_Candidate(f"generated_hand/{i}/{link}", "link", "generated_hands",
                                      lambda m=mesh: m))
    return out


def _scaled(factory: Callable[[], trimesh.Trimesh], factors: np.ndarray
            ) -> Callable[[], trimesh.Trimesh]:
    def make() -> trimesh.Trimesh:
        m = factory()
        m.apply_transform(np.diag([*factors, 1.0]))
        return m
    return make


def _object_candidates(config: CorpusConfig) -> list[_Candidate]:
    out = []
    lo, hi = np.log(OBJECT_FACTOR_RANGE[0]), np.log(OBJECT_FACTOR_RANGE[1])
    for name, factory in default_objects().items():
        out.append(_Candidate(f"generated_object/{name}", "object", "generated_objects",
                              factory))
        for v in range(config.n_object_variants):
            factors = np.exp(_sub_rng(config.seed, "object", name, v).uniform(lo, hi, size=3))
            out.append(_Candidate(f"generated_object/{name}/var{v}", "object",
                                  "generated_objects", _scaled(factory, factors)))
    return out


def _file_candidate(path: Path, kind: str, source: str) -> _Candidate:
    rel = path.relative_to(pybullet_data_dir()).as_posix()
    return _Candidate(f"pybullet_data/{rel}", kind, source, lambda p=path: load_mesh_file(p))


def _candidates(config: CorpusConfig, tmp: Path) -> list[_Candidate]:
    root = pybullet_data_dir()
    out: list[_Candidate] = []
    if config.include_pybullet_meshes:
        out += [_file_candidate(root / r, "object", "pybullet_objects") for r in PYBULLET_OBJECTS]
    out += [_file_candidate(p, "object", "pybullet_random")
            for p in random_object_files(config.n_random_objects)]
    if config.include_pybullet_meshes:
        out += [_file_candidate(root / r, "link", "pybullet_links") for r in PYBULLET_LINKS]
    out += _hand_candidates(config, tmp)
    out += _object_candidates(config)
    return out


# --------------------------------------------------------------------------- corpus


class _Deduplicator:
    """Finds the kept shape an incoming one duplicates: the same content hash, or the same
    vertex and face counts and the same probe SDF (signatures computed only on such a tie)."""

    def __init__(self) -> None:
        self.probes = probe_points()
        self.by_hash: dict[str, str] = {}
        self.by_counts: dict[tuple[int, int], list[list]] = {}  # [name, mesh, signature]

    @staticmethod
    def _counts(nm: NormalisedMesh) -> tuple[int, int]:
        return len(nm.mesh.vertices), len(nm.mesh.faces)

    def _signature(self, entry: list) -> np.ndarray:
        if entry[2] is None:
            entry[2], entry[1] = signed_distance(self.probes, entry[1]), None
        return entry[2]

    def twin(self, nm: NormalisedMesh) -> str | None:
        """Name of the kept shape ``nm`` duplicates, or None."""
        if nm.content_hash in self.by_hash:
            return self.by_hash[nm.content_hash]
        group = self.by_counts.get(self._counts(nm), [])
        if group:
            sig = signed_distance(self.probes, nm.mesh)
            for entry in group:
                if np.abs(self._signature(entry) - sig).max() < NEAR_DUPLICATE_TOL:
                    return entry[0]
        return None

    def add(self, name: str, nm: NormalisedMesh) -> None:
        self.by_hash[nm.content_hash] = name
        self.by_counts.setdefault(self._counts(nm), []).append([name, nm.mesh, None])


def _arrays(nm: NormalisedMesh, config: CorpusConfig, cache_dir: Path | None
            ) -> tuple[dict[str, np.ndarray], bool]:
    """(arrays of one shape, whether they came from the cache); computes and caches a miss."""
    path = None
    if cache_dir is not None:
        path = cache_path(cache_dir, nm.content_hash, config.n_surface, config.n_queries,
                          shape_seed(config.seed, nm.content_hash))
        arrays = _read_cached(path, config.n_surface, config.n_queries)
        if arrays is not None:
            return arrays, True
    arrays = _sample(nm, config.n_surface, config.n_queries, config.seed)
    if path is not None:
        _write_cached(path, arrays)
    return arrays, False


class _HeldOut:
    """Signatures of the held-out shapes in both frames of :mod:`pipeline.shape.similarity`;
    ``match(mesh)`` → (held-out name, distance) of the first within
    :data:`~pipeline.shape.similarity.NEAR_DUPLICATE` in either frame, or None."""

    def __init__(self, shapes: Mapping[str, tuple[np.ndarray, np.ndarray]]) -> None:
        self.sigs = {frame: {n: shape_signature(v, f, frame) for n, (v, f) in shapes.items()}
                     for frame in ("unit_ball", "box")}

    def match(self, mesh: trimesh.Trimesh) -> tuple[str, float] | None:
        best = None
        for frame, refs in self.sigs.items():
            if not refs:
                continue
            hits = near_duplicates({"c": shape_signature(mesh.vertices, mesh.faces, frame)},
                                   refs, NEAR_DUPLICATE)
            if hits and (best is None or hits[0][2] < best[1]):
                best = (hits[0][1], hits[0][2])
        return best


def build_corpus(config: CorpusConfig, cache_dir: Path | None = None,
                 progress: Callable[[int, int], None] | None = None,
                 held_out: Mapping[str, tuple[np.ndarray, np.ndarray]] | None = None) -> Corpus:
    """Build (or read from ``cache_dir``) every record of the corpus described by ``config``.

    Candidates are processed in source order (:data:`SOURCES`); unreadable and degenerate
    meshes are skipped and duplicates dropped (both listed in ``result.report``).
    ``held_out``: name → (vertices (V, 3), faces (F, 3)) of shapes the encoder must never see
    (the evaluation objects): a candidate whose signature is within
    :data:`~pipeline.shape.similarity.NEAR_DUPLICATE` of one of them — in its unit-ball frame
    (the same shape at any size) or its per-axis box frame (the same shape stretched along its
    axes, e.g. the anisotropic variants of a default object) — is dropped and listed in
    ``report.excluded``.
    ``progress(done, total)`` is called after each candidate. Cache files are keyed by
    (content hash, S, Q, per-shape seed, :data:`CORPUS_VERSION`) and written atomically; an
    unreadable or mis-shaped cache file is recomputed and replaced. The normalised meshes are
    cached too (``cache_dir/meshes``, keyed by the input mesh's bytes), so a warm build only
    reads the mesh files and the cache.
    """
    t0 = time.perf_counter()
    records: list[ShapeRecord] = []
    kept = dict.fromkeys(SOURCES, 0)
    skipped: list[tuple[str, str]] = []
    duplicates: list[tuple[str, str]] = []
    excluded: list[tuple[str, str, float]] = []
    hits = 0
    cache = None if cache_dir is None else Path(cache_dir)
    with tempfile.TemporaryDirectory(prefix="shape_corpus_") as tmp:
        cands = _candidates(config, Path(tmp))
        dedup = _Deduplicator()
        guard = _HeldOut(held_out) if held_out else None
        for i, c in enumerate(cands):
            try:
                nm = _normalised(c.load(), cache)
            except InputError as e:
                skipped.append((c.name, e.message()))
            else:
                twin = dedup.twin(nm)
                hit = guard.match(nm.mesh) if guard is not None and twin is None else None
                if hit is not None:
                    excluded.append((c.name, hit[0], round(hit[1], 6)))
                elif twin is not None:
                    duplicates.append((c.name, twin))
                else:
                    dedup.add(c.name, nm)
                    arrays, hit = _arrays(nm, config, cache)
                    hits += hit
                    records.append(_record(nm, c.name, c.kind, arrays))
                    kept[c.source] += 1
            if progress is not None:
                progress(i + 1, len(cands))
    report = CorpusReport(len(cands), kept, tuple(skipped), tuple(duplicates), hits,
                          len(records) - hits, sum(not r.watertight for r in records),
                          time.perf_counter() - t0, tuple(excluded))
    return Corpus(records, config, report)


def _unit_key(seed: int, content_hash: str) -> float:
    """A uniform number in [0, 1) from (seed, content hash)."""
    return digest_seed("holdout", seed, content_hash) / 2.0**64


def split_holdout(records: Sequence[ShapeRecord], fraction: float = 0.1, seed: int = 0
                  ) -> tuple[list[ShapeRecord], list[ShapeRecord]]:
    """(train, held) by content hash, input order kept within each.

    A shape (distinct content hash) is held out when a uniform number drawn from
    (seed, hash) is below ``fraction``, so membership does not depend on list position or on
    the other shapes. Per kind with >= 2 distinct shapes and ``fraction > 0``: if none was drawn
    the lowest-drawn shape is held, if all were the highest-drawn one is trained on. Records
    with the same hash always land on the same side (a hash held for one kind is held for all).
    """
    if not 0.0 <= fraction < 1.0 or not math.isfinite(fraction):
        raise InputError(f"holdout fraction must be in [0, 1), got {fraction}")
    held_hashes: set[str] = set()
    if fraction > 0:
        for kind in sorted({r.kind for r in records}):
            hashes = sorted({r.content_hash for r in records if r.kind == kind})
            keys = {h: _unit_key(seed, h) for h in hashes}
            held = {h for h in hashes if keys[h] < fraction}
            if len(hashes) >= 2:
                if not held:
                    held = {min(hashes, key=keys.__getitem__)}
                elif len(held) == len(hashes):
                    held.discard(max(hashes, key=keys.__getitem__))
            held_hashes |= held
    train = [r for r in records if r.content_hash not in held_hashes]
    held_out = [r for r in records if r.content_hash in held_hashes]
    return train, held_out


def corpus_digest(records: Sequence[ShapeRecord], config: CorpusConfig | None = None) -> str:
    """sha256 hex over :data:`CORPUS_VERSION`, ``config`` (default: ``records.config`` for a
    :class:`Corpus`) and the sorted (content hash, kind, S, Q) of ``records``."""
    if config is None:
        config = getattr(records, "config", None)
    h = hashlib.sha256(f"somo shape corpus v{CORPUS_VERSION}\n".encode())
    cfg = asdict(config) if config is not None else None
    h.update((json.dumps(cfg, sort_keys=True) + "\n").encode())
    for line in sorted(f"{r.content_hash} {r.kind} {len(r.surface)} {len(r.queries)}"
                       for r in records):
        h.update((line + "\n").encode())
    return h.hexdigest()


__all__ = [
    "CORPUS_VERSION",
    "FLAT_RATIO",
    "KINDS",
    "MIN_FACES",
    "NEAR_DUPLICATE_TOL",
    "N_PROBES",
    "PYBULLET_LINKS",
    "PYBULLET_OBJECTS",
    "SOURCES",
    "Corpus",
    "CorpusConfig",
    "CorpusReport",
    "NormalisedMesh",
    "ShapeRecord",
    "build_corpus",
    "cache_path",
    "corpus_digest",
    "hand_variant",
    "load_mesh_file",
    "normalise_mesh",
    "probe_points",
    "pybullet_data_dir",
    "query_counts",
    "random_object_files",
    "shape_record",
    "shape_seed",
    "signed_distance",
    "split_holdout",
]
