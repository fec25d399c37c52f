"""Schema of the ``objects`` stage outputs: ``objects.zarr`` (one group per object id
``<dataset>+<name>``) and ``objects.parquet`` (one row per object).

Frame: the object's own mesh frame (mesh file coordinates × scale), metres. Signed distances are
positive outside. Mass from density × volume (the convex hull's volume when the mesh is not
watertight, flagged ``volume_exact = False``).
"""

from __future__ import annotations

import pyarrow as pa

from schemas.core import ArraySpec, AttrSpec, GroupSpec

OBJECTS_STORE = GroupSpec(
    kind="somo.objects",
    version=1,
    attrs=(AttrSpec("objects", list, "O", "object ids, one group each"),),
)

OBJECT_GROUP = GroupSpec(
    kind="somo.object",
    version=1,
    arrays=(
        ArraySpec("surface", "float32", ("N", 6), "surface samples: xyz m + unit outward normal"),
        ArraySpec("mesh_vertices", "float32", ("V", 3), "the mesh used (repaired if repaired), m"),
        ArraySpec("mesh_faces", "int32", ("F", 3), "its triangles"),
        ArraySpec("sdf", "float32", ("R", "R", "R"), "signed distance grid [x, y, z], m, + outside"),
        ArraySpec("hull_vertices", "float32", ("HV", 3), "convex parts, one vertex soup, m"),
        ArraySpec("hull_faces", "int32", ("HF", 3), "convex-part triangles (soup indices)"),
        ArraySpec("hull_offsets", "int64", ("P1", 2), "(vertex, face) start of each part; last = end"),
    ),
    attrs=(
        AttrSpec("object_id", str), AttrSpec("dataset", str), AttrSpec("name", str),
        AttrSpec("mesh", str, doc="mesh path relative to the project root, or package:file"),
        AttrSpec("scale", list, doc="scale applied to the mesh file"),
        AttrSpec("mesh_hash", str, doc="sha256 of mesh bytes + scale"),
        AttrSpec("watertight_input", bool), AttrSpec("repaired", bool), AttrSpec("watertight", bool),
        AttrSpec("extents", list, doc="bounding-box size (3,), m"),
        AttrSpec("bounds", list, doc="[[min xyz], [max xyz]], m"),
        AttrSpec("centroid", list, doc="surface centroid (3,), m"),
        AttrSpec("volume", float, doc="m³"), AttrSpec("volume_exact", bool),
        AttrSpec("density", float, doc="kg/m³"), AttrSpec("mass", float, doc="kg"),
        AttrSpec("sdf_origin", list, doc="position of sdf[0, 0, 0], m"),
        AttrSpec("sdf_spacing", float, doc="grid step, m"),
        AttrSpec("n_points", int), AttrSpec("seed", int),
        AttrSpec("decomposition", dict, doc="method and parameters of the convex decomposition"),
    ),
)

OBJECTS_MANIFEST = pa.schema([
    pa.field("object_id", pa.string(), nullable=False),
    pa.field("dataset", pa.string(), nullable=False),
    pa.field("name", pa.string(), nullable=False),
    pa.field("mesh", pa.string(), nullable=False),
    pa.field("n_faces", pa.int32(), nullable=False),
    pa.field("watertight_input", pa.bool_(), nullable=False),
    pa.field("repaired", pa.bool_(), nullable=False),
    pa.field("watertight", pa.bool_(), nullable=False),
    pa.field("extents", pa.list_(pa.float64(), 3), nullable=False),
    pa.field("volume", pa.float64(), nullable=False),
    pa.field("volume_exact", pa.bool_(), nullable=False),
    pa.field("mass", pa.float64(), nullable=False),
    pa.field("n_hull_parts", pa.int32(), nullable=False),
    pa.field("mesh_hash", pa.string(), nullable=False),
], metadata={"schema": "somo.objects.manifest", "schema_version": "1"})
