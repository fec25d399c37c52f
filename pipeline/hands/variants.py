"""Design variants of any hand, by structure: remove a finger, shorten or lengthen fingers by
one link, scale the links of chosen fingers (SOMO Appendix C's variants, for any URDF).

Pure functions over the parsed URDF (:class:`~pipeline.hands.urdf.RobotSpec`, the whole file,
virtual root joints included); nothing looks a name up in a list. :func:`make_variant` applies
a :class:`VariantEdits` and returns a :class:`Variant`; :mod:`pipeline.hands.variant_folder`
writes it back as a hand folder (the original XML edited, unknown elements kept).

Definitions (frames: the palm frame with every joint at 0; units m, rad):

- **palm**: :func:`pipeline.hands.model.palm_link` — below the root frame, the first link where
  the hand branches into two or more sub-trees that hold moving joints.
- **finger**: a chain from the palm to a leaf link with at least one moving joint on it; its
  *base* is the palm's child on the chain. Fingers are listed depth-first (file order).
- **thumb**: the finger farthest from the others — the one whose *position* (the mean of its
  moving joints' origins) has the largest mean distance to the other fingers' positions. (The
  first joint alone is not enough: the Shadow hand's little finger starts at a metacarpal
  joint deep in the palm, farther from the others than the thumb's base.) When the two largest
  distances are within 0.1 mm no finger stands apart and asking for the thumb is an error.
- **a finger's edited link** ``M``: the child link of its next-to-last moving joint ``j_M``
  (a middle phalanx), with the fixed-joint links below it up to the last moving joint
  ``j_N`` (together "the segment", ``T_seg`` = the product of their joint origins, ``j_N``'s
  included: ``M``'s frame → ``j_N``'s frame). A finger needs two moving joints.
- **shorten**: the segment and ``j_N`` are removed; the link ``j_N`` moved (and everything
  below it) hangs from ``M``'s parent by ``j_M`` (its axis, limits and mimic), with origin
  ``O_M · R_seg`` (the segment's rotation composed, its translation — the removed link's length —
  dropped) and axis ``R_segᵀ · a_M``, so the rest of the finger keeps its orientation and is
  attached where ``M`` was.
- **lengthen**: the segment is repeated: copies ``M_rep`` (same geometry, inertial — the same
  mesh files) hang from the segment's last link by a copy of ``j_M`` (same type, axis, limits,
  mimic leader) at ``M``'s frame translated by ``T_seg``'s translation (a straight
  continuation); ``j_N`` then hangs from the copy with its own origin. The copy of an
  independent joint is a new independent joint (one more DOF).
- **scale F**: every link below a chosen finger's base joint (the base included) gets its
  geometry, visual / collision / inertial origins scaled by F (mass by F³, inertia by F⁵), the
  joints inside that sub-tree their origin translations (and prismatic limits) by F.
- **remove finger LINK**: the sub-tree from LINK down is dropped (LINK must lie below the palm).

Mimic joints stay consistent: a joint that mimics a removed joint follows the removed joint's
own surviving leader (multipliers and offsets composed); when the removed joint's chain has no
surviving leader, its first follower becomes independent and the others follow it
(``q_i = (k_i / k_1) · q_1 + b_i − k_i b_1 / k_1``).

Edits apply in a fixed order: removals, then shorten or lengthen, then scale.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from pipeline.core.errors import InputError
from pipeline.hands.model import HandModel, palm_link
from pipeline.hands.urdf import Geometry, Inertial, Joint, Link, Mimic, RobotSpec, Shape

THUMB_TIE_M = 1e-4      # m: two fingers this close in distance-to-the-others leave no thumb
COPY_SUFFIX = "_rep"    # name suffix of a repeated link / joint


@dataclass(frozen=True)
class Finger:
    """A chain from the palm to a leaf: ``joints[i]`` moves ``links[i]`` (``links[0]``: the
    finger's base, ``links[-1]``: its leaf); ``moving``: the non-fixed joints, base to tip."""

    joints: tuple[str, ...]
    links: tuple[str, ...]
    moving: tuple[str, ...]

    @property
    def base(self) -> str:
        return self.links[0]

    @property
    def leaf(self) -> str:
        return self.links[-1]


@dataclass(frozen=True)
class VariantEdits:
    """What to change. ``remove_fingers``: links whose sub-trees are dropped; ``shorten`` /
    ``lengthen``: one link less / more on each chosen finger; ``scale``: factor on the chosen
    fingers' links; ``fingers``: the chosen fingers are those through these links (empty:
    every finger); ``keep_thumb``: the thumb is never chosen."""

    remove_fingers: tuple[str, ...] = ()
    shorten: bool = False
    lengthen: bool = False
    keep_thumb: bool = False
    scale: float | None = None
    fingers: tuple[str, ...] = ()

    KEYS = ("remove_finger", "shorten_fingers", "lengthen_fingers", "keep_thumb", "scale_links",
            "fingers")

    @classmethod
    def from_mapping(cls, raw: dict[str, Any]) -> VariantEdits:
        """From the params.yaml / hand.yaml form: the CLI's option names in snake case —
        ``remove_finger`` (a link or a list), ``shorten_fingers`` / ``lengthen_fingers`` /
        ``keep_thumb`` (bool), ``scale_links`` (number), ``fingers`` (list of links).
        ValueError names what is wrong."""
        unknown = sorted(set(raw) - set(cls.KEYS))
        if unknown:
            raise ValueError(f"unknown edit key(s) {unknown}; use {list(cls.KEYS)}")
        rm = raw.get("remove_finger") or []
        rm = [rm] if isinstance(rm, str) else rm
        fingers = raw.get("fingers") or []
        for key, v in (("remove_finger", rm), ("fingers", fingers)):
            if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
                raise ValueError(f"{key} must be a link name or a list of link names")
        flags = {}
        for key in ("shorten_fingers", "lengthen_fingers", "keep_thumb"):
            v = raw.get(key, False)
            if not isinstance(v, bool):
                raise ValueError(f"{key} must be true or false")
            flags[key] = v
        scale = raw.get("scale_links")
        if scale is not None and (isinstance(scale, bool) or not isinstance(scale, (int, float))):
            raise ValueError("scale_links must be a number")
        return cls(tuple(rm), flags["shorten_fingers"], flags["lengthen_fingers"],
                   flags["keep_thumb"], None if scale is None else float(scale), tuple(fingers))

    def to_mapping(self) -> dict[str, Any]:
        """The inverse of :meth:`from_mapping` (only what is set)."""
        out: dict[str, Any] = {}
        if self.remove_fingers:
            out["remove_finger"] = list(self.remove_fingers)
        for key, v in (("shorten_fingers", self.shorten), ("lengthen_fingers", self.lengthen),
                       ("keep_thumb", self.keep_thumb)):
            if v:
                out[key] = True
        if self.scale is not None:
            out["scale_links"] = self.scale
        if self.fingers:
            out["fingers"] = list(self.fingers)
        return out

    def describe(self) -> str:
        """The edits in the command line's words, e.g. ``remove_finger link_4.0`` or
        ``shorten_fingers keep_thumb``."""
        parts = [f"remove_finger {n}" for n in self.remove_fingers]
        parts += [k for k, v in (("shorten_fingers", self.shorten),
                                 ("lengthen_fingers", self.lengthen)) if v]
        if self.scale is not None:
            parts.append(f"scale_links {self.scale:g}")
        if self.keep_thumb:
            parts.append("keep_thumb")
        if self.fingers:
            parts.append("fingers " + ",".join(self.fingers))
        return " ".join(parts)

    @property
    def empty(self) -> bool:
        return not (self.remove_fingers or self.shorten or self.lengthen
                    or self.scale is not None)


@dataclass(frozen=True)
class Variant:
    """An edited hand. ``robot``: the whole edited URDF; ``parent``: the one it came from;
    ``link_copies`` / ``joint_copies``: new element → the element of ``parent`` it repeats;
    ``scales``: link → the factor its geometry and inertial were scaled by; ``log``: one line
    per change (what a user reads, and ``hand.yaml``'s ``edits``)."""

    robot: RobotSpec
    parent: RobotSpec
    palm: str
    thumb: str | None
    link_copies: dict[str, str] = field(default_factory=dict)
    joint_copies: dict[str, str] = field(default_factory=dict)
    scales: dict[str, float] = field(default_factory=dict)
    log: tuple[dict[str, Any], ...] = ()


# --------------------------------------------------------------------------- structure


def rest_frames(robot: RobotSpec, root: str) -> dict[str, np.ndarray]:
    """Every link's frame below ``root`` (included) in ``root``'s frame with all joints at 0
    (4×4, m)."""
    frames = {root: np.eye(4)}
    stack = [root]
    while stack:
        link = stack.pop()
        for j in robot.child_joints(link):
            frames[j.child] = frames[link] @ j.origin
            stack.append(j.child)
    return frames


def descendants(robot: RobotSpec, link: str) -> list[str]:
    """``link`` and every link below it, depth-first (file order)."""
    out = []

    def visit(n: str) -> None:
        out.append(n)
        for j in robot.child_joints(n):
            visit(j.child)

    visit(link)
    return out


def find_fingers(robot: RobotSpec, palm: str) -> list[Finger]:
    """The fingers of ``robot`` below ``palm`` (see the module docstring), depth-first."""
    out: list[Finger] = []

    def walk(link: str, joints: list[Joint]) -> None:
        kids = robot.child_joints(link)
        if not kids:
            moving = tuple(j.name for j in joints if j.type != "fixed")
            if moving:
                out.append(Finger(tuple(j.name for j in joints),
                                  tuple(j.child for j in joints), moving))
            return
        for j in kids:
            walk(j.child, joints + [j])

    for j in robot.child_joints(palm):
        walk(j.child, [j])
    return out


def finger_positions(robot: RobotSpec, palm: str, fingers: list[Finger]) -> np.ndarray:
    """(F, 3) each finger's position: the mean origin of its moving joints, palm frame, q = 0."""
    frames = rest_frames(robot, palm)
    jmap = robot.joint_map
    return np.array([np.mean([frames[jmap[n].child][:3, 3] for n in f.moving], axis=0)
                     for f in fingers]).reshape(-1, 3)


def thumb_index(robot: RobotSpec, palm: str, fingers: list[Finger]) -> int | None:
    """Index of the thumb in ``fingers`` (the finger farthest from the others), or None when no
    finger stands apart (fewer than three fingers, or a tie within :data:`THUMB_TIE_M`)."""
    if len(fingers) < 3:
        return None
    p = finger_positions(robot, palm, fingers)
    d = np.linalg.norm(p[:, None] - p[None], axis=-1).sum(axis=1) / (len(p) - 1)
    order = np.argsort(-d, kind="stable")
    if d[order[0]] - d[order[1]] < THUMB_TIE_M:
        return None
    return int(order[0])


# --------------------------------------------------------------------------- small pieces


def _rot(T: np.ndarray) -> np.ndarray:
    R = np.eye(4)
    R[:3, :3] = T[:3, :3]
    return R


def _translation(t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = t
    return T


def _unique(name: str, taken: set[str]) -> str:
    cand, k = name + COPY_SUFFIX, 2
    while cand in taken:
        cand, k = f"{name}{COPY_SUFFIX}{k}", k + 1
    taken.add(cand)
    return cand


def _segment(robot: RobotSpec, finger: Finger) -> tuple[Joint, list[str], list[Joint], Joint]:
    """(j_M, the segment's links M … X_k, the fixed joints between them, j_N) of ``finger``."""
    jmap = robot.joint_map
    j_m, j_n = jmap[finger.moving[-2]], jmap[finger.moving[-1]]
    a, b = finger.joints.index(j_m.name), finger.joints.index(j_n.name)
    links = list(finger.links[a:b])
    fixed = [jmap[n] for n in finger.joints[a + 1:b]]
    return j_m, links, fixed, j_n


def _side_branches(robot: RobotSpec, path_links: list[str], path_joints: set[str]) -> list[Joint]:
    """Joints out of ``path_links`` that are not on the path."""
    return [j for link in path_links for j in robot.child_joints(link)
            if j.name not in path_joints]


def _has_moving(robot: RobotSpec, link: str) -> bool:
    return any(j.type != "fixed" for n in descendants(robot, link)
               for j in robot.child_joints(n))


def _drop(robot: RobotSpec, links: set[str], joints: set[str]) -> RobotSpec:
    return replace(robot, links=tuple(l for l in robot.links if l.name not in links),
                   joints=tuple(j for j in robot.joints if j.name not in joints))


def repoint_mimics(robot: RobotSpec, removed: dict[str, Joint]) -> RobotSpec:
    """Make every surviving mimic joint whose leader was ``removed`` (name → the removed joint)
    consistent again (module docstring: the removed joint's own surviving leader, else its
    first follower leads)."""
    alive = {j.name for j in robot.joints}
    fixed_up: dict[str, Mimic | None] = {}
    orphans: dict[str, list[tuple[Joint, float, float]]] = {}
    for j in robot.joints:
        if j.mimic is None or j.mimic.joint not in removed:
            continue
        k, b = j.mimic.multiplier, j.mimic.offset
        leader = removed[j.mimic.joint]
        while leader.mimic is not None and leader.mimic.joint not in alive:
            # value = k · v_leader + b and v_leader = m · v_next + o
            k, b = k * leader.mimic.multiplier, k * leader.mimic.offset + b
            leader = removed[leader.mimic.joint]
        if leader.mimic is not None:            # a surviving leader up the chain
            m = leader.mimic
            fixed_up[j.name] = Mimic(m.joint, k * m.multiplier, k * m.offset + b)
        else:                                   # the chain's independent root was removed
            orphans.setdefault(leader.name, []).append((j, k, b))
    for group in orphans.values():
        firsts = [g for g in group if abs(g[1]) > 1e-12]
        if not firsts:        # followers fixed at constant offsets: each becomes independent
            for j, _, _ in group:
                fixed_up[j.name] = None
            continue
        lead, k1, b1 = firsts[0]
        fixed_up[lead.name] = None
        for j, k, b in group:
            if j is not lead:
                fixed_up[j.name] = Mimic(lead.name, k / k1, b - k * b1 / k1)
    return replace(robot, joints=tuple(replace(j, mimic=fixed_up[j.name])
                                       if j.name in fixed_up else j for j in robot.joints))


def _scaled_shape(s: Shape, f: float) -> Shape:
    g = s.geometry
    if g.kind == "mesh":
        geom = replace(g, scale=tuple(v * f for v in g.scale))
    else:
        geom = replace(g, size=tuple(v * f for v in g.size))
    o = s.origin.copy()
    o[:3, 3] *= f
    return replace(s, geometry=geom, origin=o)


def scaled_link(link: Link, f: float) -> Link:
    """``link`` with its geometry and inertial scaled by ``f`` about its frame."""
    inertial = None
    if link.inertial is not None:
        o = link.inertial.origin.copy()
        o[:3, 3] *= f
        inertial = Inertial(link.inertial.mass * f ** 3, o, link.inertial.inertia * f ** 5)
    return replace(link, visuals=tuple(_scaled_shape(s, f) for s in link.visuals),
                   collisions=tuple(_scaled_shape(s, f) for s in link.collisions),
                   inertial=inertial)


# --------------------------------------------------------------------------- the edits


def remove_subtree(robot: RobotSpec, link: str) -> tuple[RobotSpec, dict[str, Joint]]:
    """``robot`` without ``link`` and everything below it (mimics re-pointed); also the removed
    joints by name."""
    gone = set(descendants(robot, link))
    removed = {j.name: j for j in robot.joints if j.child in gone}
    out = _drop(robot, gone, set(removed))
    return repoint_mimics(out, removed), removed


def shorten_finger(robot: RobotSpec, finger: Finger) -> tuple[RobotSpec, list[str]]:
    """``finger`` one link shorter (module docstring); also the removed links."""
    j_m, links, fixed, j_n = _segment(robot, finger)
    T_seg = np.eye(4)
    for j in [*fixed, j_n]:
        T_seg = T_seg @ j.origin
    R = _rot(T_seg)
    new_m = replace(j_m, child=j_n.child, origin=j_m.origin @ R, axis=R[:3, :3].T @ j_m.axis)
    kept = set(descendants(robot, j_n.child))
    gone_links = {n for link in links for n in descendants(robot, link)} - kept
    gone_joints = {j.name for j in robot.joints if j.child in gone_links} - {j_m.name}
    gone_joints.add(j_n.name)
    removed = {j.name: j for j in robot.joints if j.name in gone_joints}
    out = _drop(robot, gone_links, gone_joints)
    out = replace(out, joints=tuple(new_m if j.name == j_m.name else j for j in out.joints))
    return repoint_mimics(out, removed), links


def lengthen_finger(robot: RobotSpec, finger: Finger, taken: set[str]
                    ) -> tuple[RobotSpec, dict[str, str], dict[str, str]]:
    """``finger`` with its segment repeated (module docstring). ``taken``: names in use (the
    copies' names are added). Returns the robot and the link / joint copies (new → source)."""
    j_m, links, fixed, j_n = _segment(robot, finger)
    F = np.eye(4)                      # M's frame → the segment's last link's frame
    for j in fixed:
        F = F @ j.origin
    t_seg = (F @ j_n.origin)[:3, 3]
    lmap = robot.link_map
    link_copies = {_unique(n, taken): n for n in links}
    new_name = {v: k for k, v in link_copies.items()}
    rep_m = replace(j_m, name=_unique(j_m.name, taken), parent=links[-1], child=new_name[links[0]],
                    origin=np.linalg.inv(F) @ _translation(t_seg), line=None)
    joint_copies = {rep_m.name: j_m.name}
    new_joints = [rep_m]
    for j in fixed:
        c = replace(j, name=_unique(j.name, taken), parent=new_name[j.parent],
                    child=new_name[j.child], line=None)
        joint_copies[c.name] = j.name
        new_joints.append(c)
    moved_n = replace(j_n, parent=new_name[links[-1]])
    joints: list[Joint] = []
    for j in robot.joints:
        if j.name == j_n.name:
            joints += new_joints
            joints.append(moved_n)
        else:
            joints.append(j)
    out_links: list[Link] = []
    for l in robot.links:
        out_links.append(l)
        if l.name in new_name:
            out_links.append(replace(lmap[l.name], name=new_name[l.name], line=None))
    return replace(robot, links=tuple(out_links), joints=tuple(joints)), link_copies, joint_copies


def scale_subtree(robot: RobotSpec, base: str, factor: float
                  ) -> tuple[RobotSpec, list[str]]:
    """Every link from ``base`` down scaled by ``factor`` (module docstring); also those links."""
    links = descendants(robot, base)
    inside = set(links)
    out_links = tuple(scaled_link(l, factor) if l.name in inside else l for l in robot.links)
    joints = []
    for j in robot.joints:
        if j.parent in inside:
            o = j.origin.copy()
            o[:3, 3] *= factor
            lo, hi = (j.lower * factor, j.upper * factor) if j.type == "prismatic" else \
                (j.lower, j.upper)
            j = replace(j, origin=o, lower=lo, upper=hi)
        joints.append(j)
    return replace(robot, links=out_links, joints=tuple(joints)), links


# --------------------------------------------------------------------------- one call


def _error(hand: HandModel, what: str, fix: str) -> InputError:
    return InputError(what, path=hand.source.urdf_path, fix=fix)


def _chosen_fingers(hand: HandModel, robot: RobotSpec, palm: str, edits: VariantEdits,
                    ) -> tuple[list[Finger], str | None]:
    fingers = find_fingers(robot, palm)
    ti = thumb_index(robot, palm, fingers)
    thumb = fingers[ti].base if ti is not None else None
    chosen = fingers
    if edits.fingers:
        for link in edits.fingers:
            if not any(link in f.links for f in fingers):
                raise _error(hand, f"no finger passes through link {link!r}",
                             "name a link of a finger (`somo-data hands check` lists the links; "
                             f"the fingers start at {', '.join(f.base for f in fingers)})")
        chosen = [f for f in fingers if any(link in f.links for link in edits.fingers)]
    if edits.keep_thumb:
        if ti is None:
            raise _error(hand, f"no finger stands apart as the thumb ({len(fingers)} fingers, "
                               "none clearly farthest from the others)",
                         "drop --keep-thumb, or choose the fingers with --finger LINK")
        chosen = [f for f in chosen if f.base != thumb]
    if not chosen:
        raise _error(hand, "the edit chooses no finger", "choose fingers with --finger LINK "
                           "(or drop --keep-thumb)")
    return chosen, thumb


def _dedupe_segments(hand: HandModel, robot: RobotSpec, fingers: list[Finger], what: str
                     ) -> list[Finger]:
    out, seen = [], set()
    for f in fingers:
        if len(f.moving) < 2:
            raise _error(hand, f"the finger {f.base} … {f.leaf} has {len(f.moving)} moving "
                               f"joint(s): too short to {what} (the link between its last two "
                               "moving joints is the one changed)",
                         "leave that finger out with --finger LINK (the others), or "
                         "--keep-thumb if it is the thumb")
        j_m, links, fixed, j_n = _segment(robot, f)
        if links[0] in seen:
            continue
        seen.add(links[0])
        path_joints = {j.name for j in fixed} | {j_n.name}
        others = [j for j in _side_branches(robot, links, path_joints)
                  if j.type != "fixed" or _has_moving(robot, j.child)]
        if others:
            raise _error(hand, f"link {links[0]!r} carries another moving branch "
                               f"(joint {others[0].name!r}): cannot {what} one finger through it",
                         "remove that branch first (--remove-finger) or choose other fingers")
        out.append(f)
    return out


def make_variant(hand: HandModel, robot: RobotSpec, edits: VariantEdits) -> Variant:
    """Apply ``edits`` to ``robot`` (the whole parsed URDF of ``hand``). InputError (naming the
    URDF) for a link the hand does not have, a removal of the palm or above it, a finger too
    short to shorten or lengthen, a hand left without a moving joint, contradictory edits."""
    if (edits.keep_thumb or edits.fingers) and not (edits.shorten or edits.lengthen
                                                    or edits.scale is not None):
        raise _error(hand, "--keep-thumb / --finger choose fingers for --shorten-fingers, "
                           "--lengthen-fingers or --scale-links, and none is given",
                     "add one of them")
    if edits.empty:
        raise _error(hand, "no edit given", "pass --remove-finger, --shorten-fingers, "
                                            "--lengthen-fingers or --scale-links")
    if edits.shorten and edits.lengthen:
        raise _error(hand, "--shorten-fingers and --lengthen-fingers together",
                     "make two variants, one of each")
    if edits.scale is not None and not (math.isfinite(edits.scale) and edits.scale > 0):
        raise _error(hand, f"--scale-links {edits.scale} is not a positive factor",
                     "give a factor > 0, e.g. 1.2")
    palm = palm_link(hand)
    below_palm = set(descendants(hand.robot, palm)) - {palm}
    log: list[dict[str, Any]] = []
    parent = robot
    for link in edits.remove_fingers:
        if link not in robot.link_map:
            known = parent.link_map
            what = (f"link {link!r} was already removed by an earlier --remove-finger"
                    if link in known else f"the hand has no link {link!r}")
            raise _error(hand, what, "name a link below the palm "
                                     f"{palm!r} (`somo-data hands check` lists them)")
        if link not in below_palm:
            raise _error(hand, f"link {link!r} is the palm {palm!r} or above it, not part of a "
                               "finger", "name a link below the palm (a finger's base removes "
                                         "the whole finger)")
        robot, removed = remove_subtree(robot, link)
        log.append({"remove_finger": link,
                    "joints": [n for n, j in removed.items() if j.type != "fixed"]})
    link_copies: dict[str, str] = {}
    joint_copies: dict[str, str] = {}
    thumb = None
    if edits.shorten or edits.lengthen or edits.scale is not None:
        chosen, thumb = _chosen_fingers(hand, robot, palm, edits)
        if edits.shorten or edits.lengthen:
            what = "shorten" if edits.shorten else "lengthen"
            segs = _dedupe_segments(hand, robot, chosen, what)
            changed = []
            taken = {l.name for l in robot.links} | {j.name for j in robot.joints}
            for f in segs:
                if edits.shorten:
                    robot, links = shorten_finger(robot, f)
                    changed.append(links[0])
                else:
                    robot, lc, jc = lengthen_finger(robot, f, taken)
                    link_copies.update(lc)
                    joint_copies.update(jc)
                    changed.append(next(iter(lc.values())))
            log.append({f"{what}_fingers": changed, "keep_thumb": edits.keep_thumb,
                        "thumb": thumb})
        if edits.scale is not None:
            bases = list(dict.fromkeys(f.base for f in chosen))
            scales: dict[str, float] = {}
            for b in bases:
                robot, links = scale_subtree(robot, b, edits.scale)
                scales.update({l: edits.scale for l in links})
            log.append({"scale_links": edits.scale, "fingers": bases,
                        "keep_thumb": edits.keep_thumb, "thumb": thumb})
        else:
            scales = {}
    else:
        scales = {}
    if not any(j.type != "fixed" for j in robot.joints
               if j.child in set(descendants(robot, hand.root_link))):
        raise _error(hand, "the edits leave the hand without a moving joint",
                     "keep at least one finger")
    return Variant(robot, parent, palm, thumb, link_copies, joint_copies, scales, tuple(log))
