"""A robot hand as somo-data sees it: a root pose, joints in one canonical order, shape tokens.

Built from a hand folder (:func:`load_hand`) with no per-hand code:

- **Root pose.** The "movable" convention of grasp datasets — six virtual joints from the URDF
  root (prismatic x, y, z then revolute/continuous about x, y, z, identity origins, links without
  geometry; named ``virtual_joint_x…yaw`` or ``move_x…rot_y`` or anything else) — is recognised
  by structure. Those joints are removed and become the hand's root pose ``T_root`` (4×4, object
  frame): translation ``(x, y, z)`` and rotation ``Rx(roll)·Ry(pitch)·Rz(yaw)`` (intrinsic XYZ).
  The *root frame* is the frame of the link after the sixth virtual joint (for URDFs without
  virtual joints, the URDF root link, or the link ``hand.yaml`` names).
- **Joints.** Revolute, continuous and prismatic joints; fixed joints carry no value. The
  canonical order is depth-first from the root frame, siblings in file order — the order
  pytorch_kinematics uses, so CMap-style vectors (which come from it) keep their layout.
  ``joint_names`` holds *all* non-fixed joints (mimic joints included); ``dof_names`` the
  independent ones. A mimic joint follows ``multiplier · leader + offset``; chains of mimics are
  resolved to their independent leader.
- **Shape tokens.** Links with geometry (visual, else collision), in depth-first link order, minus
  ``hand.yaml``'s ``exclude_links``. Links without geometry are kinematic only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pipeline.core.errors import URDFError
from pipeline.hands.folder import HandSource, content_hash, locate
from pipeline.hands.urdf import Joint, RobotSpec, parse_urdf, subtree, to_urdf_string

if TYPE_CHECKING:
    from pipeline.hands.kinematics import KinematicSpec

# Range used where a joint has none (continuous joints): one turn, radians.
CONTINUOUS_RANGE = (-math.pi, math.pi)
_AXES = np.eye(3)


@dataclass(frozen=True)
class VirtualRoot:
    """The six virtual root joints found in a URDF (x, y, z, roll, pitch, yaw order)."""

    joint_names: tuple[str, ...]
    root_frame: str


@dataclass(frozen=True)
class HandModel:
    """Everything later stages need about a hand, all in the root frame unless stated.

    Shapes: J = ``len(joint_names)``, D = ``len(dof_names)``, L = ``len(token_links)``.
    """

    name: str
    source: HandSource
    robot: RobotSpec                      # the hand below the root frame (virtual joints removed)
    root_link: str                        # the root frame's link
    virtual_root: VirtualRoot | None
    joint_names: tuple[str, ...]          # (J,) canonical order, mimic included
    joint_types: tuple[str, ...]          # (J,) revolute | continuous | prismatic
    joint_axes: np.ndarray                # (J, 3) unit axes, joint frame
    lower: np.ndarray                     # (J,) rad or m; ±inf for continuous
    upper: np.ndarray                     # (J,)
    mimic: dict[str, tuple[str, float, float]]  # joint -> (independent leader, multiplier, offset)
    token_links: tuple[str, ...]          # (L,) links with geometry, depth-first
    link_parents: tuple[str, ...]         # (L,) URDF parent link of each token link ("" = root)
    token_parent: np.ndarray              # (L,) index of nearest token ancestor, -1 if none
    content_hash: str
    warnings: tuple[str, ...] = field(default=())

    @property
    def dof_names(self) -> tuple[str, ...]:
        return tuple(n for n in self.joint_names if n not in self.mimic)

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    @property
    def n_dof(self) -> int:
        return len(self.joint_names) - len(self.mimic)

    def finite_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """(J,) lower/upper with continuous joints given :data:`CONTINUOUS_RANGE`."""
        lo, hi = self.lower.copy(), self.upper.copy()
        inf = ~np.isfinite(lo) | ~np.isfinite(hi)
        lo[inf], hi[inf] = CONTINUOUS_RANGE
        return lo, hi

    def mimic_matrix(self) -> tuple[np.ndarray, np.ndarray]:
        """``q = A @ q_dof + b``: A (J, D), b (J,), float64."""
        dof = self.dof_names
        A = np.zeros((self.n_joints, len(dof)))
        b = np.zeros(self.n_joints)
        for i, n in enumerate(self.joint_names):
            if n in self.mimic:
                leader, k, off = self.mimic[n]
                A[i, dof.index(leader)] = k
                b[i] = off
            else:
                A[i, dof.index(n)] = 1.0
        return A, b

    def kinematic_spec(self) -> KinematicSpec:
        """What :class:`~pipeline.hands.kinematics.HandKinematics` needs."""
        from pipeline.hands.kinematics import KinematicSpec
        lo, hi = self.finite_limits()
        return KinematicSpec(self.name, self.kinematic_urdf(), self.joint_names,
                             self.token_links, dict(self.mimic), lo, hi)

    def kinematic_urdf(self) -> str:
        """The hand below the root frame as a URDF without geometry and without ``<mimic>``:
        what pytorch_kinematics is built from (it ignores mimic; :mod:`pipeline.hands.kinematics`
        applies it)."""
        return to_urdf_string(self.robot, geometry=False, mimic=False)


def _is_identity(T: np.ndarray) -> bool:
    return bool(np.allclose(T, np.eye(4), atol=1e-9))


def find_virtual_root(robot: RobotSpec) -> VirtualRoot | None:
    """Recognise six virtual root joints by structure (see module docstring); None if absent."""
    link_map = robot.link_map
    link = robot.root
    chain: list[Joint] = []
    while len(chain) < 6:
        if link_map[link].has_geometry:
            return None
        kids = robot.child_joints(link)
        if len(kids) != 1:
            return None
        j = kids[0]
        if j.type != "fixed":
            if not _is_identity(j.origin):
                return None
            chain.append(j)
        elif not _is_identity(j.origin):
            return None
        link = j.child
    kinds = ["prismatic"] * 3 + ["revolute"] * 3
    for k, (j, kind) in enumerate(zip(chain, kinds)):
        jt = "revolute" if j.type == "continuous" else j.type
        if jt != kind or not np.allclose(j.axis, _AXES[k % 3], atol=1e-9):
            return None
    return VirtualRoot(tuple(j.name for j in chain), chain[-1].child)


def _dfs(robot: RobotSpec, root: str) -> tuple[list[str], list[Joint]]:
    """Links and joints depth-first from ``root``, children in joint file order."""
    links, joints = [], []

    def visit(link: str) -> None:
        links.append(link)
        for j in robot.child_joints(link):
            joints.append(j)
            visit(j.child)

    visit(root)
    return links, joints


def _compose_mimic(joints: dict[str, Joint], name: str) -> tuple[str, float, float]:
    """Independent leader, multiplier and offset of mimic joint ``name`` (chains composed)."""
    k, off = 1.0, 0.0
    j = joints[name]
    while j.mimic is not None:
        # current: value = k * v_j + off, and v_j = m * v_leader + o
        k, off = k * j.mimic.multiplier, k * j.mimic.offset + off
        j = joints[j.mimic.joint]
    return j.name, k, off


def build_hand(source: HandSource) -> HandModel:
    """Turn a located hand folder into a :class:`HandModel` (parses the URDF)."""
    robot = parse_urdf(source.urdf_path)
    warnings = list(source.warnings) + list(robot.warnings)
    link_map = robot.link_map
    virtual = None
    if source.options.root:
        root = source.options.root
        if root not in link_map:
            raise URDFError(f"hand.yaml names root link {root!r}, which the URDF does not have",
                            path=source.hand_dir / "hand.yaml", fix="name an existing link")
        above = [l for l in robot.links if l.name not in {x.name for x in
                                                          subtree(robot, root).links}]
        if any(l.has_geometry for l in above):
            warnings.append("links above the root with geometry are dropped: "
                            + ", ".join(l.name for l in above if l.has_geometry))
    else:
        virtual = find_virtual_root(robot)
        root = virtual.root_frame if virtual else robot.root
    hand_robot = subtree(robot, root)
    if virtual is None and not source.options.root:
        named = {j.name for j in robot.joints} & {"virtual_joint_x", "move_x"}
        if named:
            warnings.append(f"joint {sorted(named)[0]!r} looks like a virtual root joint but the "
                            "chain is not 6 identity-origin x/y/z joints; kept as hand joints")
    link_order, joint_order = _dfs(hand_robot, root)
    moving = [j for j in joint_order if j.type != "fixed"]
    if not moving:
        warnings.append("the hand has no moving joint")
    jmap = {j.name: j for j in moving}
    for j in moving:
        if j.mimic is not None and j.mimic.joint not in jmap:
            raise URDFError(f"joint {j.name!r} mimics {j.mimic.joint!r}, which is not a joint of "
                            "the hand below its root", path=source.urdf_path, line=j.line,
                            fix="mimic a joint of the hand")
    mimic = {j.name: _compose_mimic(jmap, j.name) for j in moving if j.mimic is not None}

    excluded = set(source.options.exclude_links)
    unknown = excluded - set(link_map)
    if unknown:
        raise URDFError(f"hand.yaml excludes unknown link(s) {sorted(unknown)}",
                        path=source.hand_dir / "hand.yaml", fix="use names of the URDF's links")
    hmap = hand_robot.link_map
    tokens = [l for l in link_order if hmap[l].has_geometry and l not in excluded]
    if not tokens:
        raise URDFError("no link below the root has geometry", path=source.urdf_path,
                        fix="give the hand's links <visual> or <collision> geometry")
    parent_of = {j.child: j.parent for j in hand_robot.joints}
    token_index = {n: i for i, n in enumerate(tokens)}
    token_parent = []
    for t in tokens:
        p = parent_of.get(t)
        while p is not None and p not in token_index:
            p = parent_of.get(p)
        token_parent.append(-1 if p is None else token_index[p])

    return HandModel(
        name=source.name,
        source=source,
        robot=hand_robot,
        root_link=root,
        virtual_root=virtual,
        joint_names=tuple(j.name for j in moving),
        joint_types=tuple(j.type for j in moving),
        joint_axes=np.array([j.axis for j in moving], dtype=np.float64).reshape(-1, 3),
        lower=np.array([j.lower for j in moving], dtype=np.float64),
        upper=np.array([j.upper for j in moving], dtype=np.float64),
        mimic=mimic,
        token_links=tuple(tokens),
        link_parents=tuple(parent_of.get(t, "") for t in tokens),
        token_parent=np.array(token_parent, dtype=np.int32),
        content_hash=content_hash(source.hand_dir),
        warnings=tuple(warnings),
    )


def palm_link(hand: HandModel) -> str:
    """The hand's palm: walking down from the root frame, the first link where the hand branches
    into two or more sub-trees that hold moving joints (a wrist chain above it is skipped);
    the root link when the hand never branches."""
    robot = hand.robot
    moving_below: dict[str, bool] = {}

    def has_moving(link: str) -> bool:
        if link not in moving_below:
            moving_below[link] = any(j.type != "fixed" or has_moving(j.child)
                                     for j in robot.child_joints(link))
        return moving_below[link]

    link = hand.root_link
    while True:
        branches = [j for j in robot.child_joints(link)
                    if j.type != "fixed" or has_moving(j.child)]
        if len(branches) != 1:
            return link if link in hand.token_links or not branches else hand.root_link
        link = branches[0].child


def load_hand(path: str | Path, name: str | None = None) -> HandModel:
    """Load the hand in folder (or URDF file) ``path``."""
    return build_hand(locate(path, name))
