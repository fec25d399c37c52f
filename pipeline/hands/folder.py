"""A hand folder on disk: which URDF it holds, its optional ``hand.yaml``, its content hash.

A hand is a folder (``data/hands/<name>/``) with one URDF anywhere inside it, or a URDF path.
When a folder holds several URDFs, ``hand.yaml`` may name one (``urdf: file.urdf``); without it
the first in sorted path order is used and the others are listed in a warning (the ``allegro``
folder ships a left and a right hand).

``hand.yaml`` (optional, every key optional)::

    urdf: robots/my_hand.urdf     # which URDF, relative to the hand folder
    root: palm                    # the hand root link (links above it become the root pose)
    exclude_links: [stand]        # links kept for kinematics but not as shape tokens
    parent: {name: allegro, folder: ..., content_hash: ...}   # a design variant's parent hand
    edits: [{remove_finger: link_4.0, ...}]                    # … and what was changed

``parent`` and ``edits`` are written by ``somo-data hands variant``; they are read (``hands
check`` prints them) and play no part in the kinematics.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from pipeline.core.errors import HandFolderError

HAND_YAML = "hand.yaml"
_KEYS = {"urdf", "root", "exclude_links", "parent", "edits"}


@dataclass(frozen=True)
class HandOptions:
    urdf: str | None = None
    root: str | None = None
    exclude_links: tuple[str, ...] = ()
    parent: dict | None = None          # a variant's parent hand (name, folder, content_hash)
    edits: tuple[dict, ...] = ()        # a variant's edits, in the order applied


@dataclass(frozen=True)
class HandSource:
    """Where a hand comes from. ``name`` defaults to the folder name."""

    name: str
    hand_dir: Path
    urdf_path: Path
    options: HandOptions = HandOptions()
    warnings: tuple[str, ...] = field(default=())


def read_options(path: Path) -> HandOptions:
    try:
        raw = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as e:
        line = getattr(getattr(e, "problem_mark", None), "line", None)
        raise HandFolderError(f"hand.yaml is not valid YAML ({getattr(e, 'problem', e)})",
                              path=path, line=None if line is None else line + 1,
                              fix="fix the YAML syntax") from None
    if not isinstance(raw, dict) or set(raw) - _KEYS:
        bad = sorted(set(raw) - _KEYS) if isinstance(raw, dict) else [type(raw).__name__]
        raise HandFolderError(f"hand.yaml has unknown entries {bad}", path=path,
                              fix=f"use only {sorted(_KEYS)}")
    ex = raw.get("exclude_links") or []
    if not isinstance(ex, list) or not all(isinstance(x, str) for x in ex):
        raise HandFolderError("hand.yaml exclude_links must be a list of link names", path=path,
                              fix="write exclude_links: [link_a, link_b]")
    for k in ("urdf", "root"):
        if raw.get(k) is not None and not isinstance(raw[k], str):
            raise HandFolderError(f"hand.yaml {k} must be a string", path=path,
                                  fix=f"write {k}: NAME")
    parent = raw.get("parent")
    if parent is not None and not isinstance(parent, dict):
        raise HandFolderError("hand.yaml parent must be a mapping (name, folder, content_hash)",
                              path=path, fix="write parent: {name: HAND, folder: PATH}")
    edits = raw.get("edits") or []
    if not isinstance(edits, list) or not all(isinstance(e, dict) for e in edits):
        raise HandFolderError("hand.yaml edits must be a list of mappings", path=path,
                              fix="write edits: [{remove_finger: LINK}, ...]")
    return HandOptions(raw.get("urdf"), raw.get("root"), tuple(ex), parent, tuple(edits))


def locate(path: str | Path, name: str | None = None) -> HandSource:
    """Find the hand at ``path`` (a folder or a ``.urdf`` file)."""
    path = Path(path)
    if not path.exists():
        raise HandFolderError("no such file or folder", path=path,
                              fix="give a hand folder or a .urdf file")
    if path.is_file():
        if path.suffix.lower() != ".urdf":
            raise HandFolderError("not a URDF file", path=path, fix="give a .urdf file or a folder")
        hand_dir = path.parent
        opts = read_options(hand_dir / HAND_YAML) if (hand_dir / HAND_YAML).is_file() \
            else HandOptions()
        return HandSource(name or path.stem, hand_dir, path, opts)
    hand_dir = path
    opts = read_options(hand_dir / HAND_YAML) if (hand_dir / HAND_YAML).is_file() \
        else HandOptions()
    warnings: list[str] = []
    if opts.urdf:
        urdf = hand_dir / opts.urdf
        if not urdf.is_file():
            raise HandFolderError(f"hand.yaml names urdf {opts.urdf!r}, which does not exist",
                                  path=hand_dir / HAND_YAML, fix="correct the path")
    else:
        found = sorted(p for p in hand_dir.rglob("*") if p.suffix.lower() == ".urdf"
                       and p.is_file())
        if not found:
            raise HandFolderError("no .urdf file in this folder", path=hand_dir,
                                  fix="put the hand's URDF (and its meshes) in the folder")
        urdf = found[0]
        if len(found) > 1:
            others = ", ".join(str(p.relative_to(hand_dir)) for p in found[1:])
            warnings.append(f"several URDFs; using {urdf.relative_to(hand_dir)} (others: {others})"
                            f"; name one in {HAND_YAML} (urdf: …) to choose")
    return HandSource(name or hand_dir.name, hand_dir, urdf, opts, tuple(warnings))


def content_hash(hand_dir: Path) -> str:
    """sha256 over every file of the folder (relative path + bytes), sorted by path."""
    h = hashlib.sha256()
    for p in sorted(q for q in hand_dir.rglob("*") if q.is_file()):
        rel = p.relative_to(hand_dir).as_posix()
        if "__pycache__" in rel:
            continue
        h.update(rel.encode())
        h.update(b"\0")
        h.update(hashlib.sha256(p.read_bytes()).digest())
    return h.hexdigest()


def discover(hands_dir: Path) -> list[Path]:
    """Hand folders under ``hands_dir``: its sub-folders that contain a URDF, sorted by name."""
    if not hands_dir.is_dir():
        raise HandFolderError("hands folder does not exist", path=hands_dir,
                              fix="create it and drop a hand folder (URDF + meshes) into it")
    return sorted(d for d in hands_dir.iterdir()
                  if d.is_dir() and not d.name.startswith(".")
                  and any(p.suffix.lower() == ".urdf" for p in d.rglob("*")))
