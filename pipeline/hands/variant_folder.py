"""Write a :class:`~pipeline.hands.variants.Variant` as a hand folder that ``hands check`` and
every stage accept.

The output folder is a copy of the parent hand's folder (meshes, textures, licences — every
file but its URDFs and ``hand.yaml``), so the URDF, written at the parent URDF's relative
path, finds its meshes by the same relative references. The URDF is the parent's XML edited
with lxml: removed links / joints and the top-level elements that name them (transmissions,
gazebo blocks) are dropped, repeated ones are deep copies of their source elements (the same
mesh files, limits and dynamics), changed joints get new ``origin`` / ``axis`` / ``limit`` /
``mimic`` children; everything else — unknown elements, comments, attribute text — is kept as
written. ``hand.yaml`` names the URDF, the parent (name, folder, content hash) and the edits;
the loader reads ``parent`` and ``edits`` and ignores them for kinematics.

The folder is built under a temporary name beside ``out`` and renamed into place.
"""

from __future__ import annotations

import copy
import shutil
import warnings
from pathlib import Path

import numpy as np
import yaml
from lxml import etree
from scipy.spatial.transform import Rotation

from pipeline.core.atomic import atomic_path
from pipeline.core.errors import HandFolderError
from pipeline.hands.folder import HAND_YAML, content_hash
from pipeline.hands.model import HandModel
from pipeline.hands.urdf import Joint, parse_xml, read_urdf_text
from pipeline.hands.variants import Variant

GEOMETRY_TAGS = ("visual", "collision")


def _num(v: float) -> str:
    return repr(float(v))


def _set_origin(el: etree._Element, T: np.ndarray) -> None:
    """Replace ``el``'s ``<origin>`` by ``T`` (4×4; URDF fixed-axis rpy)."""
    o = el.find("origin")
    if o is None:
        o = etree.Element("origin")
        el.insert(0, o)
    with warnings.catch_warnings():   # gimbal lock: the angles still give the same matrix
        warnings.simplefilter("ignore", UserWarning)
        rpy = Rotation.from_matrix(T[:3, :3]).as_euler("xyz")
    o.set("xyz", " ".join(_num(v) for v in T[:3, 3]))
    o.set("rpy", " ".join(_num(v) for v in rpy))


def _child(el: etree._Element, tag: str) -> etree._Element:
    c = el.find(tag)
    if c is None:
        c = etree.SubElement(el, tag)
    return c


def _update_joint(el: etree._Element, new: Joint, old: Joint | None) -> None:
    """Make the ``<joint>`` element ``el`` say ``new`` (only what differs from ``old``)."""
    el.set("name", new.name)
    if old is None or new.parent != old.parent:
        _child(el, "parent").set("link", new.parent)
    if old is None or new.child != old.child:
        _child(el, "child").set("link", new.child)
    if old is None or not np.array_equal(new.origin, old.origin):
        _set_origin(el, new.origin)
    if new.type != "fixed" and (old is None or not np.array_equal(new.axis, old.axis)):
        _child(el, "axis").set("xyz", " ".join(_num(v) for v in new.axis))
    if new.type in ("revolute", "prismatic") and \
            (old is None or (new.lower, new.upper) != (old.lower, old.upper)):
        lim = _child(el, "limit")
        lim.set("lower", _num(new.lower))
        lim.set("upper", _num(new.upper))
    if old is None or new.mimic != old.mimic:
        m = el.find("mimic")
        if new.mimic is None:
            if m is not None:
                el.remove(m)
        else:
            m = _child(el, "mimic")
            m.set("joint", new.mimic.joint)
            m.set("multiplier", _num(new.mimic.multiplier))
            m.set("offset", _num(new.mimic.offset))


def _floats(text: str | None, default: list[float]) -> list[float]:
    return [float(v) for v in text.split()] if text else default


def _scale_link(el: etree._Element, f: float) -> None:
    """Scale a ``<link>`` element's geometry, shape / inertial origins, mass and inertia by
    ``f`` (what :func:`pipeline.hands.variants.scaled_link` does to the parsed link)."""
    for tag in GEOMETRY_TAGS:
        for shape in el.findall(tag):
            g = shape.find("geometry")
            if g is None:
                continue
            o = shape.find("origin")
            if o is not None:
                o.set("xyz", " ".join(_num(v * f) for v in _floats(o.get("xyz"), [0, 0, 0])))
            for prim in g:
                if not isinstance(prim.tag, str):
                    continue
                if prim.tag == "mesh":
                    s = _floats(prim.get("scale"), [1.0, 1.0, 1.0])
                    s = s * 3 if len(s) == 1 else s
                    prim.set("scale", " ".join(_num(v * f) for v in s))
                elif prim.tag == "box":
                    prim.set("size", " ".join(_num(v * f) for v in _floats(prim.get("size"),
                                                                          [0, 0, 0])))
                else:
                    for a in ("radius", "length"):
                        if prim.get(a) is not None:
                            prim.set(a, _num(float(prim.get(a)) * f))
    inertial = el.find("inertial")
    if inertial is not None:
        o = inertial.find("origin")
        if o is not None:
            o.set("xyz", " ".join(_num(v * f) for v in _floats(o.get("xyz"), [0, 0, 0])))
        m = inertial.find("mass")
        if m is not None and m.get("value") is not None:
            m.set("value", _num(float(m.get("value")) * f ** 3))
        i = inertial.find("inertia")
        if i is not None:
            for a in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz"):
                if i.get(a) is not None:
                    i.set(a, _num(float(i.get(a)) * f ** 5))


def _names_in(el: etree._Element) -> set[str]:
    """Every attribute value and text inside ``el`` (what a transmission or gazebo block
    names)."""
    out = set()
    for e in el.iter():
        out.update(v.strip() for v in e.attrib.values())
        if isinstance(e.tag, str) and e.text and e.text.strip():
            out.add(e.text.strip())
    return out


def variant_urdf_text(parent_urdf: Path, variant: Variant, name: str) -> str:
    """The parent URDF's XML edited into ``variant`` (robot name ``name``)."""
    text, _ = read_urdf_text(parent_urdf)
    root = parse_xml(text, parent_urdf, keep_comments=True)
    root.set("name", name)
    new_links = {l.name: l for l in variant.robot.links}
    new_joints = {j.name: j for j in variant.robot.joints}
    old_joints = variant.parent.joint_map
    link_els = {el.get("name"): el for el in root.findall("link")}
    joint_els = {el.get("name"): el for el in root.findall("joint")}
    gone = ({n for n in link_els if n not in new_links} |
            {n for n in joint_els if n not in new_joints})
    for el in list(root):
        if not isinstance(el.tag, str):
            continue
        n = el.get("name")
        if el.tag in ("link", "joint"):
            keep = n in (new_links if el.tag == "link" else new_joints)
        else:
            keep = not (_names_in(el) & gone)
        if not keep:
            root.remove(el)
    # repeated links: a copy of the source element (as written) right after it, or after
    # the last copy of it
    last: dict[str, etree._Element] = {}
    copies: dict[str, etree._Element] = {}
    for link in variant.robot.links:
        src = variant.link_copies.get(link.name)
        if src is None:
            continue
        el = copy.deepcopy(link_els[src])
        el.set("name", link.name)
        last.get(src, link_els[src]).addnext(el)
        last[src] = copies[link.name] = el
    for n, el in [*link_els.items(), *copies.items()]:
        if n in new_links and n in variant.scales:
            _scale_link(el, variant.scales[n])
    # joints: changed ones edited in place, repeated ones after the joint before them
    prev: etree._Element | None = None
    for j in variant.robot.joints:
        src = variant.joint_copies.get(j.name)
        if src is None:
            el = joint_els[j.name]
            _update_joint(el, j, old_joints[j.name])
        else:
            el = copy.deepcopy(joint_els[src])
            _update_joint(el, j, None)
            if prev is None:
                root.append(el)
            else:
                prev.addnext(el)
        prev = el
    etree.indent(root, space="  ")
    return etree.tostring(root, pretty_print=True, encoding="unicode") + "\n"


def _options_yaml(hand: HandModel, variant: Variant, urdf_rel: str, parent_dir: str) -> dict:
    opts = hand.source.options
    out: dict = {"urdf": urdf_rel}
    kept = {l.name for l in variant.robot.links}
    if opts.root and opts.root in kept:
        out["root"] = opts.root
    if opts.exclude_links:
        ex = [n for n in opts.exclude_links if n in kept]
        ex += [c for c, s in variant.link_copies.items() if s in opts.exclude_links]
        if ex:
            out["exclude_links"] = ex
    out["parent"] = {"name": hand.name, "folder": parent_dir,
                     "content_hash": content_hash(hand.source.hand_dir)}
    out["edits"] = [dict(e) for e in variant.log]
    return out


def write_variant(hand: HandModel, variant: Variant, out: Path, *, name: str | None = None,
                  overwrite: bool = False, parent_label: str | None = None) -> Path:
    """Write ``variant`` of ``hand`` as the hand folder ``out`` (atomically); returns the URDF
    path in it. ``name``: the robot name (default: the folder name); ``parent_label``: how
    ``hand.yaml`` names the parent folder (default: its path as given)."""
    out = Path(out)
    src = hand.source.hand_dir
    if out.resolve() == src.resolve() or src.resolve() in out.resolve().parents:
        raise HandFolderError("the variant's folder lies inside the hand it is made from",
                              path=out, fix="choose an --out folder outside it")
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise HandFolderError("folder exists and is not empty", path=out,
                              fix="pass --overwrite or choose another --out")
    rel = hand.source.urdf_path.relative_to(src)
    text = variant_urdf_text(hand.source.urdf_path, variant, name or out.name)
    options = _options_yaml(hand, variant, rel.as_posix(), parent_label or str(src))

    def skip(folder: str, names: list[str]) -> set[str]:
        top = Path(folder).resolve() == src.resolve()
        return {n for n in names if n.lower().endswith(".urdf") or n == "__pycache__"
                or (top and n == HAND_YAML)}

    with atomic_path(out) as tmp:
        shutil.copytree(src, tmp, ignore=skip)
        (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp / rel).write_text(text)
        (tmp / HAND_YAML).write_text("# written by `somo-data hands variant`\n"
                                     + yaml.safe_dump(options, sort_keys=False))
    return out / rel

