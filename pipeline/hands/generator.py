"""Procedural robot-hand generator: writes a real URDF plus a folder of STL meshes.

The generator turns a small, frozen description (:class:`HandSpec` made of
:class:`FingerSpec`) into ``<out_dir>/<name>.urdf`` and ``<out_dir>/meshes/*.stl``.
It is meant for hand-design studies (remove a finger, add a phalanx, ...) and for
testing grasp pipelines on many different kinematic structures.

Units
-----
SI everywhere: metres, radians, kilograms, kg*m^2, N or N*m, m/s or rad/s.

Frame convention
----------------
* The root link is ``palm``; its origin is the **wrist**.
* palm ``+z`` is the finger direction: fingers leave the palm through its top face
  (the palm box spans ``z in [0, palm_z]``, ``x in [-palm_x/2, palm_x/2]``,
  ``y in [-palm_y/2, palm_y/2]``).
* palm ``+y`` is the palm normal, i.e. the grasping side where an object would be.
* palm ``+x`` is lateral (``x = y cross z``; the thumb of the presets is on ``+x``).

Finger convention
-----------------
Each finger has a *base frame* given by ``FingerSpec.base_xyz`` / ``base_rpy`` (URDF
rpy, i.e. ``R = Rz(yaw) Ry(pitch) Rx(roll)``) relative to the palm.  In that frame
the straight finger extends along local ``+z`` and **flexes towards local +y** for
positive joint values (flexion axis is local ``-x``).  ``base_xyz`` is the centre of
the first knuckle.  For fingers with ``base_rpy == (0, 0, 0)`` this means flexion
curls the finger towards palm ``+y``.  The opposing finger of the ``three_finger``
preset is mounted with yaw ``pi`` so that it closes towards palm ``-y``, onto the
other two.

The joint chain of a finger with prefix ``P`` (``finger<i>`` or ``thumb``; ``<i>`` is
the index in ``HandSpec.fingers``) is::

    palm -[P_oppose]-> P_oppose_link -[P_abduct]-> P_abduct_link
         -[P_flex1]-> P_link1 -[P_flex2]-> P_link2 ... P_link<n> -[P_tip_joint]-> P_tip

* ``P_oppose`` (only if ``opposition``): revolute about the palm ``+z`` axis through
  the finger base, signed so that positive values swing the thumb (mounted on the
  palm side ``x != 0``) towards palm ``+y``, i.e. in front of the palm where, together
  with flexion, it opposes the fingers.  The flexion direction turns with it: for a
  thumb on ``+x`` at opposition ``pi/2`` it curls towards ``-x`` (across the palm).
* ``P_abduct`` (only if ``abduction``): revolute about ``FingerSpec.abduction_axis``
  (base frame; default local ``+y`` = the palm normal, positive moves the tip
  towards local ``+x``).  The ``three_finger`` preset uses local ``+z`` (a
  Barrett/Robotiq-like spread about the approach axis).
* ``P_flex<k>``: revolute about local ``-x``; joint ``k`` sits at the distal knuckle
  centre of phalanx ``k-1`` (``lengths`` are knuckle-centre to knuckle-centre).
* ``P_link<k>`` is a capsule of radius ``radius`` around the segment
  ``z in [0, lengths[k-1]]`` of its own frame (the link frame is at its joint).
* ``P_tip`` is a fixed-joint fingertip link whose frame is at the centre of the
  fingertip hemisphere (``z = lengths[-1]`` in ``P_link<n>``); it carries a sphere
  of radius ``radius``; the fingertip surface is ``radius`` beyond that frame.
  Intermediate links ``P_oppose_link`` / ``P_abduct_link`` have zero length and no
  geometry (tiny inertial only).

Parallel-jaw kind
-----------------
``kind="parallel_jaw"`` takes exactly two one-phalanx fingers.  Each jaw
``finger<i>_link1`` is a box (thickness ``2*radius`` along local x, width
``jaw_width`` along local y, height ``lengths[0]`` along local z) that slides on the
prismatic joint ``finger<i>_slide`` along its local ``+x``; the preset mounts jaw 1
with yaw ``pi`` so the jaws move along palm ``+x`` / ``-x`` towards each other for
positive values (``[0, jaw_stroke]``; at ``jaw_stroke`` the pads touch).
``finger1_slide`` is a ``<mimic>`` of ``finger0_slide`` (multiplier 1, offset 0):
one independent DOF, two stored joints.  ``finger<i>_tip`` is a fixed pad link on
the inner face (its local ``+x`` points at the other jaw).

Mimic joints
------------
``FingerSpec.distal_coupling = m`` makes the last flexion joint a mimic of the one
before it (``q_last = m * q_prev``).  ``FingerSpec.abduction_mimic = (j, m)`` makes
the finger's abduction joint a mimic of finger ``j``'s abduction joint.

Output is deterministic: the same spec gives byte-identical files.
"""

from __future__ import annotations

import math
import os
import re
import shutil
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Optional
from xml.sax.saxutils import quoteattr

import numpy as np
import trimesh

__all__ = [
    "FingerSpec",
    "HandSpec",
    "PRESETS",
    "change_phalanges",
    "finger_prefix",
    "joint_counts",
    "preset",
    "remove_finger",
    "tip_links",
    "validate_spec",
    "write_hand",
]

KINDS = ("articulated", "parallel_jaw")
PRESETS = ("parallel_jaw", "three_finger", "four_finger", "five_finger")

_NAME_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_\-]*$")
_CAPSULE_COUNT = (12, 8)  # -> 192 faces per capsule
_SPHERE_SUBDIV = 1  # -> 80 faces per fingertip sphere
_PAD_THICKNESS = 0.003  # m, parallel-jaw pad thickness (along the closing axis)
_CLEAR = 0.002  # m, preset gap between a knuckle sphere and the palm surface
_VIRTUAL_MASS = 1e-3  # kg, zero-length intermediate links
_VIRTUAL_INERTIA = 1e-8  # kg*m^2


@dataclass(frozen=True)
class FingerSpec:
    """One finger (or the thumb).

    Lengths/radius/positions in metres, angles in radians.  ``base_xyz`` /
    ``base_rpy`` place the finger base frame (first knuckle centre) in the palm
    frame; in that frame the finger extends along ``+z`` and flexes towards ``+y``.
    """

    n_phalanges: int
    lengths: tuple[float, ...]
    radius: float
    base_xyz: tuple[float, float, float]
    base_rpy: tuple[float, float, float]
    abduction: bool
    opposition: bool = False
    flex_limits: tuple[float, float] = (0.0, 1.6)
    abduction_limits: tuple[float, float] = (-0.35, 0.35)
    opposition_limits: tuple[float, float] = (0.0, 1.5)
    abduction_axis: tuple[float, float, float] = (0.0, 1.0, 0.0)
    distal_coupling: Optional[float] = None
    abduction_mimic: Optional[tuple[int, float]] = None


@dataclass(frozen=True)
class HandSpec:
    """A whole hand: palm box (metres) plus fingers, see the module docstring."""

    name: str
    palm_size: tuple[float, float, float]
    fingers: tuple[FingerSpec, ...]
    kind: str = "articulated"
    density: float = 1000.0  # kg/m^3
    effort: float = 2.0  # N*m (revolute) or N (prismatic)
    velocity: float = 3.0  # rad/s (revolute) or m/s (prismatic)
    damping: float = 0.1
    jaw_stroke: float = 0.04  # m, per jaw (parallel_jaw only)
    jaw_width: float = 0.02  # m, jaw extent along palm y (parallel_jaw only)


# --------------------------------------------------------------------------- #
# spec helpers
# --------------------------------------------------------------------------- #


def finger_prefix(spec: HandSpec, index: int) -> str:
    """Name prefix of finger ``index``: ``thumb`` (``thumb<i>`` if several) or ``finger<i>``."""
    f = spec.fingers[index]
    if f.opposition and spec.kind == "articulated":
        n_thumbs = sum(1 for g in spec.fingers if g.opposition)
        return "thumb" if n_thumbs == 1 else f"thumb{index}"
    return f"finger{index}"


def tip_links(spec: HandSpec) -> list[str]:
    """Fingertip (or jaw-pad) link names, in ``spec.fingers`` order."""
    return [f"{finger_prefix(spec, i)}_tip" for i in range(len(spec.fingers))]


def joint_counts(spec: HandSpec) -> dict[str, int]:
    """Counts implied by ``spec``: links, joints (all), movable joints, mimic joints,
    independent DOF (= movable - mimic)."""
    if spec.kind == "parallel_jaw":
        links, movable, mimic = 1 + 2 * len(spec.fingers), len(spec.fingers), len(spec.fingers) - 1
    else:
        links, movable, mimic = 1, 0, 0
        for f in spec.fingers:
            extra = int(f.opposition) + int(f.abduction)
            links += extra + f.n_phalanges + 1
            movable += extra + f.n_phalanges
            mimic += int(f.distal_coupling is not None) + int(f.abduction_mimic is not None)
    return {
        "links": links,
        "joints": links - 1,
        "movable": movable,
        "mimic": mimic,
        "independent": movable - mimic,
    }


def _finite(*xs: float) -> bool:
    return all(isinstance(x, (int, float)) and math.isfinite(x) for x in xs)


def validate_spec(spec: HandSpec) -> None:
    """Raise ``ValueError`` if ``spec`` is inconsistent."""
    if not isinstance(spec.name, str) or not _NAME_RE.match(spec.name):
        raise ValueError(f"hand name must match {_NAME_RE.pattern!r}: {spec.name!r}")
    if spec.kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {spec.kind!r}")
    if len(spec.palm_size) != 3 or not _finite(*spec.palm_size) or min(spec.palm_size) <= 0:
        raise ValueError(f"palm_size must be 3 positive numbers: {spec.palm_size}")
    if not _finite(spec.density, spec.effort, spec.velocity, spec.damping):
        raise ValueError("density/effort/velocity/damping must be finite")
    if spec.density <= 0 or spec.effort <= 0 or spec.velocity <= 0 or spec.damping < 0:
        raise ValueError("density, effort, velocity must be > 0 and damping >= 0")
    if not spec.fingers:
        raise ValueError("a hand needs at least one finger")
    n = len(spec.fingers)
    for i, f in enumerate(spec.fingers):
        where = f"finger {i}"
        if not isinstance(f.n_phalanges, int) or f.n_phalanges < 1:
            raise ValueError(f"{where}: n_phalanges must be an int >= 1")
        if len(f.lengths) != f.n_phalanges:
            raise ValueError(f"{where}: {len(f.lengths)} lengths for {f.n_phalanges} phalanges")
        if not _finite(*f.lengths, f.radius) or min(f.lengths) <= 0 or f.radius <= 0:
            raise ValueError(f"{where}: lengths and radius must be positive")
        if len(f.base_xyz) != 3 or len(f.base_rpy) != 3 or not _finite(*f.base_xyz, *f.base_rpy):
            raise ValueError(f"{where}: base_xyz/base_rpy must be 3 finite numbers")
        for lim_name in ("flex_limits", "abduction_limits", "opposition_limits"):
            lo, hi = getattr(f, lim_name)
            if not _finite(lo, hi) or lo > hi:
                raise ValueError(f"{where}: {lim_name} must be finite with lower <= upper")
        axis = np.asarray(f.abduction_axis, dtype=float)
        if axis.shape != (3,) or not np.all(np.isfinite(axis)) or np.linalg.norm(axis) < 1e-9:
            raise ValueError(f"{where}: abduction_axis must be a non-zero 3-vector")
        if f.distal_coupling is not None:
            if f.n_phalanges < 2 or not _finite(f.distal_coupling):
                raise ValueError(f"{where}: distal_coupling needs >= 2 phalanges and a finite value")
        if f.abduction_mimic is not None:
            j, m = f.abduction_mimic
            if not f.abduction:
                raise ValueError(f"{where}: abduction_mimic without abduction")
            if not isinstance(j, int) or not 0 <= j < n or j == i or not _finite(m):
                raise ValueError(f"{where}: bad abduction_mimic {f.abduction_mimic}")
            src = spec.fingers[j]
            if not src.abduction or src.abduction_mimic is not None:
                raise ValueError(f"{where}: abduction_mimic source {j} must have an independent abduction joint")
    if spec.kind == "parallel_jaw":
        if n != 2:
            raise ValueError("parallel_jaw needs exactly two jaws")
        for i, f in enumerate(spec.fingers):
            if f.n_phalanges != 1 or f.abduction or f.opposition or f.distal_coupling is not None:
                raise ValueError(f"jaw {i}: one phalanx, no abduction/opposition/coupling")
        if not _finite(spec.jaw_stroke, spec.jaw_width) or spec.jaw_stroke <= 0 or spec.jaw_width <= 0:
            raise ValueError("jaw_stroke and jaw_width must be positive")


# --------------------------------------------------------------------------- #
# presets
# --------------------------------------------------------------------------- #


def preset(name: str) -> HandSpec:
    """Return one of the built-in hands (see :data:`PRESETS`)."""
    if name == "parallel_jaw":
        # Franka-like: 8 cm total opening, jaws touch when fully closed.
        palm = (0.20, 0.06, 0.06)
        r, stroke, length = 0.008, 0.04, 0.05
        bx = stroke + r + _PAD_THICKNESS
        jaw = dict(n_phalanges=1, lengths=(length,), radius=r, abduction=False)
        return HandSpec(
            name="parallel_jaw",
            palm_size=palm,
            fingers=(
                FingerSpec(base_xyz=(-bx, 0.0, palm[2]), base_rpy=(0.0, 0.0, 0.0), **jaw),
                FingerSpec(base_xyz=(bx, 0.0, palm[2]), base_rpy=(0.0, 0.0, math.pi), **jaw),
            ),
            kind="parallel_jaw",
            effort=20.0,
            velocity=0.2,
            jaw_stroke=stroke,
            jaw_width=0.02,
        )
    if name == "three_finger":
        # Robotiq-3F/Barrett-like: two spreading fingers facing one opposing finger.
        palm = (0.10, 0.09, 0.05)
        r = 0.01
        lengths = (0.05, 0.035, 0.025)
        z = palm[2] + r + _CLEAR
        common = dict(n_phalanges=3, lengths=lengths, radius=r, abduction_axis=(0.0, 0.0, 1.0))
        return HandSpec(
            name="three_finger",
            palm_size=palm,
            fingers=(
                FingerSpec(base_xyz=(0.03, -0.03, z), base_rpy=(0.0, 0.0, 0.0), abduction=True,
                           abduction_limits=(-0.6, 0.6), **common),
                FingerSpec(base_xyz=(-0.03, -0.03, z), base_rpy=(0.0, 0.0, 0.0), abduction=True,
                           abduction_limits=(-0.6, 0.6), abduction_mimic=(0, -1.0), **common),
                FingerSpec(base_xyz=(0.0, 0.03, z), base_rpy=(0.0, 0.0, math.pi), abduction=False,
                           **common),
            ),
            effort=5.0,
            velocity=2.0,
        )
    if name == "four_finger":
        # Allegro-like: 3 fingers (abduction + 3 flexion) + opposable thumb (4 joints).
        palm = (0.11, 0.04, 0.095)
        r = 0.0098
        lengths = (0.054, 0.0384, 0.0267)
        z = palm[2] + r + _CLEAR
        fingers = tuple(
            FingerSpec(n_phalanges=3, lengths=lengths, radius=r, base_xyz=(x, 0.0, z),
                       base_rpy=(0.0, 0.0, 0.0), abduction=True, abduction_limits=(-0.47, 0.47))
            for x in (0.0435, 0.0, -0.0435)  # index (next to the thumb), middle, ring
        )
        thumb = FingerSpec(n_phalanges=3, lengths=(0.0554, 0.0514, 0.0423), radius=r,
                           base_xyz=(palm[0] / 2 + r + _CLEAR, 0.005, 0.03), base_rpy=(0.0, 0.8, 0.0),
                           abduction=False, opposition=True, opposition_limits=(0.0, 1.5))
        return HandSpec(name="four_finger", palm_size=palm, fingers=fingers + (thumb,),
                        effort=0.7, velocity=6.0)
    if name == "five_finger":
        # Shadow-like: 4 fingers (J4 abduction, J3, J2, J1 = 0.7*J2) + 5-joint thumb.
        palm = (0.09, 0.025, 0.10)
        r = 0.009
        lengths = (0.045, 0.025, 0.026)  # ~9.6 cm knuckle to tip centre
        fingers = tuple(
            FingerSpec(n_phalanges=3, lengths=tuple(round(s * l, 6) for l in lengths), radius=r,
                       base_xyz=(x, 0.0, palm[2] + r + _CLEAR + dz), base_rpy=(0.0, 0.0, 0.0),
                       abduction=True, distal_coupling=0.7)
            # first finger, middle, ring, little (little finger 15 % shorter)
            for x, dz, s in ((0.033, 0.0, 1.0), (0.011, 0.004, 1.0), (-0.011, 0.0, 1.0), (-0.033, 0.0, 0.85))
        )
        thumb = FingerSpec(n_phalanges=3, lengths=(0.038, 0.032, 0.0275), radius=0.0095,
                           base_xyz=(palm[0] / 2 + 0.0095 + _CLEAR, 0.006, 0.03), base_rpy=(0.0, 0.7, 0.0),
                           abduction=True, opposition=True, abduction_limits=(-0.5, 0.5),
                           opposition_limits=(0.0, 1.5))
        return HandSpec(name="five_finger", palm_size=palm, fingers=fingers + (thumb,),
                        effort=2.0, velocity=4.0)
    raise ValueError(f"unknown preset {name!r}; choose from {PRESETS}")


# --------------------------------------------------------------------------- #
# design-study edits
# --------------------------------------------------------------------------- #


def remove_finger(spec: HandSpec, index: int, name: Optional[str] = None) -> HandSpec:
    """Return ``spec`` without finger ``index`` (name gets ``_rm<index>`` unless given).

    Abduction mimics that referenced the removed finger become independent joints;
    other mimic indices are shifted.  Raises ``ValueError`` for parallel-jaw hands or
    when the last finger would be removed, ``IndexError`` for a bad index.
    """
    if spec.kind == "parallel_jaw":
        raise ValueError("cannot remove a jaw of a parallel-jaw gripper")
    n = len(spec.fingers)
    if not -n <= index < n:
        raise IndexError(f"finger index {index} out of range for {n} fingers")
    index %= n
    if n == 1:
        raise ValueError("cannot remove the only finger")
    new = []
    for i, f in enumerate(spec.fingers):
        if i == index:
            continue
        if f.abduction_mimic is not None:
            j, m = f.abduction_mimic
            if j == index:
                f = replace(f, abduction_mimic=None)
            elif j > index:
                f = replace(f, abduction_mimic=(j - 1, m))
        new.append(f)
    out = replace(spec, name=name or f"{spec.name}_rm{index}", fingers=tuple(new))
    validate_spec(out)
    return out


def _resample_lengths(lengths: tuple[float, ...], n_new: int) -> tuple[float, ...]:
    """Split the same total length into ``n_new`` phalanges following the old profile."""
    lengths_a = np.asarray(lengths, dtype=float)
    cum = np.concatenate([[0.0], np.cumsum(lengths_a)])
    total = float(cum[-1])
    t_old = np.linspace(0.0, 1.0, len(lengths_a) + 1)
    c_new = np.interp(np.linspace(0.0, 1.0, n_new + 1), t_old, cum)
    c_new[0], c_new[-1] = 0.0, total
    return tuple(float(round(x, 9)) for x in np.diff(c_new))


def change_phalanges(spec: HandSpec, delta: int, name: Optional[str] = None) -> HandSpec:
    """Add (``delta > 0``) or remove (``delta < 0``) phalanges on every finger and thumb.

    Each finger keeps its total length (knuckle to fingertip centre); the new
    phalanx lengths follow the old proximal-to-distal length profile.  A distal
    coupling is dropped where a finger ends up with one phalanx.  The name gets
    ``_ph_plus<d>`` / ``_ph_minus<d>`` unless given.  Raises ``ValueError`` if any
    finger would drop below one phalanx, or for parallel-jaw hands.
    """
    if spec.kind == "parallel_jaw":
        raise ValueError("parallel-jaw grippers have fixed one-phalanx jaws")
    if not isinstance(delta, int):
        raise ValueError("delta must be an int")
    new = []
    for i, f in enumerate(spec.fingers):
        n_new = f.n_phalanges + delta
        if n_new < 1:
            raise ValueError(f"finger {i} would have {n_new} phalanges")
        coupling = f.distal_coupling if n_new >= 2 else None
        new.append(replace(f, n_phalanges=n_new, lengths=_resample_lengths(f.lengths, n_new),
                           distal_coupling=coupling))
    if name is None:
        name = spec.name if delta == 0 else f"{spec.name}_ph_{'plus' if delta > 0 else 'minus'}{abs(delta)}"
    out = replace(spec, name=name, fingers=tuple(new))
    validate_spec(out)
    return out


# --------------------------------------------------------------------------- #
# geometry / formatting
# --------------------------------------------------------------------------- #


def _f(x: float) -> str:
    x = float(x)
    if abs(x) < 1e-15:
        return "0"
    return repr(x)  # shortest round-trip representation, deterministic


def _v(xs) -> str:
    return " ".join(_f(x) for x in xs)


def _rot_rpy(rpy) -> np.ndarray:
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def _capsule(radius: float, length: float) -> trimesh.Trimesh:
    m = trimesh.creation.capsule(height=length, radius=radius, count=list(_CAPSULE_COUNT))
    m.apply_translation([0.0, 0.0, length / 2.0])
    return m


def _box(extents, center) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=list(extents), transform=trimesh.transformations.translation_matrix(center))


def _sphere(radius: float) -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions=_SPHERE_SUBDIV, radius=radius)


def _inertial_xml(mesh: Optional[trimesh.Trimesh], density: float) -> str:
    if mesh is None:
        mass, com, inertia = _VIRTUAL_MASS, np.zeros(3), np.eye(3) * _VIRTUAL_INERTIA
    else:
        m = mesh.copy()
        m.density = density
        mass = float(m.mass)
        com = np.asarray(m.center_mass, dtype=float)
        inertia = np.asarray(m.moment_inertia, dtype=float)
        inertia = 0.5 * (inertia + inertia.T)
        scale = float(np.max(np.abs(np.diag(inertia))))
        inertia = np.where(np.abs(inertia) < 1e-9 * scale, 0.0, inertia)
        com = np.where(np.abs(com) < 1e-12, 0.0, com)
        if mass <= 0 or np.min(np.linalg.eigvalsh(inertia)) <= 0:
            raise ValueError("degenerate mesh: non-positive mass or inertia")
    i = inertia
    return (
        "    <inertial>\n"
        f'      <origin xyz="{_v(com)}" rpy="0 0 0"/>\n'
        f'      <mass value="{_f(mass)}"/>\n'
        f'      <inertia ixx="{_f(i[0, 0])}" ixy="{_f(i[0, 1])}" ixz="{_f(i[0, 2])}" '
        f'iyy="{_f(i[1, 1])}" iyz="{_f(i[1, 2])}" izz="{_f(i[2, 2])}"/>\n'
        "    </inertial>\n"
    )


_COLORS = {
    "palm": (0.55, 0.55, 0.58, 1.0),
    "phalanx": (0.25, 0.25, 0.28, 1.0),
    "tip": (0.15, 0.35, 0.75, 1.0),
}


class _Builder:
    """Accumulates links/joints (XML text) and meshes (STL bytes)."""

    def __init__(self, spec: HandSpec) -> None:
        self.spec = spec
        self.links: list[str] = []
        self.joints: list[str] = []
        self.meshes: dict[str, bytes] = {}

    def link(self, name: str, mesh: Optional[trimesh.Trimesh], color: str = "phalanx") -> None:
        body = _inertial_xml(mesh, self.spec.density)
        if mesh is not None:
            fname = f"meshes/{name}.stl"
            self.meshes[fname] = mesh.export(file_type="stl")
            rgba = _v(_COLORS[color])
            geom = f'      <geometry>\n        <mesh filename="{fname}"/>\n      </geometry>\n'
            body += (
                "    <visual>\n"
                '      <origin xyz="0 0 0" rpy="0 0 0"/>\n'
                f"{geom}"
                f'      <material name="hg_{color}">\n        <color rgba="{rgba}"/>\n      </material>\n'
                "    </visual>\n"
                "    <collision>\n"
                '      <origin xyz="0 0 0" rpy="0 0 0"/>\n'
                f"{geom}"
                "    </collision>\n"
            )
        self.links.append(f"  <link name={quoteattr(name)}>\n{body}  </link>\n")

    def joint(
        self,
        name: str,
        jtype: str,
        parent: str,
        child: str,
        xyz=(0.0, 0.0, 0.0),
        rpy=(0.0, 0.0, 0.0),
        axis=None,
        limits=None,
        mimic: Optional[tuple[str, float]] = None,
    ) -> None:
        s = [
            f"  <joint name={quoteattr(name)} type={quoteattr(jtype)}>\n",
            f"    <parent link={quoteattr(parent)}/>\n",
            f"    <child link={quoteattr(child)}/>\n",
            f'    <origin xyz="{_v(xyz)}" rpy="{_v(rpy)}"/>\n',
        ]
        if jtype != "fixed":
            a = np.asarray(axis, dtype=float)
            a = a / np.linalg.norm(a)
            a = np.where(np.abs(a) < 1e-12, 0.0, a)
            lo, hi = limits
            s.append(f'    <axis xyz="{_v(a)}"/>\n')
            s.append(
                f'    <limit lower="{_f(lo)}" upper="{_f(hi)}" effort="{_f(self.spec.effort)}" '
                f'velocity="{_f(self.spec.velocity)}"/>\n'
            )
            s.append(f'    <dynamics damping="{_f(self.spec.damping)}" friction="0"/>\n')
            if mimic is not None:
                s.append(f'    <mimic joint={quoteattr(mimic[0])} multiplier="{_f(mimic[1])}" offset="0"/>\n')
        s.append("  </joint>\n")
        self.joints.append("".join(s))

    def urdf(self) -> str:
        return (
            '<?xml version="1.0"?>\n'
            "<!-- generated by pipeline.hands.generator; SI units; palm origin = wrist, "
            "+z fingers, +y palm normal (grasp side), +x lateral -->\n"
            f"<robot name={quoteattr(self.spec.name)}>\n"
            + "".join(self.links)
            + "".join(self.joints)
            + "</robot>\n"
        )


def _mimic_limits(limits: tuple[float, float], mult: float) -> tuple[float, float]:
    a, b = limits[0] * mult, limits[1] * mult
    return (min(a, b), max(a, b))


def _build(spec: HandSpec) -> _Builder:
    b = _Builder(spec)
    px, py, pz = spec.palm_size
    b.link("palm", _box((px, py, pz), (0.0, 0.0, pz / 2.0)), color="palm")

    if spec.kind == "parallel_jaw":
        first = f"{finger_prefix(spec, 0)}_slide"
        for i, f in enumerate(spec.fingers):
            p = finger_prefix(spec, i)
            r, length = f.radius, f.lengths[0]
            b.link(f"{p}_link1", _box((2 * r, spec.jaw_width, length), (0.0, 0.0, length / 2.0)))
            b.joint(f"{p}_slide", "prismatic", "palm", f"{p}_link1", f.base_xyz, f.base_rpy,
                    axis=(1.0, 0.0, 0.0), limits=(0.0, spec.jaw_stroke),
                    mimic=None if i == 0 else (first, 1.0))
            pad = _box((_PAD_THICKNESS, 0.9 * spec.jaw_width, 0.5 * length), (_PAD_THICKNESS / 2.0, 0.0, 0.0))
            b.link(f"{p}_tip", pad, color="tip")
            b.joint(f"{p}_tip_joint", "fixed", f"{p}_link1", f"{p}_tip", (r, 0.0, 0.7 * length))
        return b

    for i, f in enumerate(spec.fingers):
        p = finger_prefix(spec, i)
        parent, xyz, rpy = "palm", f.base_xyz, f.base_rpy
        if f.opposition:
            # palm +z expressed in the finger base frame; sign: positive swings towards +y
            rot = _rot_rpy(f.base_rpy)
            sign = -1.0 if f.base_xyz[0] < 0 else 1.0
            axis = sign * (rot.T @ np.array([0.0, 0.0, 1.0]))
            b.link(f"{p}_oppose_link", None)
            b.joint(f"{p}_oppose", "revolute", parent, f"{p}_oppose_link", xyz, rpy,
                    axis=axis, limits=f.opposition_limits)
            parent, xyz, rpy = f"{p}_oppose_link", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
        if f.abduction:
            mimic, limits = None, f.abduction_limits
            if f.abduction_mimic is not None:
                j, m = f.abduction_mimic
                src = spec.fingers[j]
                mimic = (f"{finger_prefix(spec, j)}_abduct", m)
                limits = _mimic_limits(src.abduction_limits, m)
            b.link(f"{p}_abduct_link", None)
            b.joint(f"{p}_abduct", "revolute", parent, f"{p}_abduct_link", xyz, rpy,
                    axis=f.abduction_axis, limits=limits, mimic=mimic)
            parent, xyz, rpy = f"{p}_abduct_link", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
        for k in range(1, f.n_phalanges + 1):
            child = f"{p}_link{k}"
            mimic, limits = None, f.flex_limits
            if f.distal_coupling is not None and k == f.n_phalanges:
                mimic = (f"{p}_flex{k - 1}", f.distal_coupling)
                limits = _mimic_limits(f.flex_limits, f.distal_coupling)
            b.link(child, _capsule(f.radius, f.lengths[k - 1]))
            b.joint(f"{p}_flex{k}", "revolute", parent, child, xyz, rpy,
                    axis=(-1.0, 0.0, 0.0), limits=limits, mimic=mimic)
            parent, xyz, rpy = child, (0.0, 0.0, f.lengths[k - 1]), (0.0, 0.0, 0.0)
        b.link(f"{p}_tip", _sphere(f.radius), color="tip")
        b.joint(f"{p}_tip_joint", "fixed", parent, f"{p}_tip", xyz, rpy)
    return b


# --------------------------------------------------------------------------- #
# writing
# --------------------------------------------------------------------------- #


def _is_nonempty_dir(path: Path) -> bool:
    return path.is_dir() and any(path.iterdir())


def write_hand(spec: HandSpec, out_dir: Path, overwrite: bool = False) -> Path:
    """Write ``out_dir/<name>.urdf`` and ``out_dir/meshes/*.stl``; return the URDF path.

    Mesh paths in the URDF are relative to ``out_dir`` (``meshes/<link>.stl``).  The
    folder is built in a temporary directory next to ``out_dir`` and renamed into
    place.  An existing non-empty ``out_dir`` raises ``ValueError`` unless
    ``overwrite=True`` (then it is replaced as a whole).
    """
    validate_spec(spec)
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"{out_dir} exists and is not a directory")
    if _is_nonempty_dir(out_dir) and not overwrite:
        raise ValueError(f"{out_dir} exists and is not empty (pass overwrite=True to replace it)")

    builder = _build(spec)  # all geometry/XML errors happen before touching the disk
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.tmp-", dir=out_dir.parent))
    try:
        (tmp / "meshes").mkdir()
        for rel, data in builder.meshes.items():
            (tmp / rel).write_bytes(data)
        (tmp / f"{spec.name}.urdf").write_text(builder.urdf(), encoding="utf-8")
        os.chmod(tmp, 0o755)  # mkdtemp creates 0700
        if out_dir.exists():
            if _is_nonempty_dir(out_dir) and not overwrite:
                raise ValueError(f"{out_dir} became non-empty while writing")
            old = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.old-", dir=out_dir.parent))
            old.rmdir()
            os.rename(out_dir, old)
            try:
                os.rename(tmp, out_dir)
            except BaseException:
                os.rename(old, out_dir)
                raise
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir / f"{spec.name}.urdf"
