"""Resolve the mesh filenames written in a URDF to files inside the hand folder.

Real hand folders disagree on what a relative path is relative to (``cmap_shadowhand`` writes
``meshes/F1.obj`` from a URDF in ``robots/``), and ``package://`` URIs name ROS packages that are
not installed. The rules, tried in order:

- ``package://NAME/rest``: a folder ``NAME`` inside the hand folder (the hand folder itself if it
  is called ``NAME``, else the first such folder in sorted walk order) + ``rest``; then ``rest``
  under the URDF's folder and its ancestors up to the hand folder.
- ``file:///abs/path`` and absolute paths: as written.
- relative paths: the URDF's folder, then each ancestor up to and including the hand folder.

A miss raises :class:`MeshNotFoundError` naming the mesh and every place tried. This plays the
part of yourdfpy's swappable ``filename_handler``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from pipeline.core.errors import MeshNotFoundError


@dataclass(frozen=True)
class MeshResolver:
    """``hand_dir``: the hand folder; ``urdf_path``: the URDF inside it."""

    hand_dir: Path
    urdf_path: Path

    def _ancestors(self) -> list[Path]:
        out, d = [], self.urdf_path.parent.resolve()
        top = self.hand_dir.resolve()
        while True:
            out.append(d)
            if d == top or d.parent == d or top not in d.parents:
                break
            d = d.parent
        return out

    def candidates(self, filename: str) -> list[Path]:
        """Every path tried for ``filename``, in order."""
        if filename.startswith("file://"):
            return [Path(filename[len("file://"):])]
        if filename.startswith("package://"):
            rest = filename[len("package://"):]
            pkg, _, sub = rest.partition("/")
            out = []
            top = self.hand_dir.resolve()
            if top.name == pkg:
                out.append(top / sub)
            for dirpath, dirnames, _ in sorted(os.walk(top)):
                dirnames.sort()
                if Path(dirpath).name == pkg and Path(dirpath) != top:
                    out.append(Path(dirpath) / sub)
                    break
            out += [a / sub for a in self._ancestors()]
            return out
        p = Path(filename)
        if p.is_absolute():
            return [p]
        return [a / p for a in self._ancestors()]

    def resolve(self, filename: str, *, line: int | None = None) -> Path:
        tried = self.candidates(filename)
        for c in tried:
            if c.is_file():
                return c
        raise MeshNotFoundError(
            f"mesh {filename!r} not found; tried: {', '.join(str(t) for t in tried)}",
            path=self.urdf_path, line=line,
            fix="put the mesh file at one of those places or correct the filename")
