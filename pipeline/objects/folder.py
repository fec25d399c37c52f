"""Object folders: ``data/objects/<dataset>/<name>/`` → object id ``<dataset>+<name>``.

A folder holds a mesh (``.stl``, ``.obj``, ``.ply``, ``.glb``) and optionally a URDF and an
``object.yaml``. With several meshes, the one the URDF names as ``<visual>`` wins, then names
that do not look like collision geometry, then the format order above. The URDF's *origin* is
ignored: URDFs of object sets often move the mesh (see ``conventions.md``), while grasp data
is expressed in the mesh file's frame. ``object.yaml``::

    mesh: pybullet_data:duck.obj    # a mesh shipped in an installed package, referenced, not copied
    scale: 0.05                     # uniform or [sx, sy, sz]; applied to the mesh file's units
    density: 500                    # kg/m³, overrides objects.density

The object frame is the mesh file's own frame, scaled (the CMap convention).
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass
from pathlib import Path

import yaml
from lxml import etree

from pipeline.core.errors import InputError

MESH_SUFFIXES = (".stl", ".obj", ".ply", ".glb")
OBJECT_YAML = "object.yaml"
_KEYS = {"mesh", "scale", "density"}


@dataclass(frozen=True)
class ObjectSource:
    object_id: str
    dataset: str
    name: str
    folder: Path
    mesh_path: Path
    mesh_ref: str                          # as written (relative path or package reference)
    scale: tuple[float, float, float]
    density: float | None


def _package_path(ref: str, where: Path) -> Path:
    pkg, _, rel = ref.partition(":")
    if pkg == "pybullet_data":
        import pybullet_data
        return Path(pybullet_data.getDataPath()) / rel
    raise InputError(f"unknown mesh package {pkg!r}", path=where,
                     fix="use pybullet_data:FILE or a path inside the object folder")


_COLLISION_NAMES = re.compile(r"collision|vhacd|convex|(^|_)col(_|\.|$)", re.I)


def _urdf_visual_meshes(folder: Path) -> list[str]:
    """Mesh filenames named by ``<visual>`` elements of URDFs in the folder (file order)."""
    names: list[str] = []
    for u in sorted(folder.glob("*.urdf")):
        try:
            root = etree.parse(str(u), etree.XMLParser(recover=True)).getroot()
        except (etree.XMLSyntaxError, OSError):
            continue
        if root is None:
            continue
        names += [m.get("filename", "") for m in root.iterfind(".//visual/geometry/mesh")]
    return [Path(n.split("://")[-1]).name for n in names if n]


def _mesh_candidates(folder: Path) -> list[Path]:
    """Mesh files of the folder, best first: the one a URDF names as visual, then files not
    named like collision geometry (``collision``, ``vhacd``, ``convex``), then by format
    preference and name."""
    files = [p for p in folder.iterdir() if p.suffix.lower() in MESH_SUFFIXES and p.is_file()]
    visual = _urdf_visual_meshes(folder)

    def rank(p: Path) -> tuple:
        named = visual.index(p.name) if p.name in visual else len(visual)
        return (named, bool(_COLLISION_NAMES.search(p.name)),
                MESH_SUFFIXES.index(p.suffix.lower()), p.name)

    return sorted(files, key=rank)


def read_object(folder: Path, dataset: str | None = None) -> ObjectSource:
    """Describe the object in ``folder`` (its parent folder is the dataset)."""
    folder = Path(folder)
    dataset = dataset or folder.parent.name
    if "+" in dataset or "+" in folder.name:
        raise InputError("object and dataset folder names may not contain '+'", path=folder,
                         fix="rename the folder")
    opts: dict = {}
    y = folder / OBJECT_YAML
    if y.is_file():
        try:
            opts = yaml.safe_load(y.read_text()) or {}
        except yaml.YAMLError as e:
            raise InputError(f"object.yaml is not valid YAML ({getattr(e, 'problem', e)})",
                             path=y, fix="fix the YAML syntax") from None
        if not isinstance(opts, dict) or set(opts) - _KEYS:
            raise InputError(f"object.yaml has unknown entries "
                             f"{sorted(set(opts) - _KEYS) if isinstance(opts, dict) else opts}",
                             path=y, fix=f"use only {sorted(_KEYS)}")
    ref = opts.get("mesh")
    if ref:
        mesh = _package_path(ref, y) if ":" in ref and not Path(ref).exists() else folder / ref
        if not mesh.is_file():
            raise InputError(f"object.yaml names mesh {ref!r}, which does not exist ({mesh})",
                             path=y, fix="correct the mesh entry")
    else:
        found = _mesh_candidates(folder)
        if not found:
            raise InputError("no mesh in the object folder", path=folder,
                             fix=f"add a {'/'.join(MESH_SUFFIXES)} file or an object.yaml "
                                 "with mesh: …")
        mesh, ref = found[0], found[0].name
    s = opts.get("scale", 1.0)
    scale = (float(s),) * 3 if isinstance(s, (int, float)) else tuple(float(v) for v in s)
    if len(scale) != 3 or not all(v > 0 for v in scale):
        raise InputError(f"object.yaml scale {s!r} must be a positive number or three", path=y,
                         fix="write scale: 0.05 or scale: [sx, sy, sz]")
    dens = opts.get("density")
    if dens is not None and (not isinstance(dens, (int, float)) or dens <= 0):
        raise InputError(f"object.yaml density {dens!r} must be a positive number", path=y,
                         fix="write density: 500 (kg/m³)")
    return ObjectSource(f"{dataset}+{folder.name}", dataset, folder.name, folder, mesh, ref,
                        scale, None if dens is None else float(dens))  # type: ignore[arg-type]


def discover_objects(objects_dir: Path) -> list[ObjectSource]:
    """Every ``<dataset>/<name>/`` folder under ``objects_dir``, sorted by id."""
    if not objects_dir.is_dir():
        raise InputError("objects folder does not exist", path=objects_dir,
                         fix="create it with <dataset>/<name>/ folders holding a mesh each")
    out = []
    for ds in sorted(d for d in objects_dir.iterdir() if d.is_dir() and not d.name.startswith(".")):
        for f in sorted(d for d in ds.iterdir() if d.is_dir() and not d.name.startswith(".")):
            out.append(read_object(f, ds.name))
    return out


def mesh_hash(src: ObjectSource) -> str:
    """sha256 of the mesh bytes and the scale (the geometry actually used)."""
    h = hashlib.sha256(src.mesh_path.read_bytes())
    h.update(repr(src.scale).encode())
    return h.hexdigest()
