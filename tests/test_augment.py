"""The ``augment`` stage through the CLI: synthesis from scratch and from seeds writes valid
grasps files (schema, energy columns, provenance), is deterministic for a seed, and — with the
filter — works end to end for a hand the code has never seen; a run killed with SIGKILL leaves
no worker behind and, rerun, resumes its finished pairs to the same file. Small real inputs:
generated hands, procedural objects, a short optimiser schedule set in the project's
params.yaml."""

from __future__ import annotations

import signal
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import yaml
from cli import assert_ok as _ok
from cli import assert_one_error, run
from processes import children, cli_process, wait_gone
from stage_project import REPO, build_project

from pipeline.grasps.store import validate_grasps
from pipeline.hands.generator import preset, remove_finger, write_hand
from schemas.grasps import ENERGY_COLUMN_NAMES

SHORT = """  synthesis:                   # test: a short schedule
    batch_size: 16
    n_steps: 40
    seed_steps: 20
"""


@pytest.fixture(scope="module")
def project(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("augment") / "proj"
    text = (REPO / "params.yaml").read_text()
    start = text.index("  synthesis:")
    end = text.index("\n", start) + 1
    text = text[:start] + SHORT + text[end:]
    text = text.replace("grasp_time: 1.0 ", "grasp_time: 0.5 ").replace(
        "push_time: 1.0 ", "push_time: 0.25")
    write_hand(remove_finger(preset("four_finger"), 2, name="unseen_hand"),
               root / "data" / "hands" / "unseen_hand")
    return build_project(root, params=text, hands=["gen_three_finger"],
                         objects=["somo/box_8cm", "somo/sphere_8cm"])


@pytest.fixture
def in_project(project, monkeypatch) -> Path:
    monkeypatch.delenv("SOMO_ROOT", raising=False)
    monkeypatch.chdir(project)
    return project


def test_from_scratch_writes_valid_deterministic_grasps(in_project):
    args = ("augment", "--hand", "gen_three_finger", "--object", "somo+box_8cm",
            "--per-object", "6")
    _ok(run(*args, "--out", "a.parquet"))
    _ok(run(*args, "--out", "b.parquet"))
    summary = validate_grasps(in_project / "a.parquet", in_project / "artifacts" / "hands.zarr")
    assert summary["rows"] == 6 and summary["hands"] == {"gen_three_finger": 6}
    a, b = pq.read_table(in_project / "a.parquet"), pq.read_table(in_project / "b.parquet")
    assert a.column("grasp_id").to_pylist() == b.column("grasp_id").to_pylist()
    assert set(a.column("source_format").to_pylist()) == {"synth"}
    energies = [c for c in a.column_names if c in ENERGY_COLUMN_NAMES]
    assert "energy_total" in energies and "energy_pen" in energies
    assert np.isfinite(np.array(a.column("energy_total").to_pylist())).all()
    # another seed, other grasps
    _ok(run(*args, "--out", "c.parquet", "--seed", "7"))
    c = pq.read_table(in_project / "c.parquet")
    assert c.column("grasp_id").to_pylist() != a.column("grasp_id").to_pylist()


def test_unseen_hand_synthesised_and_filtered(in_project):
    _ok(run("augment", "--hand", "unseen_hand", "--per-object", "4", "--out", "u.parquet"))
    t = pq.read_table(in_project / "u.parquet")
    assert t.num_rows == 8                                      # 2 objects x 4
    assert set(t.column("object").to_pylist()) == {"somo+box_8cm", "somo+sphere_8cm"}
    _ok(run("filter", "--grasps", "u.parquet", "--out", "u_f.parquet", "--workers", "2"))
    f = pq.read_table(in_project / "u_f.parquet")
    assert f.num_rows == 8
    assert f.column("sim_status").to_pylist() == ["ok"] * 8
    assert f.column("grasp_id").to_pylist() == t.column("grasp_id").to_pylist()


def test_from_seeds(in_project):
    _ok(run("augment", "--hand", "gen_three_finger", "--object", "somo+sphere_8cm",
            "--per-object", "4", "--out", "s.parquet"))
    # seeds = every row of a plain grasps file (no `stable` column)
    _ok(run("augment", "--from", "s.parquet", "--copies", "3", "--out", "s3.parquet"))
    t = pq.read_table(in_project / "s3.parquet")
    assert t.num_rows == 12
    assert set(t.column("source_format").to_pylist()) == {"augment"}
    validate_grasps(in_project / "s3.parquet", in_project / "artifacts" / "hands.zarr")


def test_sigkill_leaves_no_worker_and_rerun_resumes_to_the_same_file(in_project):
    args = ("augment", "--per-object", "4", "--workers", "2")     # 2 hands x 2 objects
    ref = cli_process(in_project, *args, "--out", "k_ref.parquet")
    out, err = ref.communicate(timeout=600)
    assert ref.returncode == 0, err
    assert "resuming" not in out
    parts = in_project / ".k.parquet.parts"
    p = cli_process(in_project, *args, "--out", "k.parquet")
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and not list(parts.glob("pair-*.parquet")):
        time.sleep(0.02)
    kids = children(p.pid)
    p.send_signal(signal.SIGKILL)
    p.wait()
    n_parts = len(list(parts.glob("pair-*.parquet")))
    assert 1 <= n_parts < 4, n_parts                       # killed mid-run
    assert not (in_project / "k.parquet").exists()          # no half-written output
    assert kids and not wait_gone(kids, 3.0), "workers outlived their killed parent"
    again = cli_process(in_project, *args, "--out", "k.parquet")
    out, err = again.communicate(timeout=600)
    assert again.returncode == 0, err
    assert f"resuming: {n_parts} of 4 pairs" in out
    a, b = pq.read_table(in_project / "k_ref.parquet"), pq.read_table(in_project / "k.parquet")
    assert a.num_rows == b.num_rows == 16
    assert a.column_names == b.column_names
    for c in a.column_names:
        assert a.column(c).to_pylist() == b.column(c).to_pylist(), c
    assert not parts.exists()                               # removed once the file is written


def test_bad_inputs(in_project, tmp_path):
    line = assert_one_error(run("augment", "--hand", "xhand"), "hands.zarr")
    assert "xhand" in line
    line = assert_one_error(run("augment", "--per-object", "0"), "per-object")
    missing = tmp_path / "nope.parquet"
    assert_one_error(run("augment", "--from", str(missing)), missing.name)


def test_training_objects_leave_out_the_evaluation_objects(in_project):
    params = in_project / "params.yaml"
    text = params.read_text()
    cfg = yaml.safe_load(text)
    cfg["train"]["eval_objects"] = ["somo+sphere_8cm"]
    try:
        cfg["augment"]["objects"] = "training"
        params.write_text(yaml.safe_dump(cfg))
        _ok(run("augment", "--hand", "gen_three_finger", "--per-object", "2",
                "--out", "train_only.parquet"))
        t = pq.read_table(in_project / "train_only.parquet")
        assert t.column("object").to_pylist() == ["somo+box_8cm"] * 2
        cfg["augment"]["objects"] = "some"
        params.write_text(yaml.safe_dump(cfg))
        assert_one_error(run("augment", "--per-object", "2", "--out", "x.parquet"),
                         "augment.objects")
        assert not (in_project / "x.parquet").exists()
    finally:
        params.write_text(text)
