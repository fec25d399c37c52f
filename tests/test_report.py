"""``somo-data evaluate`` and ``report`` through the real stages on the small SOMO project
(tests/somo_project.py), and the page opened in a real browser (Debian's headless chromium):
every table has numbers, every image loads, the screenshot is not blank. Skips with a reason
where chromium is absent (``.ci/run`` installs it)."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from cli import assert_ok, assert_one_error, in_project
from somo_project import JAW, SPHERE, THREE, build_somo_project, set_params

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory) -> Path:
    root = build_somo_project(tmp_path_factory.mktemp("report") / "proj")
    set_params(root)
    assert_ok(in_project(root, "train"))
    assert_ok(in_project(root, "train", "--prior-weight", "0", "--out-dir",
                         "artifacts/train_noprior"))
    assert_ok(in_project(root, "evaluate"))
    return root


def test_evaluate_writes_the_paper_tables_deterministically(evaluated):
    ev = evaluated / "artifacts" / "evaluate"
    rows = pq.read_table(ev / "pairs.parquet").to_pylist()
    keys = {r["key"] for r in rows}
    # main condition, the sweep, the partial view, the ablation (annotation-free hand), synthesis
    assert {"full-s1.25", "full-s2", "partial0-s1.25", "noprior-s1.25", "synthesis"} <= keys
    assert {r["hand"] for r in rows if r["key"] == "noprior-s1.25"} == {THREE}
    assert {r["object"] for r in rows} == {SPHERE, "all"}
    for r in rows:
        assert r["n"] == 2 and r["success"] == r["n"] - r["pf"] - r["df"]
        assert r["annotation_free"] == (r["hand"] == THREE)
    metrics = json.loads((ev / "metrics.json").read_text())
    assert set(metrics["main"]) == {JAW, THREE} and metrics["main"][THREE]["annotation_free"]
    assert metrics["main_key"] == "full-s1.25"
    main = {r["hand"]: r for r in rows if r["key"] == "full-s1.25" and r["object"] == "all"}
    assert metrics["main"][JAW]["success_rate"] == main[JAW]["success_rate"]
    # same checkpoint + seed → same metrics file
    first = (ev / "metrics.json").read_bytes()
    assert_ok(in_project(evaluated, "evaluate", "--out-dir", "artifacts/evaluate_again"))
    assert (evaluated / "artifacts" / "evaluate_again" / "metrics.json").read_bytes() == first
    assert (ev / "success.csv").read_text().startswith("hand,success_rate")
    # evaluation on a training object is the mistake this guards
    line = assert_one_error(in_project(evaluated, "evaluate", "--object", "somo+box_4cm"),
                            "somo+box_4cm")
    assert "--allow-train-objects" in line


def _dump_dom(page: Path, tmp: Path) -> str:
    r = subprocess.run([CHROMIUM, *FLAGS, f"--user-data-dir={tmp / 'profile-dom'}",
                        "--virtual-time-budget=5000", "--dump-dom", page.as_uri()],
                       capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr[-2000:]
    return r.stdout


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (apt-get install "
                                             "chromium; .ci/run does)")
def test_report_opens_in_a_real_browser(evaluated, tmp_path):
    assert_ok(in_project(evaluated, "report"))
    page = evaluated / "artifacts" / "report" / "index.html"
    dom = _dump_dom(page, tmp_path)
    loaded = re.search(r'data-images-loaded="(\d+)/(\d+)"', dom)
    assert loaded, "the page's load check did not run"
    ok, total = map(int, loaded.groups())
    assert total >= 4 and ok == total                     # plots and renders, every one loads
    tables = re.findall(r"<table>(.*?)</table>", dom, flags=re.S)
    assert len(tables) >= 4
    for t in tables:
        cells = re.findall(r"<td>(.*?)</td>", t, flags=re.S)
        assert any(re.fullmatch(r"-?\d+(\.\d+)?", c.strip()) for c in cells), t[:300]
    # the page's main table is the main condition's (not another condition of the sweep)
    rows = pq.read_table(evaluated / "artifacts" / "evaluate" / "pairs.parquet").to_pylist()
    jaw = next(r for r in rows if r["key"] == "full-s1.25" and r["hand"] == JAW
               and r["object"] == "all")
    first = re.search(r"<tbody><tr><td>" + JAW + r"</td><td>([^<]*)</td>", tables[0])
    assert first and float(first.group(1)) == pytest.approx(jaw["success_rate"], abs=0.05)
    shot = tmp_path / "report.png"
    r = subprocess.run([CHROMIUM, *FLAGS, f"--user-data-dir={tmp_path / 'profile-shot'}",
                        "--window-size=1280,2000", f"--screenshot={shot}", page.as_uri()],
                       capture_output=True, text=True, timeout=180)
    assert r.returncode == 0 and shot.is_file(), r.stderr[-2000:]
    import matplotlib.image as mpimg

    img = mpimg.imread(shot)[..., :3]
    # not blank: a good share of the page is drawn (text, tables, plots, renders)
    assert (img.mean(axis=2) < 0.9).mean() > 0.03
    assert np.unique((img * 255).astype(np.uint8).reshape(-1, 3), axis=0).shape[0] > 200


def test_report_without_an_evaluation_exits_2(evaluated):
    moved = evaluated / "artifacts" / "evaluate_moved"
    (evaluated / "artifacts" / "evaluate").rename(moved)
    try:
        line = assert_one_error(in_project(evaluated, "report"), "pairs.parquet")
        assert "somo-data evaluate" in line
    finally:
        moved.rename(evaluated / "artifacts" / "evaluate")
