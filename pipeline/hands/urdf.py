"""URDF text → typed description (one dataclass per element), with the repairs real files need.

The XML is read with lxml so every error can name a line. We do not use yourdfpy's or
pytorch_kinematics' parsers here: both stop with a traceback on the defects that shipped grasp
datasets carry (a ``<visual>`` without ``<geometry>``, a stray second ``</robot>``, a redundant
second root), neither reports line numbers, and neither knows ``<capsule>``. Both libraries are
still used — pytorch_kinematics for kinematics (``pipeline/hands/kinematics.py``) and yourdfpy and
pybullet as independent checks in the tests — fed with the clean URDF this module writes back
(:func:`to_urdf_string`).

Units: metres and radians, as in URDF. Frames: every ``origin`` is the 4×4 transform from the
parent frame to the element frame (URDF ``rpy`` = fixed-axis roll, pitch, yaw, i.e.
``R = Rz(yaw) · Ry(pitch) · Rx(roll)``).

Repairs (each leaves a warning in :attr:`RobotSpec.warnings`; the file on disk is never edited):

- ``<visual>`` / ``<collision>`` without ``<geometry>``: skipped.
- Content after the closing root tag made only of closing tags (e.g. a second ``</robot>``): cut.
- A second root that is an empty anchor link (no geometry) joined by fixed joints only to links
  that already have a parent (a "world" link welded onto the hand base): dropped with its joints.
- An empty link that no joint mentions: dropped.
- ``<transmission>``, ``<gazebo>`` and any other top-level tag: ignored.

Everything else that is wrong — malformed XML, a second real root, a loop, a joint naming an
unknown link or leader, lower > upper, an unknown joint type — raises :class:`URDFError`.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from lxml import etree
from scipy.spatial.transform import Rotation

from pipeline.core.errors import URDFError

JOINT_TYPES = ("revolute", "continuous", "prismatic", "fixed")
_UNSUPPORTED_JOINT_TYPES = ("floating", "planar")


@dataclass(frozen=True)
class Geometry:
    """One URDF geometry. ``kind`` ∈ box, cylinder, sphere, capsule, mesh.

    ``size``: box (x, y, z) m; cylinder / capsule (radius, length) m; sphere (radius,) m.
    ``filename`` / ``scale``: mesh only, the filename as written in the URDF and a 3-vector scale.
    """

    kind: str
    size: tuple[float, ...] = ()
    filename: str | None = None
    scale: tuple[float, float, float] = (1.0, 1.0, 1.0)


@dataclass(frozen=True)
class Shape:
    """A ``<visual>`` or ``<collision>``: geometry placed at ``origin`` (4×4, link frame)."""

    geometry: Geometry
    origin: np.ndarray
    line: int | None = None


@dataclass(frozen=True)
class Inertial:
    """``<inertial>``: mass kg, origin (4×4, link frame), inertia 3×3 kg·m² about that origin."""

    mass: float
    origin: np.ndarray
    inertia: np.ndarray


@dataclass(frozen=True)
class Link:
    name: str
    visuals: tuple[Shape, ...] = ()
    collisions: tuple[Shape, ...] = ()
    inertial: Inertial | None = None
    line: int | None = None

    @property
    def has_geometry(self) -> bool:
        return bool(self.visuals or self.collisions)


@dataclass(frozen=True)
class Mimic:
    """``value = multiplier · leader + offset`` (radians or metres)."""

    joint: str
    multiplier: float = 1.0
    offset: float = 0.0


@dataclass(frozen=True)
class Joint:
    """A URDF joint. ``origin``: parent link frame → joint frame (4×4). ``axis``: unit, joint frame.

    ``lower`` / ``upper``: radians or metres; ±inf for continuous joints.
    """

    name: str
    type: str
    parent: str
    child: str
    origin: np.ndarray
    axis: np.ndarray
    lower: float = 0.0
    upper: float = 0.0
    effort: float = 0.0
    velocity: float = 0.0
    damping: float = 0.0
    friction: float = 0.0
    mimic: Mimic | None = None
    line: int | None = None


@dataclass(frozen=True)
class RobotSpec:
    """A parsed, repaired URDF. ``links`` and ``joints`` keep file order."""

    name: str
    links: tuple[Link, ...]
    joints: tuple[Joint, ...]
    source: Path | None = None
    warnings: tuple[str, ...] = field(default=())

    @property
    def link_map(self) -> dict[str, Link]:
        return {l.name: l for l in self.links}

    @property
    def joint_map(self) -> dict[str, Joint]:
        return {j.name: j for j in self.joints}

    @property
    def root(self) -> str:
        children = {j.child for j in self.joints}
        return next(l.name for l in self.links if l.name not in children)

    def child_joints(self, link: str) -> list[Joint]:
        """Joints whose parent is ``link``, in file order."""
        return [j for j in self.joints if j.parent == link]


# --------------------------------------------------------------------------------------------
# XML helpers


def origin_matrix(xyz: tuple[float, float, float], rpy: tuple[float, float, float]) -> np.ndarray:
    """URDF ``<origin xyz rpy>`` → 4×4 float64 (fixed-axis rpy)."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", rpy).as_matrix()
    T[:3, 3] = xyz
    return T


def _floats(text: str | None, n: int | None, *, what: str, path: Path | None, line: int | None,
            default: tuple[float, ...] | None = None) -> tuple[float, ...]:
    if text is None:
        if default is None:
            raise URDFError(f"{what} is missing", path=path, line=line, fix="add the attribute")
        return default
    try:
        vals = tuple(float(v) for v in text.split())
    except ValueError:
        raise URDFError(f"{what} = {text!r} is not a list of numbers", path=path, line=line,
                        fix="write plain decimal numbers separated by spaces") from None
    if n is not None and len(vals) != n:
        if n == 3 and len(vals) == 1:  # a scalar mesh scale
            return vals * 3
        raise URDFError(f"{what} = {text!r} has {len(vals)} numbers, expected {n}", path=path,
                        line=line, fix=f"give {n} numbers")
    if not all(math.isfinite(v) for v in vals):
        raise URDFError(f"{what} = {text!r} is not finite", path=path, line=line,
                        fix="use finite numbers")
    return vals


def _float_attr(el, name: str, *, what: str, path, default: float | None = None) -> float:
    return _floats(el.get(name), 1, what=f"{what} {name}", path=path, line=el.sourceline,
                   default=None if default is None else (default,))[0]


def _origin(el, path) -> np.ndarray:
    o = el.find("origin")
    if o is None:
        return np.eye(4)
    xyz = _floats(o.get("xyz"), 3, what="origin xyz", path=path, line=o.sourceline,
                  default=(0.0, 0.0, 0.0))
    rpy = _floats(o.get("rpy"), 3, what="origin rpy", path=path, line=o.sourceline,
                  default=(0.0, 0.0, 0.0))
    return origin_matrix(xyz, rpy)


_TRAILING_CLOSERS = re.compile(r"^(\s*</\s*[A-Za-z_][\w.\-]*\s*>)*\s*$")
_XML_DECL = re.compile(r"^\s*<\?xml[^>]*\?>", re.S)


def read_urdf_text(path: Path) -> tuple[str, list[str]]:
    """Read a URDF file as text. Non-UTF-8 bytes (seen in comments) are replaced, with a warning;
    the XML declaration is dropped (some files declare ``version="0.0"``)."""
    warnings: list[str] = []
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise URDFError(f"cannot read the URDF ({e.strerror})", path=path,
                        fix="check the path and permissions") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        text = raw.decode("utf-8", errors="replace")
        warnings.append("non-UTF-8 bytes replaced (harmless in comments)")
    m = _XML_DECL.match(text)
    if m:
        # keep line numbers: replace the declaration by as many newlines as it spanned
        text = "\n" * m.group(0).count("\n") + text[m.end():]
    return text, warnings


def parse_xml(text: str, path: Path | None, *, keep_comments: bool = False
              ) -> etree._Element:
    """URDF text → its lxml root element, with the stray-closing-tag repair (comments dropped
    unless ``keep_comments``: what an editor of the file wants). Raises :class:`URDFError`."""
    return _parse_xml(text, path, keep_comments=keep_comments)[0]


def _parse_xml(text: str, path: Path | None, *, keep_comments: bool = False
               ) -> tuple[etree._Element, list[str]]:
    parser = etree.XMLParser(remove_comments=not keep_comments, remove_pis=True,
                             resolve_entities=False, no_network=True, huge_tree=False)
    try:
        return etree.fromstring(text, parser=parser), []
    except etree.XMLSyntaxError as e:
        msg = str(e.msg) if e.msg else str(e)
        if "Extra content at the end of the document" in msg and e.lineno:
            lines = text.splitlines(keepends=True)
            cut = sum(len(l) for l in lines[: e.lineno - 1]) + max(e.offset - 1, 0)
            # libxml2 reports the offset just after the first extra character in some cases
            while cut > 0 and text[cut - 1] != ">":
                cut -= 1
            head, tail = text[:cut], text[cut:]
            if _TRAILING_CLOSERS.match(tail):
                try:
                    root = etree.fromstring(head, parser=parser)
                except etree.XMLSyntaxError:
                    pass
                else:
                    return root, [f"line {e.lineno}: stray closing tag(s) after the root element "
                                  f"{tail.strip()!r} ignored"]
        raise URDFError(f"malformed XML: {msg}", path=path, line=e.lineno,
                        fix="fix the XML at that line (an XML validator shows the exact spot)") \
            from None


def _geometry(shape_el, path) -> Geometry | None:
    g = shape_el.find("geometry")
    if g is None:
        return None
    kids = [c for c in g if isinstance(c.tag, str)]
    if not kids:
        return None
    c = kids[0]
    line = c.sourceline
    if c.tag == "box":
        return Geometry("box", _floats(c.get("size"), 3, what="box size", path=path, line=line))
    if c.tag in ("cylinder", "capsule"):
        r = _float_attr(c, "radius", what=c.tag, path=path)
        l = _float_attr(c, "length", what=c.tag, path=path)
        return Geometry(c.tag, (r, l))
    if c.tag == "sphere":
        return Geometry("sphere", (_float_attr(c, "radius", what="sphere", path=path),))
    if c.tag == "mesh":
        fn = c.get("filename")
        if not fn:
            raise URDFError("<mesh> without filename", path=path, line=line,
                            fix="add filename=\"path/to/mesh\"")
        scale = _floats(c.get("scale"), 3, what="mesh scale", path=path, line=line,
                        default=(1.0, 1.0, 1.0))
        return Geometry("mesh", (), fn, scale)  # type: ignore[arg-type]
    raise URDFError(f"unknown geometry <{c.tag}>", path=path, line=line,
                    fix="use box, cylinder, sphere, capsule or mesh")


def _shapes(link_el, tag: str, path, skipped: list[tuple[str, str, int]]) -> tuple[Shape, ...]:
    out = []
    for s in link_el.findall(tag):
        geom = _geometry(s, path)
        if geom is None:
            skipped.append((tag, link_el.get("name"), s.sourceline))
            continue
        out.append(Shape(geom, _origin(s, path), s.sourceline))
    return tuple(out)


def _inertial(link_el, path) -> Inertial | None:
    i = link_el.find("inertial")
    if i is None:
        return None
    m = i.find("mass")
    mass = _float_attr(m, "value", what="mass", path=path, default=0.0) if m is not None else 0.0
    I = np.zeros((3, 3))
    ie = i.find("inertia")
    if ie is not None:
        v = {k: _float_attr(ie, k, what="inertia", path=path, default=0.0)
             for k in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")}
        I = np.array([[v["ixx"], v["ixy"], v["ixz"]],
                      [v["ixy"], v["iyy"], v["iyz"]],
                      [v["ixz"], v["iyz"], v["izz"]]])
    return Inertial(mass, _origin(i, path), I)


def _joint(el, path) -> Joint:
    line = el.sourceline
    name = el.get("name")
    if not name:
        raise URDFError("<joint> without a name", path=path, line=line, fix="add name=\"…\"")
    jtype = el.get("type")
    if jtype in _UNSUPPORTED_JOINT_TYPES:
        raise URDFError(f"joint {name!r} has type {jtype!r}, which a hand cannot use", path=path,
                        line=line, fix="use revolute, continuous, prismatic or fixed")
    if jtype not in JOINT_TYPES:
        raise URDFError(f"joint {name!r} has unknown type {jtype!r}", path=path, line=line,
                        fix="use revolute, continuous, prismatic or fixed")
    parent, child = el.find("parent"), el.find("child")
    if parent is None or not parent.get("link") or child is None or not child.get("link"):
        raise URDFError(f"joint {name!r} needs <parent link=…/> and <child link=…/>", path=path,
                        line=line, fix="add both elements")
    axis = np.array([1.0, 0.0, 0.0])
    ax = el.find("axis")
    if ax is not None:
        axis = np.array(_floats(ax.get("xyz"), 3, what="axis xyz", path=path, line=ax.sourceline,
                                default=(1.0, 0.0, 0.0)))
    if jtype != "fixed":
        norm = float(np.linalg.norm(axis))
        if not math.isfinite(norm):
            # the norm of (1e200, 1e200, 0) overflows to inf, and axis / inf would load as a
            # zero (or NaN) axis without a word: scale by the largest component first (only
            # then, so that every other axis normalises to the same bits as before)
            axis = axis / float(np.abs(axis).max())
            norm = float(np.linalg.norm(axis))
        if norm < 1e-9:
            raise URDFError(f"joint {name!r} has a zero axis", path=path, line=line,
                            fix="give a non-zero <axis xyz=…/>")
        axis = axis / norm
    lower, upper, effort, velocity = 0.0, 0.0, 0.0, 0.0
    lim = el.find("limit")
    if lim is not None:
        lower = _float_attr(lim, "lower", what=f"joint {name!r} limit", path=path, default=0.0)
        upper = _float_attr(lim, "upper", what=f"joint {name!r} limit", path=path, default=0.0)
        effort = _float_attr(lim, "effort", what=f"joint {name!r} limit", path=path, default=0.0)
        velocity = _float_attr(lim, "velocity", what=f"joint {name!r} limit", path=path,
                               default=0.0)
    elif jtype in ("revolute", "prismatic"):
        raise URDFError(f"{jtype} joint {name!r} has no <limit>", path=path, line=line,
                        fix="add <limit lower=… upper=… effort=… velocity=…/> (or make it "
                            "continuous)")
    if jtype == "continuous":
        lower, upper = -math.inf, math.inf
    if jtype in ("revolute", "prismatic") and lower > upper:
        raise URDFError(f"joint {name!r} has limit lower={lower} > upper={upper}", path=path,
                        line=lim.sourceline if lim is not None else line,
                        fix="swap the two values")
    damping = friction = 0.0
    dyn = el.find("dynamics")
    if dyn is not None:
        damping = _float_attr(dyn, "damping", what="dynamics", path=path, default=0.0)
        friction = _float_attr(dyn, "friction", what="dynamics", path=path, default=0.0)
    mimic = None
    mi = el.find("mimic")
    if mi is not None and jtype != "fixed":
        if not mi.get("joint"):
            raise URDFError(f"<mimic> of joint {name!r} names no joint", path=path,
                            line=mi.sourceline, fix="add joint=\"leader_joint\"")
        mimic = Mimic(mi.get("joint"),
                      _float_attr(mi, "multiplier", what="mimic", path=path, default=1.0),
                      _float_attr(mi, "offset", what="mimic", path=path, default=0.0))
    return Joint(name, jtype, parent.get("link"), child.get("link"), _origin(el, path), axis,
                 lower, upper, effort, velocity, damping, friction, mimic, line)


# --------------------------------------------------------------------------------------------
# tree checks and repairs


def _check_tree(links: list[Link], joints: list[Joint], path, warnings: list[str]
                ) -> tuple[list[Link], list[Joint]]:
    names = [l.name for l in links]
    link_names = set(names)
    for j in joints:
        for role, ln in (("parent", j.parent), ("child", j.child)):
            if ln not in link_names:
                raise URDFError(f"joint {j.name!r} names unknown {role} link {ln!r}", path=path,
                                line=j.line, fix=f"add <link name=\"{ln}\"> or fix the name")
    jnames = [j.name for j in joints]
    dup = sorted({n for n in jnames if jnames.count(n) > 1})
    if dup:
        j = next(j for j in joints if j.name == dup[0])
        raise URDFError(f"joint name {dup[0]!r} is used twice", path=path, line=j.line,
                        fix="give every joint a unique name")

    def parents_of(ln: str) -> list[Joint]:
        return [j for j in joints if j.child == ln]

    # a redundant anchor root: empty link, only fixed joints, each into an already-parented link
    roots = [l for l in links if not parents_of(l.name)]
    if len(roots) > 1:
        for r in list(roots):
            out = [j for j in joints if j.parent == r.name]
            if (not r.has_geometry and out and all(j.type == "fixed" for j in out)
                    and all(len(parents_of(j.child)) > 1 for j in out)):
                joints = [j for j in joints if j not in out]
                links = [l for l in links if l.name != r.name]
                roots.remove(r)
                warnings.append(f"line {r.line}: second root {r.name!r} is an empty link welded "
                                f"onto {', '.join(repr(j.child) for j in out)}, which already "
                                "has a parent; dropped it and joint(s) "
                                f"{', '.join(repr(j.name) for j in out)}")
    if len(roots) > 1:
        mentioned = {j.parent for j in joints} | {j.child for j in joints}
        for r in list(roots):
            if not r.has_geometry and r.name not in mentioned:
                links = [l for l in links if l.name != r.name]
                roots.remove(r)
                warnings.append(f"line {r.line}: empty link {r.name!r} is attached to nothing; "
                                "dropped")
    for l in links:
        ps = parents_of(l.name)
        if len(ps) > 1:
            raise URDFError(f"link {l.name!r} has {len(ps)} parents (joints "
                            f"{', '.join(repr(j.name) for j in ps)})", path=path,
                            line=ps[1].line, fix="a URDF is a tree: keep one joint into it")
    if len(roots) > 1:
        raise URDFError(f"the URDF has {len(roots)} root links: "
                        f"{', '.join(repr(r.name) for r in roots)}", path=path,
                        line=roots[1].line,
                        fix="join them with a joint so that one link is the root, or name the "
                            "hand root in hand.yaml (root: LINK)")
    if not roots:
        raise URDFError("every link has a parent: the joints form a loop", path=path,
                        fix="remove one joint of the loop")
    # reachability: anything not reached from the root sits on a loop
    children: dict[str, list[str]] = {}
    for j in joints:
        children.setdefault(j.parent, []).append(j.child)
    seen, stack = set(), [roots[0].name]
    while stack:
        n = stack.pop()
        if n in seen:
            continue
        seen.add(n)
        stack.extend(children.get(n, []))
    unreached = [l for l in links if l.name not in seen]
    if unreached:
        loop = [unreached[0].name]
        parent_of = {j.child: j.parent for j in joints}
        while parent_of[loop[-1]] not in loop:
            loop.append(parent_of[loop[-1]])
        loop.append(parent_of[loop[-1]])
        bad = next(j for j in joints if j.child == unreached[0].name)
        raise URDFError(f"the joints form a loop: {' → '.join(reversed(loop))}", path=path,
                        line=bad.line, fix="remove one joint of the loop")
    return links, joints


def _check_mimic(joints: list[Joint], path) -> None:
    by_name = {j.name: j for j in joints}
    for j in joints:  # every leader exists and moves, before any chain is followed
        if j.mimic is None:
            continue
        leader = by_name.get(j.mimic.joint)
        if leader is None:
            raise URDFError(f"joint {j.name!r} mimics unknown joint {j.mimic.joint!r}", path=path,
                            line=j.line, fix="name an existing joint in <mimic joint=…/>")
        if leader.type == "fixed":
            raise URDFError(f"joint {j.name!r} mimics fixed joint {leader.name!r}", path=path,
                            line=j.line, fix="name a moving joint in <mimic joint=…/>")
    for j in joints:
        if j.mimic is None:
            continue
        leader = by_name[j.mimic.joint]
        seen = {j.name}
        while leader.mimic is not None:
            if leader.name in seen:
                raise URDFError(f"mimic joints form a cycle through {j.name!r}", path=path,
                                line=j.line, fix="make one of them an independent joint")
            seen.add(leader.name)
            leader = by_name[leader.mimic.joint]


def parse_urdf_text(text: str, path: Path | None = None, warnings: list[str] | None = None
                    ) -> RobotSpec:
    """Parse URDF ``text`` (``path`` is only used in messages). Raises :class:`URDFError`."""
    warnings = list(warnings or [])
    root, w = _parse_xml(text, path)
    warnings += w
    if root.tag != "robot":
        raise URDFError(f"the root element is <{root.tag}>, not <robot>", path=path,
                        line=root.sourceline, fix="a URDF file has one <robot> element")
    links: list[Link] = []
    skipped: list[tuple[str, str, int]] = []
    for el in root.findall("link"):
        name = el.get("name")
        if not name:
            raise URDFError("<link> without a name", path=path, line=el.sourceline,
                            fix="add name=\"…\"")
        if any(l.name == name for l in links):
            raise URDFError(f"link name {name!r} is used twice", path=path, line=el.sourceline,
                            fix="give every link a unique name")
        links.append(Link(name, _shapes(el, "visual", path, skipped),
                          _shapes(el, "collision", path, skipped), _inertial(el, path),
                          el.sourceline))
    if skipped:
        names = ", ".join(dict.fromkeys(repr(n) for _, n, _ in skipped))
        warnings.append(f"line {skipped[0][2]}: {len(skipped)} <visual>/<collision> element(s) "
                        f"without <geometry> skipped (links {names})")
    if not links:
        raise URDFError("the URDF has no <link>", path=path, fix="a hand needs at least one link")
    joints = [_joint(el, path) for el in root.findall("joint")]
    links, joints = _check_tree(links, joints, path, warnings)
    _check_mimic(joints, path)
    return RobotSpec(root.get("name") or "robot", tuple(links), tuple(joints), path,
                     tuple(warnings))


def parse_urdf(path: Path) -> RobotSpec:
    """Read and parse the URDF file at ``path``."""
    text, warnings = read_urdf_text(path)
    return parse_urdf_text(text, path, warnings)


# --------------------------------------------------------------------------------------------
# writing back


def _fmt(v: float) -> str:
    return repr(float(v))


def _origin_el(parent, T: np.ndarray) -> None:
    if np.allclose(T, np.eye(4), atol=0, rtol=0):
        return
    rpy = Rotation.from_matrix(T[:3, :3]).as_euler("xyz")
    etree.SubElement(parent, "origin", xyz=" ".join(_fmt(v) for v in T[:3, 3]),
                     rpy=" ".join(_fmt(v) for v in rpy))


def _geometry_el(parent, g: Geometry, mesh_path: str | None) -> None:
    ge = etree.SubElement(parent, "geometry")
    if g.kind == "box":
        etree.SubElement(ge, "box", size=" ".join(_fmt(v) for v in g.size))
    elif g.kind in ("cylinder", "capsule"):
        etree.SubElement(ge, g.kind, radius=_fmt(g.size[0]), length=_fmt(g.size[1]))
    elif g.kind == "sphere":
        etree.SubElement(ge, "sphere", radius=_fmt(g.size[0]))
    else:
        attrs = {"filename": mesh_path or g.filename or ""}
        if g.scale != (1.0, 1.0, 1.0):
            attrs["scale"] = " ".join(_fmt(v) for v in g.scale)
        etree.SubElement(ge, "mesh", **attrs)


def to_urdf_string(robot: RobotSpec, *, geometry: bool = True, mesh_paths: dict[str, str] | None
                   = None, mimic: bool = True) -> str:
    """Write ``robot`` back as a clean URDF that yourdfpy, pytorch_kinematics and pybullet load.

    Args:
        geometry: include visuals/collisions/inertials (False: kinematics only).
        mesh_paths: URDF filename → path to write instead (e.g. resolved absolute paths).
        mimic: keep ``<mimic>`` tags.
    """
    r = etree.Element("robot", name=robot.name)
    for l in robot.links:
        le = etree.SubElement(r, "link", name=l.name)
        if not geometry:
            continue
        if l.inertial is not None:
            ie = etree.SubElement(le, "inertial")
            _origin_el(ie, l.inertial.origin)
            etree.SubElement(ie, "mass", value=_fmt(l.inertial.mass))
            I = l.inertial.inertia
            etree.SubElement(ie, "inertia", ixx=_fmt(I[0, 0]), ixy=_fmt(I[0, 1]),
                             ixz=_fmt(I[0, 2]), iyy=_fmt(I[1, 1]), iyz=_fmt(I[1, 2]),
                             izz=_fmt(I[2, 2]))
        for tag, shapes in (("visual", l.visuals), ("collision", l.collisions)):
            for s in shapes:
                se = etree.SubElement(le, tag)
                _origin_el(se, s.origin)
                fn = s.geometry.filename
                _geometry_el(se, s.geometry, (mesh_paths or {}).get(fn) if fn else None)
    for j in robot.joints:
        je = etree.SubElement(r, "joint", name=j.name, type=j.type)
        _origin_el(je, j.origin)
        etree.SubElement(je, "parent", link=j.parent)
        etree.SubElement(je, "child", link=j.child)
        if j.type != "fixed":
            etree.SubElement(je, "axis", xyz=" ".join(_fmt(v) for v in j.axis))
        if j.type in ("revolute", "prismatic"):
            etree.SubElement(je, "limit", lower=_fmt(j.lower), upper=_fmt(j.upper),
                             effort=_fmt(j.effort), velocity=_fmt(j.velocity))
        if geometry and (j.damping or j.friction):
            etree.SubElement(je, "dynamics", damping=_fmt(j.damping), friction=_fmt(j.friction))
        if mimic and j.mimic is not None:
            etree.SubElement(je, "mimic", joint=j.mimic.joint, multiplier=_fmt(j.mimic.multiplier),
                             offset=_fmt(j.mimic.offset))
    return etree.tostring(r, pretty_print=True, encoding="unicode")


def subtree(robot: RobotSpec, root: str) -> RobotSpec:
    """The part of ``robot`` below link ``root`` (inclusive)."""
    keep, stack = [], [root]
    while stack:
        n = stack.pop()
        keep.append(n)
        stack.extend(j.child for j in robot.child_joints(n))
    keep_set = set(keep)
    return replace(robot,
                   links=tuple(l for l in robot.links if l.name in keep_set),
                   joints=tuple(j for j in robot.joints
                                if j.parent in keep_set and j.child in keep_set))
