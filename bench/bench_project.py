"""A throw-away somo-data project for the benchmarks: hands and objects of ``../shared/assets``
linked into ``.cache/bench/<name>/data/``, its stores built once by the real stages
(``somo-data hands build`` / ``objects build``) and reused while the inputs are unchanged."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "assets"


def _cli(project: Path, *args: str) -> None:
    env = {k: v for k, v in os.environ.items() if k != "SOMO_ROOT"}
    subprocess.run([sys.executable, "-c", "from stages.cli import app; app()", *args],
                   cwd=project, env=env, check=True, stdout=subprocess.DEVNULL)


def bench_project(name: str, hands: list[str], objects: list[str],
                  params_patch: dict[str, str] | None = None) -> Path:
    """``hands``: folder names under ../shared/assets/hands; ``objects``: ``dataset/name``
    under ../shared/assets/objects. ``params_patch``: text replacements in params.yaml."""
    if not SHARED.is_dir():
        sys.exit(f"error: {SHARED} is absent — the benchmarks use ../shared/assets")
    proj = ROOT / ".cache" / "bench" / name
    want = {"hands": hands, "objects": objects, "patch": params_patch or {},
            "params": (ROOT / "params.yaml").read_text()}
    stamp = proj / "inputs.json"
    if stamp.is_file() and json.loads(stamp.read_text()) == want and \
            (proj / "artifacts" / "objects.zarr").exists():
        return proj
    shutil.rmtree(proj, ignore_errors=True)
    (proj / "data" / "hands").mkdir(parents=True)
    text = (ROOT / "params.yaml").read_text()
    for a, b in (params_patch or {}).items():
        text = text.replace(a, b)
    (proj / "params.yaml").write_text(text)
    for h in hands:
        os.symlink(SHARED / "hands" / h, proj / "data" / "hands" / h)
    for o in objects:
        d = proj / "data" / "objects" / o
        d.parent.mkdir(parents=True, exist_ok=True)
        os.symlink(SHARED / "objects" / o, d)
    (proj / ".cache").symlink_to(ROOT / ".cache") if not (proj / ".cache").exists() else None
    _cli(proj, "hands", "build")
    _cli(proj, "objects", "build")
    stamp.write_text(json.dumps(want))
    return proj
