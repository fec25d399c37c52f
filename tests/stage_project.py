"""Test helper: a throw-away somo-data project whose hands and objects stores are built by the
real stages (``hands build`` / ``objects build`` through the CLI)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from cli import assert_ok, run

REPO = Path(__file__).resolve().parents[1]


def build_project(root: Path, *, params: str, hands: list[str], objects: list[str],
                  n_points: int = 128, object_points: int = 8192) -> Path:
    """Write ``params`` (params.yaml text), copy the repository's default hands ``hands`` and
    objects ``objects`` (``dataset/name``) into ``root/data/``, and build both stores. Extra
    hand folders may already be in ``root/data/hands``."""
    (root / "data" / "hands").mkdir(parents=True, exist_ok=True)
    (root / "params.yaml").write_text(params)
    for h in hands:
        shutil.copytree(REPO / "data" / "hands" / h, root / "data" / "hands" / h)
    for o in objects:
        shutil.copytree(REPO / "data" / "objects" / o, root / "data" / "objects" / o)
    old = Path.cwd()
    os.chdir(root)
    try:
        assert_ok(run("hands", "build", "--n-points", str(n_points)))
        assert_ok(run("objects", "build", "--n-points", str(object_points)))
    finally:
        os.chdir(old)
    return root
