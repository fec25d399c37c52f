"""Schema of the ``hands`` stage outputs: ``hands.zarr`` (one group per hand) and
``hands.parquet`` (one row per hand).

Frames and units: link points, normals and centroids are in each link's own frame (metres);
joint axes in each joint's frame; limits in radians (revolute/continuous) or metres (prismatic);
continuous joints are stored with their finite sampling range ``[-π, π]`` and type
``continuous``. Joint vectors (``q_open``, ``q_closed``) are full length J in ``joint_names``
order, mimic joints included and consistent with their leaders.
"""

from __future__ import annotations

import pyarrow as pa

from schemas.core import ArraySpec, AttrSpec, GroupSpec

HANDS_STORE = GroupSpec(
    kind="somo.hands",
    version=1,
    attrs=(
        AttrSpec("hands", list, "H", "hand names, one group each"),
    ),
)

HAND_GROUP = GroupSpec(
    kind="somo.hand",
    version=1,
    arrays=(
        ArraySpec("link_points", "float32", ("L", "K", 6),
                  "per token link: K surface points xyz (m) + unit normals, link frame"),
        ArraySpec("link_centroid", "float64", ("L", 3), "area-weighted surface centroid, link frame, m"),
        ArraySpec("link_radius", "float64", ("L",), "max vertex distance from the centroid, m"),
        ArraySpec("link_extent", "float64", ("L", 3), "axis-aligned bounding-box size, link frame, m"),
        ArraySpec("token_parent", "int32", ("L",), "index of the nearest token-link ancestor, -1 = none"),
        ArraySpec("joint_axis", "float64", ("J", 3), "unit joint axis, joint frame"),
        ArraySpec("joint_lower", "float64", ("J",), "lower limit, rad or m"),
        ArraySpec("joint_upper", "float64", ("J",), "upper limit, rad or m"),
        ArraySpec("closing_sign", "int8", ("J",), "+1/-1: the joint's motion that closes the hand; 0 = none"),
        ArraySpec("q_open", "float32", ("J",), "canonical open joint vector"),
        ArraySpec("q_closed", "float32", ("J",), "canonical closed joint vector"),
    ),
    attrs=(
        AttrSpec("name", str, doc="hand name (folder name)"),
        AttrSpec("link_names", list, "L", "token links, depth-first"),
        AttrSpec("link_parents", list, "L", "URDF parent link of each token link ('' = root)"),
        AttrSpec("joint_names", list, "J", "all non-fixed joints, canonical order (mimic included)"),
        AttrSpec("joint_types", list, "J", "revolute | continuous | prismatic"),
        AttrSpec("dof_names", list, "D", "independent joints (mimic excluded)"),
        AttrSpec("mimic", dict, doc="joint → [leader, multiplier, offset]"),
        AttrSpec("root_link", str, doc="link whose frame is the root pose"),
        AttrSpec("virtual_root_joints", list, doc="the 6 virtual root joints removed, or []"),
        AttrSpec("urdf", str, doc="URDF path relative to the project root"),
        AttrSpec("kinematic_urdf", str, doc="clean URDF of the hand below the root (no geometry, no mimic)"),
        AttrSpec("content_hash", str, doc="sha256 of the hand folder"),
        AttrSpec("n_points", int, doc="K"),
        AttrSpec("seed", int, doc="point-sampling seed"),
        AttrSpec("warnings", list, doc="what the loader repaired or noticed"),
    ),
)

HANDS_MANIFEST = pa.schema([
    pa.field("hand", pa.string(), nullable=False),
    pa.field("urdf", pa.string(), nullable=False),
    pa.field("content_hash", pa.string(), nullable=False),
    pa.field("n_dof", pa.int32(), nullable=False),
    pa.field("n_joints", pa.int32(), nullable=False),
    pa.field("n_mimic", pa.int32(), nullable=False),
    pa.field("n_token_links", pa.int32(), nullable=False),
    pa.field("root_link", pa.string(), nullable=False),
    pa.field("virtual_root", pa.bool_(), nullable=False),
    pa.field("warnings", pa.list_(pa.string()), nullable=False),
], metadata={"schema": "somo.hands.manifest", "schema_version": "1"})
