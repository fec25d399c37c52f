"""``somo-data design`` through the real stages on the small SOMO project (tests/somo_project.py):
variants of a hand the project has never seen (a generated three-finger hand written outside
``data/hands``) → the study's hands store, priors and link tokens → fine-tuning from the
project's model with the variants and the base hand in the prior path only → the held-out
object's grasps through the stability test → ``table.csv``; the project's own artifacts left
as they were, a rerun recomputing nothing it has, the report showing the table, and bad study
parameters exiting 2 with one line."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest
import yaml
from cli import assert_ok, assert_one_error, in_project
from somo_project import CYL, SPHERE, build_somo_project

from pipeline.hands.generator import preset, write_hand
from pipeline.hands.model import load_hand
from pipeline.somo.checkpoint import read_model_info
from pipeline.store.csv_tables import read_csv_table
from schemas.design import DESIGN_TABLE

VARIANTS = {"no_f0": {"remove_finger": "finger0_abduct_link"},
            "short": {"shorten_fingers": True},
            "long": {"lengthen_fingers": True},
            "short_keep_thumb": {"shorten_fingers": True, "keep_thumb": True}}


def tree_digest(path: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(q for q in path.rglob("*") if q.is_file()):
        h.update(p.relative_to(path).as_posix().encode())
        h.update(p.read_bytes())
    return h.hexdigest()


def set_design(root: Path, **design) -> None:
    p = yaml.safe_load((root / "params.yaml").read_text())
    p["design"].update(design)
    p["evaluate"].update(synthesis=False, guidance=[1.25], partial_view=-1, noprior_checkpoint="")
    p["report"]["renders_per_hand"] = 0
    (root / "params.yaml").write_text(yaml.safe_dump(p, sort_keys=False))


@pytest.fixture(scope="module")
def project(tmp_path_factory) -> Path:
    root = build_somo_project(tmp_path_factory.mktemp("design") / "proj")
    write_hand(preset("three_finger"), root / "elsewhere" / "tri")
    set_design(root, base="elsewhere/tri", variants=VARIANTS, steps=6, n=2)
    assert_ok(in_project(root, "train"))
    return root


@pytest.fixture(scope="module")
def studied(project) -> tuple[Path, dict[str, str], str]:
    art = project / "artifacts"
    before = {d: tree_digest(art / d) for d in ("prior", "embed", "train", "hands.zarr")}
    out = assert_ok(in_project(project, "design"))
    return project, before, out


def test_design_writes_the_table(studied):
    root, _, out = studied
    d = root / "artifacts" / "design"
    rows = read_csv_table(d / "table.csv", DESIGN_TABLE).to_pylist()
    assert [r["variant"] for r in rows] == ["tri"] + [f"tri__{k}" for k in VARIANTS]
    assert [r["edit"] for r in rows] == ["base", "remove_finger finger0_abduct_link",
                                         "shorten_fingers", "lengthen_fingers",
                                         "shorten_fingers keep_thumb"]
    # three_finger: two fingers of abduction + 3 flexion joints, an opposing one of 3 flexion
    # joints (the thumb), every link with geometry but the abduction links
    base = load_hand(root / "elsewhere" / "tri")
    assert (rows[0]["dof"], rows[0]["links"]) == (base.n_dof, len(base.token_links))
    for r in rows[1:]:
        h = load_hand(d / "hands" / r["variant"])
        assert (r["dof"], r["joints"], r["links"]) == (h.n_dof, h.n_joints, len(h.token_links))
    by = {r["variant"]: r for r in rows}
    # finger 0's four joints go; finger 1's abduction mimicked finger 0's and is independent now
    assert by["tri__no_f0"]["dof"] == base.n_dof - 3
    assert by["tri__no_f0"]["joints"] == base.n_joints - 4
    assert by["tri__short"]["dof"] == base.n_dof - 3
    assert by["tri__long"]["dof"] == base.n_dof + 3
    assert by["tri__short_keep_thumb"]["dof"] == base.n_dof - 2
    for r in rows:
        assert r["n"] == 2                                   # one held-out object × design.n
        assert r["success"] + r["pf"] + r["df"] == r["n"]
        assert r["success_rate"] == pytest.approx(100 * r["success"] / r["n"])
        assert r["success_vs_base"] == pytest.approx(r["success_rate"] - rows[0]["success_rate"])
    assert "→ artifacts/design/table.csv" in out


def test_variants_are_annotation_free_and_fine_tuned_from_the_model(studied):
    root, _, _ = studied
    info = read_model_info(root / "artifacts" / "design" / "train" / "model.safetensors")
    assert info.meta["init_from"] == "artifacts/train/model.safetensors"
    assert info.meta["eval_objects"] == [SPHERE]
    for h in ["tri"] + [f"tri__{k}" for k in VARIANTS]:
        assert info.hands[h]["annotation_free"] and info.hands[h]["prior"]
        assert info.hands[h]["gt"] == 0
    assert info.hands["gen_parallel_jaw"]["gt"] > 0         # the GT path is kept
    summary = yaml.safe_load((root / "artifacts" / "design" / "design.json").read_text())
    assert set(summary["seconds"]) >= {"variants", "hands", "prior", "embed", "train",
                                       "evaluate", "total"}
    assert summary["steps"] == 6 and summary["objects"] == [SPHERE]


def test_the_projects_artifacts_are_untouched_and_a_rerun_recomputes_nothing(studied):
    root, before, _ = studied
    art = root / "artifacts"
    assert {d: tree_digest(art / d) for d in before} == before
    table = (art / "design" / "table.csv").read_bytes()
    out = assert_ok(in_project(root, "design"))
    assert "prior sampled for 0, link tokens for 0" in out
    assert (art / "design" / "table.csv").read_bytes() == table      # same seed, same table


def test_the_report_shows_the_study(studied):
    root, _, _ = studied
    assert_ok(in_project(root, "evaluate"))
    assert_ok(in_project(root, "report"))
    page = (root / "artifacts" / "report" / "index.html").read_text()
    assert "<h2>Hand-design study</h2>" in page
    for k in VARIANTS:
        assert f"<td>tri__{k}</td>" in page
    assert "somo-data design" in page


def test_bad_study_parameters_exit_2_with_one_line(project):
    base_urdf = load_hand(project / "elsewhere" / "tri").source.urdf_path
    params = project / "params.yaml"
    text = params.read_text()
    try:
        set_design(project, variants={"bad": {"remove_finger": "no_such_link"}})
        line = assert_one_error(in_project(project, "design"), base_urdf, require_fix=True)
        assert "no_such_link" in line
        set_design(project, variants={"bad": {"shorten": True}})
        line = assert_one_error(in_project(project, "design"), "params.yaml", require_fix=True)
        assert "design.variants.bad" in line and "shorten" in line
        set_design(project, variants=VARIANTS, init_from="artifacts/train/none.safetensors")
        assert_one_error(in_project(project, "design"), "none.safetensors", require_fix=True)
        line = assert_one_error(in_project(project, "design", "--variant", "nope"),
                                "params.yaml")
        assert "nope" in line
        # the split changed since the model was trained: its held-out objects are not unseen
        params.write_text(text)
        p = yaml.safe_load(text)
        p["train"]["eval_objects"] = [CYL]
        params.write_text(yaml.safe_dump(p, sort_keys=False))
        line = assert_one_error(in_project(project, "design"), "model.safetensors",
                                require_fix=True)
        assert "held-out objects" in line
    finally:
        params.write_text(text)
