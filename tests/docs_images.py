"""Regenerate the documentation's pictures from a built project (not a test; run by hand):

- ``docs/img/viewer.png``: ``somo-data view``'s page in headless chromium (tests/browser.py)
  against a running viewer on a grasps file (e.g. the evaluation's sampled and filtered grasps),
  on the first grasp that matches the choices;
- ``docs/img/report_grid.png``: the report's render grid (``artifacts/report/renders.png``).

    python tests/docs_images.py PROJECT GRASPS [--hand H] [--object O] [--stable] [--index I]

PROJECT: a project whose pipeline ran (``dvc repro``); GRASPS: a grasps file of it.
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

import pyarrow.parquet as pq
import yaml
from browser import Browser

from pipeline.view.assets import Assets
from pipeline.view.records import grasp_records
from pipeline.view.server import GraspViewer

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "docs" / "img"
# the notice viser shows on SwiftShader (no GPU here) is closed before the picture
CLOSE_NOTICES = ("document.querySelectorAll('.mantine-Notification-closeButton, "
                 "[class*=Notification] button').forEach(function (b) { b.click(); }); true")


def viewer_png(project: Path, grasps: Path, out: Path, *, hand: str | None, obj: str | None,
               stable: bool, index: int) -> None:
    params = yaml.safe_load((project / "params.yaml").read_text())
    assets = Assets(hands_store=project / params["hands"]["store"],
                    objects_store=project / params["objects"]["store"],
                    hands_dir=project / params["hands"]["dir"], project_root=project)
    viewer = GraspViewer(grasp_records(pq.read_table(grasps)), assets, title=grasps.name,
                         port=0, hand=hand, object_id=obj)
    try:
        if stable:
            viewer.stable.value = "stable"
        viewer.slider.value = index
        viewer.object_opacity.value = 0.6          # the penetration points inside it show
        with Browser(width=1280, height=760) as b:
            b.open(viewer.url)
            b.wait_for("document.querySelector('canvas') !== null")
            deadline = time.monotonic() + 120
            while not viewer.server.get_clients() and time.monotonic() < deadline:
                time.sleep(0.25)
            viewer.frame_current()
            time.sleep(4.0)
            b.evaluate(CLOSE_NOTICES)
            time.sleep(1.0)
            b.screenshot(out)
    finally:
        viewer.stop()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("project", type=Path)
    ap.add_argument("grasps", type=Path)
    ap.add_argument("--hand")
    ap.add_argument("--object")
    ap.add_argument("--stable", action="store_true")
    ap.add_argument("--index", type=int, default=0)
    a = ap.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    project = a.project.resolve()
    viewer_png(project, (project / a.grasps) if not a.grasps.is_absolute() else a.grasps,
               OUT / "viewer.png", hand=a.hand, obj=a.object, stable=a.stable, index=a.index)
    shutil.copyfile(project / "artifacts" / "report" / "renders.png", OUT / "report_grid.png")
    for p in (OUT / "viewer.png", OUT / "report_grid.png"):
        print(f"{p.relative_to(REPO)}: {p.stat().st_size / 1e3:.0f} kB")


if __name__ == "__main__":
    main()
