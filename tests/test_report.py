"""``somo-data evaluate`` and ``report`` through the real stages on the small SOMO project
(tests/somo_project.py), and the page opened in a real browser (Debian's headless chromium,
tests/browser.py): every table has numbers, every image and every 3D scene loads, the screenshot
is not blank and the 3D view draws meshes; the render grid PNG beside the page. Skips with a
reason where chromium is absent (``.ci/run`` installs it)."""

from __future__ import annotations

import json
import re
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import yaml
from browser import CHROMIUM, SKIP_REASON, Browser
from cli import assert_ok, assert_one_error, in_project
from somo_project import JAW, SPHERE, THREE, build_somo_project, set_params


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
    # the success-time curve: the model, the model refined, synthesis at each step count
    curve = metrics["success_time"]
    assert {(p["generator"], p["steps"]) for p in curve} == {
        ("model", 0), ("model+refine", 5), ("synthesis", 40), ("synthesis", 10)}
    assert all(p["seconds_per_grasp"] > 0 and p["hands"] >= 1 for p in curve)
    refined = pq.read_table(ev / "grasps" / "refine5-s1.25.parquet")
    proposed = pq.read_table(ev / "grasps" / "full-s1.25.parquet")
    assert refined.num_rows == proposed.num_rows
    assert set(refined.column("refine_steps").to_pylist()) == {5}
    assert refined.column("link_pose_pred").to_pylist() == \
        proposed.column("link_pose_pred").to_pylist()          # the same proposals, refined
    by = {p["key"]: p for p in curve}
    assert by["refine5-s1.25"]["seconds_per_grasp"] > by["full-s1.25"]["seconds_per_grasp"]
    # same checkpoint + seed → same metrics file (but for the measured seconds)
    def no_seconds(path: Path) -> dict:
        m = json.loads(path.read_text())
        for p in m["success_time"]:
            p.pop("seconds_per_grasp"), p.pop("cpu_seconds_per_grasp")
        return m
    assert_ok(in_project(evaluated, "evaluate", "--out-dir", "artifacts/evaluate_again"))
    assert no_seconds(evaluated / "artifacts" / "evaluate_again" / "metrics.json") == \
        no_seconds(ev / "metrics.json")
    assert (ev / "success.csv").read_text().startswith("hand,success_rate")
    # evaluation on a training object is the mistake this guards
    line = assert_one_error(in_project(evaluated, "evaluate", "--object", "somo+box_4cm"),
                            "somo+box_4cm")
    assert "--allow-train-objects" in line


ALL_LOADED = ("(function () {{ var s = document.body && document.body.getAttribute('{0}');"
              " if (!s) return null; var p = s.split('/'); return p[0] === p[1] ? s : null; }})()")


@pytest.mark.skipif(CHROMIUM is None, reason=SKIP_REASON)
def test_report_opens_in_a_real_browser(evaluated, tmp_path):
    assert_ok(in_project(evaluated, "card", "--input", "artifacts/filter/grasps.parquet"))
    text = assert_ok(in_project(evaluated, "report"))
    page = evaluated / "artifacts" / "report" / "index.html"
    html_text = page.read_text()
    # the dataset card: its per-hand row, with the filter output's counts
    filt = pq.read_table(evaluated / "artifacts" / "filter" / "grasps.parquet")
    n_stable = filt.column("stable").to_pylist().count(True)
    card_row = re.search(r"<tr><td>" + JAW + r"</td><td>(\d+)</td><td>(\d+)</td>", html_text)
    assert "<h2>Dataset</h2>" in html_text and card_row
    assert (int(card_row.group(1)), int(card_row.group(2))) == (filt.num_rows, n_stable)
    # self-contained: nothing is fetched from elsewhere (data URIs and inline scripts only)
    assert not re.search(r"""(src|href)=["']?(https?:|//)""", html_text)
    assert "<model-viewer" in html_text and "3D scenes" in text
    with Browser(width=1280, height=2000) as b:
        b.open(page.as_uri())
        loaded = b.wait_for(ALL_LOADED.format("data-images-loaded"))
        ok, total = map(int, loaded.split("/"))
        assert total >= 4 and ok == total                  # plots and renders, every one loads
        # every render pair's 3D scene loads in the inlined viewer (WebGL on SwiftShader)
        scenes = b.wait_for(ALL_LOADED.format("data-scenes-loaded"), timeout=180)
        n_pairs = len(re.findall(r'class="render( free-hand)?"', html_text))
        assert scenes == f"{n_pairs}/{n_pairs}" and n_pairs >= 1, scenes
        assert b.evaluate("document.body.getAttribute('data-scene-error')") is None
        dom = b.evaluate("document.documentElement.outerHTML")
        box = b.evaluate("(function () { var m = document.querySelector('model-viewer');"
                         " m.scrollIntoView(); var r = m.getBoundingClientRect();"
                         " return {x: r.x + window.scrollX, y: r.y + window.scrollY,"
                         " width: r.width, height: r.height}; })()")
        time.sleep(1.0)                                    # a frame after the scroll
        scene_png = b.screenshot(tmp_path / "scene.png", clip=box)
        b.evaluate("window.scrollTo(0, 0)")
        shot = b.screenshot(tmp_path / "report.png")
    tables = re.findall(r"<table>(.*?)</table>", dom, flags=re.DOTALL)
    assert len(tables) >= 4
    for t in tables:
        cells = re.findall(r"<td>(.*?)</td>", t, flags=re.DOTALL)
        assert any(re.fullmatch(r"-?\d+(\.\d+)?", c.strip()) for c in cells), t[:300]
    # the page's main table is the main condition's (not another condition of the sweep)
    rows = pq.read_table(evaluated / "artifacts" / "evaluate" / "pairs.parquet").to_pylist()
    jaw = next(r for r in rows if r["key"] == "full-s1.25" and r["hand"] == JAW
               and r["object"] == "all")
    first = re.search(r"<tbody><tr><td>" + JAW + r"</td><td>([^<]*)</td>", tables[0])
    assert first and float(first.group(1)) == pytest.approx(jaw["success_rate"], abs=0.05)
    import matplotlib.image as mpimg

    img = mpimg.imread(shot)[..., :3]
    # not blank: a good share of the page is drawn (text, tables, plots, renders)
    assert (img.mean(axis=2) < 0.9).mean() > 0.03
    assert np.unique((img * 255).astype(np.uint8).reshape(-1, 3), axis=0).shape[0] > 200
    # the 3D view draws meshes: pixels away from its flat background (#f6f8fa), in colour
    sc = (mpimg.imread(scene_png)[..., :3] * 255).astype(int)
    assert sc.shape[:2] == (round(box["height"]), round(box["width"]))
    drawn = np.abs(sc - np.array([0xf6, 0xf8, 0xfa])).sum(axis=2) > 30
    assert drawn.sum() > 20, drawn.sum()
    assert np.unique(sc[drawn], axis=0).shape[0] > 10


def test_report_writes_the_render_grid(evaluated):
    assert_ok(in_project(evaluated, "report"))
    page = (evaluated / "artifacts" / "report" / "index.html").read_text()
    grid = evaluated / "artifacts" / "report" / "renders.png"
    import matplotlib.image as mpimg

    img = mpimg.imread(grid)
    n_pairs = len(re.findall(r'class="render( free-hand)?"', page))
    size = yaml.safe_load((evaluated / "params.yaml").read_text())["report"]["render_size"]
    cols = min(2, n_pairs)
    rows = -(-n_pairs // cols)
    # each render at its own pixel size, pairs 16 px apart, a 32 px title over each
    assert img.shape[:2] == (rows * (size + 32) + (rows - 1) * 16,
                             2 * cols * size + (cols - 1) * 16)
    # the renders are in it: its pixels are the page's stills (same colours, not a blank)
    assert np.unique((img[..., :3] * 255).astype(np.uint8).reshape(-1, 3), axis=0).shape[0] > 50


def test_report_without_an_evaluation_exits_2(evaluated):
    moved = evaluated / "artifacts" / "evaluate_moved"
    (evaluated / "artifacts" / "evaluate").rename(moved)
    try:
        line = assert_one_error(in_project(evaluated, "report"), "pairs.parquet")
        assert "somo-data evaluate" in line
    finally:
        moved.rename(evaluated / "artifacts" / "evaluate")
