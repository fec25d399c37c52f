"""Simulator-ready hands and objects: what pybullet loads for the stability test.

**Hand** (:func:`physics_hand_urdf`): the hand below its root frame (the six virtual root joints
removed, so the simulator's fixed base *is* the root frame), written as a URDF that pybullet
loads without warnings or surprises:

- collision shapes: each link's ``<collision>`` elements, or its ``<visual>`` ones when it has
  none (the CMap URDFs ship visuals only on some links). Primitives (box, sphere, cylinder,
  capsule) stay primitives; a mesh becomes its **convex hull** written as ``.obj`` into a cache
  folder keyed by content — pybullet collides a mesh of a moving link as its convex hull anyway,
  and a hull file loads faster and reads every format trimesh reads (pybullet cannot read
  ``.glb``/``.dae`` collision meshes reliably).
- inertials: the URDF's when it gives a positive mass; otherwise mass and inertia of the
  collision hulls at :data:`HAND_DENSITY`, and :data:`MIN_MASS` / :data:`MIN_INERTIA` for links
  without geometry (pybullet would give them 1 kg and unit inertia).
- no visuals, no ``<mimic>`` (the test drives mimic joints from their leaders' targets).
- **one simulator body per branch** (:func:`weld_branches`): the links welded to the root frame
  (the root and its fixed-joint descendants) form one fixed body, and every subtree hanging from
  them by a moving joint becomes its own fixed-base multibody. With the base fixed, the
  joint-space inertia of a tree is block-diagonal over these subtrees (nothing couples them
  through a body that cannot move), so the equations of motion are those of the whole hand;
  what changes is the cost: each contact, limit and motor row of the constraint solver spans
  only its branch's joints instead of every joint of the hand (measured 1.5× faster per test
  for Allegro and Shadow). Hand bodies never collide with each other (the whole hand had
  self-collision off too).

**Object** (:func:`object_body_parts`): the objects stage's convex decomposition, in the object
frame, with mass, centre of mass and principal inertia of the union of parts at the object's
density (the parts of a decomposition barely overlap, so their volumes add).
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import trimesh

from pipeline.geometry.sampling import farthest_point_indices
from pipeline.hands.links import MeshCache, geometry_mesh
from pipeline.hands.mesh_paths import MeshResolver
from pipeline.hands.model import HandModel
from pipeline.hands.urdf import (
    Geometry,
    Inertial,
    Link,
    RobotSpec,
    Shape,
    subtree,
    to_urdf_string,
)
from pipeline.physics.bodies import ObjectBody, PhysicsHand

HAND_DENSITY = 1000.0     # kg/m³ for links whose URDF gives no mass (≈ plastic/aluminium shell)
MIN_MASS = 1e-3           # kg
MIN_INERTIA = 1e-8        # kg·m²
_PRIMITIVES = ("box", "sphere", "cylinder", "capsule")


def capped_hull(vertices: np.ndarray, max_vertices: int) -> trimesh.Trimesh:
    """Convex hull of ``vertices`` (N, 3) with at most ``max_vertices`` vertices: the hull of the
    hull vertices' farthest-point samples (an inner approximation; for a 4 cm sphere and 64
    vertices it lies within ~1 mm of the full hull). Contact cost in the simulator grows with the
    vertex count of each convex shape (measured: a 642-vertex sphere hull makes an Allegro test
    ~4× slower than a 64-vertex one)."""
    hull = trimesh.Trimesh(np.asarray(vertices, dtype=np.float64)).convex_hull \
        if not isinstance(vertices, trimesh.Trimesh) else vertices.convex_hull
    if len(hull.vertices) > max_vertices:
        keep = hull.vertices[farthest_point_indices(hull.vertices, max_vertices)]
        hull = trimesh.convex.convex_hull(keep)
    return hull


def _hull_file(mesh: trimesh.Trimesh, cache_dir: Path, max_vertices: int
               ) -> tuple[Path, trimesh.Trimesh]:
    """Write the (capped) convex hull of ``mesh`` as OBJ, named by the hull's content."""
    hull = capped_hull(mesh, max_vertices)
    v = np.ascontiguousarray(hull.vertices, dtype="<f8")
    f = np.ascontiguousarray(hull.faces, dtype="<i8")
    key = hashlib.sha256(v.tobytes() + f.tobytes()).hexdigest()[:20]
    path = cache_dir / f"hull-{key}.obj"
    if not path.is_file():
        cache_dir.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".tmp{id(mesh)}")
        tmp.write_text(trimesh.exchange.obj.export_obj(hull, include_normals=False,
                                                       include_texture=False))
        tmp.replace(path)
    return path, hull


def _mass_properties(meshes: list[trimesh.Trimesh], density: float
                     ) -> tuple[float, np.ndarray, np.ndarray]:
    """(mass kg, centre of mass (3,), inertia (3, 3) about the COM) of convex pieces."""
    mass, com, inertia = 0.0, np.zeros(3), np.zeros((3, 3))
    props = []
    for m in meshes:
        vol = float(abs(m.volume)) if m.is_volume else float(m.convex_hull.volume)
        mp = m if m.is_volume else m.convex_hull
        props.append((density * vol, mp.center_mass, mp.moment_inertia * density))
    mass = sum(p[0] for p in props)
    if mass <= 0:
        return 0.0, np.zeros(3), np.zeros((3, 3))
    com = sum(p[0] * p[1] for p in props) / mass
    for m_i, c_i, I_i in props:   # parallel-axis theorem to the common COM
        d = c_i - com
        inertia += I_i + m_i * (np.dot(d, d) * np.eye(3) - np.outer(d, d))
    return mass, com, inertia


def _physical_inertia(I: np.ndarray) -> bool:
    """Positive principal moments that satisfy the triangle inequality (what a rigid body can
    have; pybullet zeroes the inertia of a link that violates it)."""
    I = np.asarray(I, dtype=np.float64)
    if not np.all(np.isfinite(I)) or not np.allclose(I, I.T, atol=1e-12):
        return False
    e = np.sort(np.linalg.eigvalsh(I))
    return bool(e[0] > 0 and e[0] + e[1] >= e[2] * (1 - 1e-9))


def _origin(translation: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = translation
    return T


def physics_hand_urdf(hand: HandModel, cache_dir: Path, max_hull_vertices: int = 64
                      ) -> PhysicsHand:
    """Write the hand's simulator URDF (module docstring) under ``cache_dir``; reuses files
    with the same content. Raises URDFError / MeshNotFoundError for unreadable meshes."""
    cache_dir = Path(cache_dir)
    meshes = MeshCache(MeshResolver(hand.source.hand_dir, hand.source.urdf_path))
    links = []
    extent: dict[str, float] = {}
    for link in hand.robot.links:
        shapes = link.collisions or link.visuals
        out: list[Shape] = []
        pieces: list[trimesh.Trimesh] = []
        for s in shapes:
            g = s.geometry
            m = geometry_mesh(g, meshes, s.line)
            m.apply_transform(s.origin)
            pieces.append(m)
            if g.kind in _PRIMITIVES:
                out.append(Shape(g, s.origin, s.line))
            else:
                path, _ = _hull_file(m, cache_dir / "hulls", max_hull_vertices)   # hull already in link frame
                out.append(Shape(Geometry("mesh", filename=path.as_posix()), np.eye(4), s.line))
        extent[link.name] = max((float(np.linalg.norm(m.vertices, axis=1).max())
                                 for m in pieces), default=0.0)
        inertial = link.inertial
        if inertial is None or not inertial.mass > 0:
            mass, com, I = _mass_properties(pieces, HAND_DENSITY) if pieces else (0.0, None, None)
            if mass < MIN_MASS:
                inertial = Inertial(MIN_MASS, _origin(com if com is not None else np.zeros(3)),
                                    np.eye(3) * MIN_INERTIA)
            else:
                inertial = Inertial(mass, _origin(com), I + np.eye(3) * MIN_INERTIA)
        elif not _physical_inertia(inertial.inertia):
            # the URDF's mass with a physically valid inertia: the hulls' shape scaled to that
            # mass, or a solid sphere of the link's size (pybullet zeroes invalid tensors)
            mass = inertial.mass
            m_h, _com_h, I_h = _mass_properties(pieces, 1.0) if pieces else (0.0, None, None)
            if m_h > 0:
                I = I_h * (mass / m_h)
            else:
                r = 0.01
                I = np.eye(3) * 0.4 * mass * r * r
            inertial = Inertial(mass, inertial.origin, I + np.eye(3) * MIN_INERTIA)
        links.append(Link(link.name, visuals=(), collisions=tuple(out), inertial=inertial,
                          line=link.line))
    robot = replace(hand.robot, links=tuple(links))
    path = _write_urdf(robot, hand.name, cache_dir)
    bodies = tuple(_write_urdf(b, f"{hand.name}.{i}", cache_dir)
                   for i, b in enumerate(weld_branches(robot)))
    return PhysicsHand(path, hand.joint_names, _reach(hand, extent), bodies)


def _write_urdf(robot: RobotSpec, stem: str, cache_dir: Path) -> Path:
    """``robot`` as ``<stem>-<content hash>.urdf`` under ``cache_dir`` (reused when present)."""
    text = to_urdf_string(robot, geometry=True, mimic=False)
    key = hashlib.sha256(text.encode()).hexdigest()[:20]
    path = cache_dir / f"{stem}-{key}.urdf"
    if not path.is_file():
        cache_dir.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".tmp{os.getpid()}")
        tmp.write_text(text)
        tmp.replace(path)
    return path


def weld_branches(robot: RobotSpec) -> list[RobotSpec]:
    """The fixed-base hand ``robot`` as independent fixed-base bodies (module docstring).

    The first body holds the links welded to the root (the root and its descendants through
    fixed joints), when any of them has collision geometry; then one body per moving joint whose
    parent is welded, in file order: a geometry-less copy of the root link as its fixed base, that
    joint (its origin re-expressed in the root frame) and the subtree below it. Every body's
    base frame is the root frame, so its link poses equal the whole hand's.
    """
    root = robot.root
    welded: dict[str, np.ndarray] = {root: np.eye(4)}    # link -> root_T_link
    stack, branches = [root], []
    while stack:
        n = stack.pop()
        for j in robot.child_joints(n):
            if j.type == "fixed":
                welded[j.child] = welded[n] @ j.origin
                stack.append(j.child)
            else:
                branches.append(j)
    order = {j.name: i for i, j in enumerate(robot.joints)}
    branches.sort(key=lambda j: order[j.name])
    out = []
    base_links = tuple(l for l in robot.links if l.name in welded)
    if any(l.collisions for l in base_links):
        out.append(replace(robot, links=base_links,
                           joints=tuple(j for j in robot.joints if j.child in welded)))
    anchor = Link(root, inertial=Inertial(MIN_MASS, np.eye(4), np.eye(3) * MIN_INERTIA))
    for j in branches:
        sub = subtree(robot, j.child)
        joint = replace(j, parent=root, origin=welded[j.parent] @ j.origin)
        out.append(replace(robot, name=f"{robot.name}_{j.name}", links=(anchor,) + sub.links,
                           joints=(joint,) + sub.joints))
    return out


def _reach(hand: HandModel, extent: dict[str, float]) -> float:
    """Upper bound of |p| over the hand's collision points and configurations (triangle
    inequality along each chain; rotations about a joint do not change lengths)."""
    offset = {hand.robot.root: 0.0}
    stack = [hand.robot.root]
    while stack:
        n = stack.pop()
        for j in hand.robot.child_joints(n):
            travel = max(abs(j.lower), abs(j.upper)) if j.type == "prismatic" else 0.0
            offset[j.child] = offset[n] + float(np.linalg.norm(j.origin[:3, 3])) + travel
            stack.append(j.child)
    return max(offset[n] + extent.get(n, 0.0) for n in offset)


def object_body_parts(hull_vertices: np.ndarray, hull_faces: np.ndarray,
                      hull_offsets: np.ndarray, density: float, max_hull_vertices: int = 64
                      ) -> ObjectBody:
    """The objects stage's decomposition (``hull_vertices`` (V, 3), ``hull_faces`` (F, 3) indices
    into all vertices, ``hull_offsets`` (P + 1, 2) vertex / face offsets; see
    :class:`~pipeline.objects.decomposition.ConvexParts`) → :class:`ObjectBody`."""
    parts, faces, meshes = [], [], []
    for i in range(len(hull_offsets) - 1):
        v0, f0 = hull_offsets[i]
        v1, f1 = hull_offsets[i + 1]
        v = np.asarray(hull_vertices[v0:v1], dtype=np.float64)
        f = np.asarray(hull_faces[f0:f1], dtype=np.int64) - v0
        if len(v) < 4:
            continue
        m = trimesh.Trimesh(v, f, process=False)
        if not m.is_volume:
            m = m.convex_hull
        c = capped_hull(m, max_hull_vertices)
        parts.append(np.asarray(c.vertices, dtype=np.float64))
        faces.append(np.asarray(c.faces, dtype=np.int64))
        meshes.append(m)
    mass, com, I = _mass_properties(meshes, density)
    evals, evecs = np.linalg.eigh(I)
    if np.linalg.det(evecs) < 0:
        evecs[:, 0] *= -1
    return ObjectBody(tuple(parts), tuple(faces), mass, com, np.maximum(evals, 1e-12), evecs)


def write_parts_obj(body: ObjectBody, cache_dir: Path) -> Path:
    """The convex parts as one Wavefront OBJ with one ``o`` object per part (pybullet builds a
    compound of convex hulls from it), named by content, under ``cache_dir``."""
    lines, base = [], 1
    for i, (v, f) in enumerate(zip(body.parts, body.faces)):
        lines.append(f"o part{i}")
        lines += [f"v {x!r} {y!r} {z!r}" for x, y, z in v.tolist()]
        lines += [f"f {a + base} {b + base} {c + base}" for a, b, c in f.tolist()]
        base += len(v)
    text = "\n".join(lines) + "\n"
    path = Path(cache_dir) / f"object-{hashlib.sha256(text.encode()).hexdigest()[:20]}.obj"
    if not path.is_file():
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".tmp{os.getpid()}")
        tmp.write_text(text)
        tmp.replace(path)
    return path
