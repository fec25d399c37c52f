"""Paths as people read them: relative to the project root when inside it."""

from __future__ import annotations

from pathlib import Path


def relative_to_root(path: Path, root: Path) -> str:
    """``path`` relative to ``root`` (POSIX form) when inside it, else its absolute form."""
    try:
        return Path(path).resolve().relative_to(Path(root).resolve()).as_posix()
    except ValueError:
        return Path(path).resolve().as_posix()
