"""The ``hands`` and ``prior`` commands through the CLI (``typer.testing.CliRunner`` on
``stages.cli.app``), in a temporary project folder (a copy of params.yaml, cwd moved there).

Error contract: a bad input exits with code 2 and writes exactly one ``error: …`` line naming
the file to stderr, with no traceback.
"""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import zarr
from cli import assert_ok, assert_one_error, run
from lxml import etree
from shared_assets import SHARED_HANDS, needs_shared

from pipeline.hands.store import open_hands_store

REPO = Path(__file__).resolve().parents[1]
HANDS = SHARED_HANDS

N_POINTS = "64"


# --------------------------------------------------------------------------- helpers


@pytest.fixture
def project(tmp_path, monkeypatch) -> Path:
    root = tmp_path.resolve() / "proj"
    root.mkdir()
    shutil.copy(REPO / "params.yaml", root / "params.yaml")
    monkeypatch.delenv("SOMO_ROOT", raising=False)
    monkeypatch.chdir(root)
    return root


def write_urdf(folder: Path, body: str, name: str = "hand.urdf",
               files: dict[str, bytes] | None = None) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    p = folder / name
    p.write_text('<?xml version="1.0"?>\n<robot name="t">\n' + body + "\n</robot>\n")
    for rel, data in (files or {}).items():
        (folder / rel).parent.mkdir(parents=True, exist_ok=True)
        (folder / rel).write_bytes(data)
    return p


BOX = '<visual><geometry><box size="0.02 0.02 0.02"/></geometry></visual>'


def link(name: str, geom: str = BOX) -> str:
    return f'<link name="{name}">{geom}</link>'


def joint(name: str, parent: str, child: str, lower: float = -1.0, upper: float = 1.0,
          extra: str = "") -> str:
    return (f'<joint name="{name}" type="revolute"><origin xyz="0 0 0.03"/>'
            f'<parent link="{parent}"/><child link="{child}"/><axis xyz="0 0 1"/>'
            f'<limit lower="{lower}" upper="{upper}" effort="1" velocity="1"/>{extra}</joint>')


def generate(preset: str, out: str):
    r = run("hands", "generate", preset, "--out", out)
    assert_ok(r)
    return r


def expected_counts(urdf: Path) -> tuple[int, int]:
    """(n_dof, n_joints) read from the URDF XML directly."""
    root = etree.parse(str(urdf)).getroot()
    moving = [j for j in root.findall("joint") if j.get("type") != "fixed"]
    mimic = [j for j in moving if j.find("mimic") is not None]
    return len(moving) - len(mimic), len(moving)


def tree_digest(path: Path) -> dict[str, str]:
    if path.is_file():
        return {"": hashlib.sha256(path.read_bytes()).hexdigest()}
    return {p.relative_to(path).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(path.rglob("*")) if p.is_file()}


def leftovers(artifacts: Path) -> list[str]:
    """Temporary entries (atomic writes) left in the artifacts folder."""
    if not artifacts.exists():
        return []
    return sorted(p.name for p in artifacts.iterdir()
                  if p.name.startswith(".") or ".tmp" in p.name or ".old" in p.name)


# --------------------------------------------------------------------------- bad inputs


def test_check_malformed_xml(project):
    urdf = write_urdf(project / "bad", link("base") + "\n<link name='l1'>\n" + link("l2"))
    line = assert_one_error(run("hands", "check", str(project / "bad")), urdf)
    assert "malformed XML" in line
    assert f"{urdf}:6:" in line  # detected at </robot>, line 6


def test_check_missing_mesh(project):
    urdf = write_urdf(project / "mm",
                      link("base") + link("l1", '<visual><geometry><mesh filename="meshes/x.stl"/>'
                                                '</geometry></visual>')
                      + joint("j1", "base", "l1"))
    line = assert_one_error(run("hands", "check", str(project / "mm"), "--n-points", "8"), urdf)
    assert "x.stl" in line and str(project / "mm" / "meshes" / "x.stl") in line


def test_check_two_roots(project):
    urdf = write_urdf(project / "tr", "\n".join([
        link("a"), link("a1"), link("b"), link("b1"),
        joint("ja", "a", "a1"), joint("jb", "b", "b1")]))
    line = assert_one_error(run("hands", "check", str(project / "tr")), urdf)
    assert "'a'" in line and "'b'" in line


def test_check_mimic_unknown_leader(project):
    urdf = write_urdf(project / "mi", "\n".join([
        link("base"), link("l1"), link("l2"), joint("j1", "base", "l1"),
        joint("j2", "l1", "l2", extra='<mimic joint="ghost"/>')]))
    line = assert_one_error(run("hands", "check", str(project / "mi")), urdf)
    assert "'ghost'" in line and f"{urdf}:7:" in line


def test_check_limit_lower_above_upper(project):
    urdf = write_urdf(project / "lim", "\n".join([
        link("base"), link("l1"), joint("j1", "base", "l1", lower=0.5, upper=-0.5)]))
    line = assert_one_error(run("hands", "check", str(project / "lim")), urdf)
    assert "'j1'" in line and f"{urdf}:5:" in line


def test_check_empty_folder(project):
    (project / "empty").mkdir()
    assert_one_error(run("hands", "check", str(project / "empty")), project / "empty")


def test_check_path_does_not_exist(project):
    missing = project / "no" / "such_hand"
    assert_one_error(run("hands", "check", str(missing)), missing)


def test_check_relative_path_is_taken_from_the_project_root(project):
    urdf = write_urdf(project / "data" / "hands" / "lim", "\n".join([
        link("base"), link("l1"), joint("j1", "base", "l1", lower=0.5, upper=-0.5)]))
    assert_one_error(run("hands", "check", "data/hands/lim"), urdf)


def test_build_empty_hands_folder(project):
    (project / "data" / "hands").mkdir(parents=True)
    assert_one_error(run("hands", "build", "--n-points", N_POINTS), project / "data" / "hands")
    assert not (project / "artifacts" / "hands.zarr").exists()


# --------------------------------------------------------------------------- good hand


@needs_shared
def test_check_good_hand_reports_dof_and_token_links(project):
    r = run("hands", "check", str(HANDS / "cmap_barrett"), "--n-points", "16")
    assert_ok(r)
    out = r.stdout
    assert "DOF 4 independent / 8 stored joints, 4 mimic" in out
    assert "token links (10), 16 points each" in out
    for name in ["bh_base_link"] + [f"bh_finger_{f}{p}_link" for f in (1, 2, 3)
                                    for p in (1, 2, 3)]:
        assert name in out
    assert "6 virtual root joints removed" in out
    assert "mimic = 0.344262·bh_j32_joint" in out


# --------------------------------------------------------------------------- build + prior


def test_build_then_prior_incremental(project):
    generate("parallel_jaw", "data/hands/pj")
    generate("three_finger", "data/hands/tf")
    r = run("hands", "build", "--n-points", N_POINTS)
    assert_ok(r)
    store = project / "artifacts" / "hands.zarr"
    manifest = project / "artifacts" / "hands.parquet"
    assert store.is_dir() and manifest.is_file()
    assert leftovers(project / "artifacts") == []

    table = pq.read_table(manifest).to_pylist()
    assert [row["hand"] for row in table] == ["pj", "tf"]
    for row in table:
        n_dof, n_joints = expected_counts(project / "data" / "hands" / row["hand"]
                                          / f"{row['hand']}.urdf")
        assert (row["n_dof"], row["n_joints"]) == (n_dof, n_joints)
    assert table[0]["n_dof"] == 1  # parallel jaw: two prismatic jaws, one mimics the other
    assert open_hands_store(store) == ["pj", "tf"]
    n_links = {row["hand"]: row["n_token_links"] for row in table}
    for h in n_links:
        pts = zarr.open_group(str(store), mode="r")[h]["link_points"]
        assert pts.shape == (n_links[h], int(N_POINTS), 6)

    r = run("prior", "--n", "300")
    assert_ok(r)
    prior_dir = project / "artifacts" / "prior"
    for h in ("pj", "tf"):
        g = zarr.open_group(str(prior_dir / f"{h}.zarr"), mode="r")
        assert g["poses"].shape == (300, n_links[h], 6)
        assert f"prior {h}: 300 samples" in r.stdout
    stamps = {h: tree_digest(prior_dir / f"{h}.zarr") for h in ("pj", "tf")}

    r = run("prior", "--n", "300")
    assert_ok(r)
    assert "prior pj: up to date" in r.stdout and "prior tf: up to date" in r.stdout
    assert "samples" not in r.stdout

    generate("four_finger", "data/hands/ff")
    assert_ok(run("hands", "build", "--n-points", N_POINTS))
    assert open_hands_store(store) == ["ff", "pj", "tf"]
    assert len(pq.read_table(manifest)) == 3
    r = run("prior", "--n", "300")
    assert_ok(r)
    assert "prior pj: up to date" in r.stdout and "prior tf: up to date" in r.stdout
    assert "prior ff: 300 samples" in r.stdout
    assert r.stdout.count("samples in") == 1
    for h in ("pj", "tf"):
        assert tree_digest(prior_dir / f"{h}.zarr") == stamps[h]
    g = zarr.open_group(str(prior_dir / "ff.zarr"), mode="r")
    assert g["poses"].shape[0] == 300 and g["poses"].shape[2] == 6


def _break_second_hand(project: Path) -> Path:
    """Remove a mesh file of 'tf' (the second hand in sorted order)."""
    mesh = sorted((project / "data" / "hands" / "tf" / "meshes").glob("*.stl"))[-1]
    mesh.unlink()
    return project / "data" / "hands" / "tf" / "tf.urdf"


def test_failed_build_leaves_no_artifact(project):
    generate("parallel_jaw", "data/hands/pj")
    generate("three_finger", "data/hands/tf")
    _break_second_hand(project)
    r = run("hands", "build", "--n-points", N_POINTS)
    assert r.exit_code == 2, r.output
    assert "Traceback" not in r.output
    artifacts = project / "artifacts"
    assert not (artifacts / "hands.zarr").exists()
    assert not (artifacts / "hands.parquet").exists()
    assert leftovers(artifacts) == []


def test_failed_build_keeps_previous_artifact_unchanged(project):
    generate("parallel_jaw", "data/hands/pj")
    generate("three_finger", "data/hands/tf")
    assert_ok(run("hands", "build", "--n-points", N_POINTS))
    artifacts = project / "artifacts"
    before = (tree_digest(artifacts / "hands.zarr"), tree_digest(artifacts / "hands.parquet"))
    # break tf with malformed XML this time
    urdf = project / "data" / "hands" / "tf" / "tf.urdf"
    urdf.write_text(urdf.read_text().replace("</robot>", "<link name='x'>\n</robot>"))
    r = run("hands", "build", "--n-points", "32")
    assert r.exit_code == 2, r.output
    assert str(urdf) in r.stderr
    after = (tree_digest(artifacts / "hands.zarr"), tree_digest(artifacts / "hands.parquet"))
    assert after == before
    assert leftovers(artifacts) == []
    assert open_hands_store(artifacts / "hands.zarr") == ["pj", "tf"]


def test_failed_build_reports_one_error_line(project):
    # a broken hand among good ones is a bad input like any other: one `error:` line on stderr
    generate("parallel_jaw", "data/hands/pj")
    generate("three_finger", "data/hands/tf")
    urdf = _break_second_hand(project)
    assert_one_error(run("hands", "build", "--n-points", N_POINTS), urdf)


# --------------------------------------------------------------------------- help


@pytest.mark.parametrize("args", [
    [], ["hands"], ["hands", "build"], ["hands", "check"], ["hands", "generate"], ["prior"],
], ids=lambda a: " ".join(a) or "somo-data")
def test_help(project, args):
    r = run(*args, "--help")
    assert r.exit_code == 0, r.output
    assert "Usage" in r.stdout
    assert "Traceback" not in r.output
    if not args:
        assert "hands" in r.stdout and "prior" in r.stdout
    if args == ["hands"]:
        for sub in ("build", "check", "generate", "list"):
            assert sub in r.stdout
    if args == ["hands", "build"]:
        assert "--n-points" in r.stdout
    if args == ["prior"]:
        assert "--n" in r.stdout
