"""The grown dataset: ``grow`` (perturbed, re-optimised copies of every stable grasp), the
filter-grow test, the union ``train`` reads and the dataset card, on the small SOMO project
(tests/somo_project.py: the jaw's filtered grasps of a 4 cm box)."""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from cli import assert_ok, assert_one_error, in_project
from processes import cli_process
from somo_project import JAW, build_somo_project

from pipeline.core.clock import read_cost
from pipeline.grasps.store import read_grasp_union, read_grasps
from pipeline.grasps.table import pose_matrices

FILTERED = "artifacts/filter/grasps.parquet"
GROWN = "artifacts/grow/grasps.parquet"
GROWN_FILTERED = "artifacts/filter_grow/grasps.parquet"
COPIES = 3


@pytest.fixture(scope="module")
def grown(tmp_path_factory) -> Path:
    root = build_somo_project(tmp_path_factory.mktemp("grow") / "proj")
    assert_ok(in_project(root, "grow", "--copies", COPIES, "--workers", 1))
    assert_ok(in_project(root, "filter", "--grasps", GROWN, "--out", GROWN_FILTERED))
    return root


def test_copies_keep_their_seed_hand_and_object_and_validate(grown):
    a = grown / "artifacts"
    seeds, _ = read_grasps(grown / FILTERED)
    seeds = seeds.filter(seeds.column("stable"))
    out, meta = read_grasps(grown / GROWN, a / "hands.zarr")      # validates against the store
    assert out.num_rows == COPIES * seeds.num_rows
    assert set(out.column("source_format").to_pylist()) == {"augment"}
    by_id = {g: (h, o) for g, h, o in zip(*(seeds.column(c).to_pylist()
                                            for c in ("grasp_id", "hand", "object")))}
    ids = out.column("seed_grasp_id").to_pylist()
    assert {i: ids.count(i) for i in set(ids)} == {g: COPIES for g in by_id}
    for g, h, o in zip(ids, out.column("hand").to_pylist(), out.column("object").to_pylist()):
        assert by_id[g] == (h, o)
    # each copy near its seed (a perturbation, then a short re-optimisation), none equal to it
    seed_T = dict(zip(seeds.column("grasp_id").to_pylist(), pose_matrices(seeds)))
    T = pose_matrices(out)
    d = np.array([np.linalg.norm(t[:3, 3] - seed_T[g][:3, 3]) for t, g in zip(T, ids)])
    assert d.max() < 0.05 and len(set(out.column("grasp_id").to_pylist())) == out.num_rows
    assert not set(out.column("grasp_id").to_pylist()) & set(by_id)
    assert "cpu_seconds" not in meta["augment"]          # run cost: a sidecar, not the artifact
    assert read_cost(grown / GROWN)["augment"]["cpu_seconds"] > 0


def test_union_reads_each_grasp_once(grown):
    a = grown / "artifacts"
    union, meta = read_grasp_union([grown / FILTERED, grown / GROWN_FILTERED, grown / FILTERED],
                                   a / "hands.zarr")
    base, grown_t = (pq.read_table(grown / p) for p in (FILTERED, GROWN_FILTERED))
    assert union.num_rows == base.num_rows + grown_t.num_rows
    assert [s["kept"] for s in meta["sources"]] == [base.num_rows, grown_t.num_rows, 0]
    assert len(set(union.column("grasp_id").to_pylist())) == union.num_rows


def test_card_counts_equal_the_filter_outputs(grown):
    assert_ok(in_project(grown, "card", "--input", FILTERED, "--input", GROWN_FILTERED))
    card = json.loads((grown / "artifacts" / "filter" / "card.json").read_text())
    base, g = (pq.read_table(grown / p) for p in (FILTERED, GROWN_FILTERED))
    for t, part in ((base, "synthesised"), (g, "grown")):
        hands = np.asarray(t.column("hand").to_pylist())
        stable = np.asarray(t.column("stable").to_pylist())
        for h in set(hands.tolist()):
            assert card["hands"][h][part]["grasps"] == int((hands == h).sum())
            assert card["hands"][h][part]["stable"] == int((stable & (hands == h)).sum())
    total = base.num_rows + g.num_rows
    n_stable = sum(t.column("stable").to_pylist().count(True) for t in (base, g))
    assert (card["grasps"], card["stable"]) == (total, n_stable)
    jaw = card["hands"][JAW]
    assert sum(o["grasps"] for o in jaw["objects"].values()) == jaw["grasps"]
    assert sum(card["penetration"]["stable"]) == n_stable
    assert sum(card["displacement"]["not_stable"]) == total - n_stable
    assert card["simulator"].startswith("pybullet") and card["protocol_hash"]
    assert card["files"][0]["filter_cpu_seconds"] > 0 and card["stable_per_cpu_minute"] > 0
    # bad input: a file that is no filter output
    line = assert_one_error(in_project(grown, "card", "--input", GROWN), "grasps.parquet")
    assert "stable" in line


def test_a_killed_grow_resumes_to_the_same_file(grown):
    ref = grown / GROWN
    p = cli_process(grown, "grow", "--copies", COPIES, "--workers", 1, "--out",
                    "artifacts/grow/killed.parquet")
    parts = grown / "artifacts" / "grow" / ".killed.parquet.parts"
    t0 = time.time()
    while not (parts.is_dir() and any(parts.glob("*.parquet"))) and time.time() - t0 < 300:
        if p.poll() is not None:
            break
        time.sleep(0.05)
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert not (grown / "artifacts" / "grow" / "killed.parquet").exists() or p.returncode == 0
    assert_ok(in_project(grown, "grow", "--copies", COPIES, "--workers", 1, "--out",
                         "artifacts/grow/killed.parquet"))
    a, b = (pq.read_table(f) for f in (ref, grown / "artifacts" / "grow" / "killed.parquet"))
    assert a.equals(b)


def test_target_per_hand_sizes_the_copies_by_the_seeds(grown):
    import math

    import yaml
    p = yaml.safe_load((grown / "params.yaml").read_text())
    seeds = pq.read_table(grown / FILTERED).column("stable").to_pylist().count(True)
    target, expected, top = 5 * seeds, 0.5, 20
    p["grow"].update(target_per_hand=target, expected_yield=expected, max_copies=top,
                     copies=1)
    (grown / "params.yaml").write_text(yaml.safe_dump(p))
    out = assert_ok(in_project(grown, "grow", "--workers", 1, "--out",
                               "artifacts/grow/targeted.parquet"))
    want = min(max(1, math.ceil((target - seeds) / (seeds * expected))), top)   # 8
    assert f"{JAW} {want} ({seeds} seeds)" in out
    t = pq.read_table(grown / "artifacts" / "grow" / "targeted.parquet")
    assert t.num_rows == want * seeds
    p["grow"].update(max_copies=0)
    (grown / "params.yaml").write_text(yaml.safe_dump(p))
    assert_one_error(in_project(grown, "grow", "--out", "artifacts/grow/bad.parquet"),
                     "params.yaml")
