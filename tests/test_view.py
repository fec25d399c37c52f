"""``somo-data view`` (``stages/view.py``, ``pipeline/view/``): the viewer's scene for a grasps file
of every source format — CMap-era imports (``cmap``, ``cmap-filtered``, ``multidex``), synthesised
grasps before and after the filter (``synth``), ``augment``, sampled grasps before and after the
filter (``somo``, what ``evaluate`` writes) — and for a hand's prior samples, built by a real viser
server on a free port without a browser. Node count and every node's pose are checked against FK
computed here (the hands store's kinematics, the stored root pose turned into a matrix by scipy,
the predicted link poses decoded by scipy); contact and penetration points against the object's
signed distance. Bad input exits 2 with one ``error:`` line; the command prints its URL, answers
HTTP there and stops on Ctrl-C. One test looks at the served page in headless chromium.

Skips with a reason without viser (the ``view`` extra) or chromium; ``.ci/run`` installs both.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from browser import CHROMIUM, SKIP_REASON, Browser
from cli import assert_ok, assert_one_error, in_project
from scipy.spatial.transform import Rotation
from somo_project import BOX, CYL, JAW, SPHERE, THREE, build_somo_project, set_params

from pipeline.core.arrow_columns import fixed_column, list_column
from pipeline.hands.kinematics import HandKinematics
from pipeline.hands.prior_store import read_prior
from pipeline.hands.store import read_hand
from pipeline.objects.store import read_object

viser = pytest.importorskip("viser", reason='viser is not installed (pip install -e ".[view]"; '
                                            ".ci/run does)")
from pipeline.view.assets import Assets, prior_samples
from pipeline.view.records import STABLE, grasp_records
from pipeline.view.scene import VERDICT_COLORS, SceneOptions
from pipeline.view.server import GraspViewer, PriorViewer

REPO = Path(__file__).resolve().parents[1]
TOL_T = 1e-5      # m
TOL_R = 1e-5      # rotation-matrix entries


def _import_rows(root: Path, layout: str, rng: np.random.Generator) -> list:
    """A CMap-era metadata list in ``layout`` for both generated hands on the project's objects:
    q = [t (3), rot6d (6) | Euler XYZ (3), joints (J)], joints inside the limits."""
    rows = []
    for h in (JAW, THREE):
        sh = read_hand(root / "artifacts" / "hands.zarr", h)
        lo, hi = sh.arrays["joint_lower"], sh.arrays["joint_upper"]
        for i in range(3):
            R = Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()
            rot = rng.uniform(-np.pi, np.pi, 3) if layout == "cmap-filtered" else \
                np.concatenate([R[:, 0], R[:, 1]])
            t = rng.normal(scale=0.05, size=3)
            q = torch.as_tensor(np.concatenate([t, rot, rng.uniform(lo, hi)]), dtype=torch.float32)
            o = (BOX, SPHERE, CYL)[i]
            rows.append((torch.rand(64, 1), q, o, h) if layout == "cmap" else (q, o, h))
    return rows


@pytest.fixture(scope="module")
def project(tmp_path_factory) -> dict[str, Path]:
    """The small SOMO project with one grasps file per source format (and stage)."""
    root = build_somo_project(tmp_path_factory.mktemp("view") / "proj")
    set_params(root)
    art = root / "artifacts"
    files = {"synth": art / "jaw_grasps.parquet", "synth+filter": art / "filter" / "grasps.parquet"}
    rng = np.random.default_rng(26)
    for layout in ("cmap", "cmap-filtered", "multidex"):
        src = art / f"{layout}.pt"
        torch.save({"info": {}, "metadata": _import_rows(root, layout, rng)}, src)
        files[layout] = art / "grasps" / f"{layout}.parquet"
        text = assert_ok(in_project(root, "import", "--source", src, "--out", files[layout],
                                    "--format", layout))
        assert "rejected 0" in text, text
    assert_ok(in_project(root, "augment", "--hand", THREE, "--object", BOX, "--per-object", "2",
                         "--out", art / "augment" / "synth.parquet"))
    files["synth (augment)"] = art / "augment" / "synth.parquet"
    assert_ok(in_project(root, "augment", "--from", files["synth+filter"], "--copies", "1"))
    files["augment"] = art / "augment" / "grasps.parquet"
    assert_ok(in_project(root, "train"))
    assert_ok(in_project(root, "sample", "--n", "2"))
    files["somo"] = art / "sample" / "grasps.parquet"
    assert_ok(in_project(root, "filter", "--grasps", files["somo"], "--out",
                         art / "sample" / "filtered.parquet", "--no-dataset-mode"))
    files["somo+filter"] = art / "sample" / "filtered.parquet"
    files["root"] = root
    return files


def _assets(root: Path) -> Assets:
    return Assets(hands_store=root / "artifacts" / "hands.zarr",
                  objects_store=root / "artifacts" / "objects.zarr",
                  hands_dir=root / "data" / "hands", project_root=root)


def _pose(handle) -> np.ndarray:
    """(4, 4) from a viser handle's wxyz + position (scipy's quaternion, xyzw order)."""
    w, x, y, z = np.asarray(handle.wxyz, np.float64)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([x, y, z, w]).as_matrix()
    T[:3, 3] = handle.position
    return T


def _expected(root: Path, table, row: int):
    """(token links, FK link poses (L, 4, 4) of row ``row`` in the object frame, predicted link
    poses (L, 4, 4) or None, touching points (n, 3), penetrating points (m, 3))."""
    hand = table.column("hand")[row].as_py()
    sh = read_hand(root / "artifacts" / "hands.zarr", hand)
    kin = HandKinematics(sh.kinematic_spec(), dtype=torch.float64)
    t = fixed_column(table.column("root_t"), 3)[row].astype(np.float64)
    wxyz = fixed_column(table.column("root_quat"), 4)[row].astype(np.float64)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(wxyz[[1, 2, 3, 0]]).as_matrix()
    T[:3, 3] = t
    qv, qo = list_column(table.column("q"))
    q = qv[qo[row]:qo[row + 1]].astype(np.float64)
    with torch.no_grad():
        poses = kin.link_poses(torch.as_tensor(q)[None], torch.as_tensor(T)[None],
                               mimic=False)[0].numpy()
    pred = None
    if "link_pose_pred" in table.column_names:
        pv, po = list_column(table.column("link_pose_pred"))
        v = pv[po[row]:po[row + 1]].astype(np.float64).reshape(-1, 6)
        pred = np.tile(np.eye(4), (len(v), 1, 1))
        pred[:, :3, :3] = Rotation.from_rotvec(v[:, 3:]).as_matrix()
        pred[:, :3, 3] = v[:, :3]
    pts = sh.arrays["link_points"][..., :3].astype(np.float64)               # (L, K, 3)
    world = np.einsum("lij,lkj->lki", poses[:, :3, :3], pts) + poses[:, None, :3, 3]
    world = world.reshape(-1, 3)
    obj = read_object(root / "artifacts" / "objects.zarr", table.column("object")[row].as_py())
    d = obj.sdf()(torch.as_tensor(world, dtype=torch.float32)).numpy()
    return (list(sh.attrs["link_names"]), poses, pred, world[(d >= 0) & (d <= 0.002)],
            world[d < 0])


def _check_scene(viewer: GraspViewer, root: Path, table, row: int) -> None:
    links, poses, pred, touch, inside = _expected(root, table, row)
    want = {"/object"} | {f"/hand/{n}" for n in links}
    if pred is not None:
        want |= {f"/predicted/{n}" for n in links} | {"/predicted/offsets"}
    if len(touch):
        want.add("/contacts/touch")
    if len(inside):
        want.add("/contacts/penetration")
    assert set(viewer.handles) == want
    np.testing.assert_allclose(_pose(viewer.handles["/object"]), np.eye(4), atol=1e-12)
    for i, n in enumerate(links):
        np.testing.assert_allclose(_pose(viewer.handles[f"/hand/{n}"]), poses[i], atol=TOL_T)
        if pred is not None:
            np.testing.assert_allclose(_pose(viewer.handles[f"/predicted/{n}"]), pred[i],
                                       atol=TOL_R)
    if pred is not None:
        seg = viewer.handles["/predicted/offsets"].points
        np.testing.assert_allclose(seg[:, 0], pred[:, :3, 3], atol=1e-5)
        np.testing.assert_allclose(seg[:, 1], poses[:, :3, 3], atol=1e-5)
    for name, pts in (("/contacts/touch", touch), ("/contacts/penetration", inside)):
        if len(pts):
            got = np.asarray(viewer.handles[name].points, np.float64)
            assert got.shape == pts.shape
            np.testing.assert_allclose(np.sort(got, axis=0), np.sort(pts, axis=0), atol=1e-5)


FORMATS = ["cmap", "cmap-filtered", "multidex", "synth", "synth+filter", "synth (augment)",
           "augment", "somo", "somo+filter"]


@pytest.mark.parametrize("fmt", FORMATS)
def test_scene_of_every_source_format_matches_fk(project, fmt):
    root, path = project["root"], project[fmt]
    table = pq.read_table(path)
    assert set(table.column("source_format").to_pylist()) == {fmt.split("+")[0].split(" ")[0]}
    viewer = GraspViewer(grasp_records(table), _assets(root), title=path.name, port=0,
                         options=SceneOptions(contact_tolerance=0.002))
    try:
        assert viewer.url.startswith("http://127.0.0.1:") and viewer.server.get_port() > 0
        assert len(viewer.chosen) == table.num_rows
        _check_scene(viewer, root, table, viewer.current.row)
        # step through: the scene follows, row by row, and wraps around
        seen = [viewer.current.row]
        for _ in range(table.num_rows):
            viewer.step(+1)
            seen.append(viewer.current.row)
            _check_scene(viewer, root, table, viewer.current.row)
        assert seen[1:-1] == list(range(1, table.num_rows)) and seen[-1] == seen[0] == 0
        # filter by hand and object: only those grasps are chosen
        hands = table.column("hand").to_pylist()
        objs = table.column("object").to_pylist()
        viewer.hand.value = hands[-1]
        assert {r.hand for r in viewer.chosen} == {hands[-1]}
        assert len(viewer.chosen) == hands.count(hands[-1])
        _check_scene(viewer, root, table, viewer.current.row)
        viewer.object.value = objs[-1]
        assert {(r.hand, r.object_id) for r in viewer.chosen} == {(hands[-1], objs[-1])}
        if "stable" in table.column_names:
            stable = table.column("stable").to_pylist()
            viewer.hand.value = viewer.object.value = "all"
            viewer.stable.value = "not stable"
            assert [r.row for r in viewer.chosen] == [i for i, s in enumerate(stable) if not s]
            viewer.stable.value = "stable"
            assert [r.row for r in viewer.chosen] == [i for i, s in enumerate(stable) if s]
        # switches: contacts off removes the points, the predicted links too
        viewer.hand.value = viewer.object.value = viewer.stable.value = "all"
        viewer.show_contacts.value = False
        viewer.show_pred.value = False
        assert not any(k.startswith(("/contacts", "/predicted")) for k in viewer.handles)
        assert len(viewer.handles) == 1 + len(read_hand(
            root / "artifacts" / "hands.zarr", viewer.current.hand).attrs["link_names"])
    finally:
        viewer.stop()


@pytest.mark.parametrize("fmt", ["synth+filter", "somo+filter"])
def test_filtered_grasps_show_verdicts_settled_hands_and_conditions(project, fmt):
    root, path = project["root"], project[fmt]
    table = pq.read_table(path)
    recs = grasp_records(table)
    stable = table.column("stable").to_pylist()
    viewer = GraspViewer(recs, _assets(root), title=path.name, port=0,
                         options=SceneOptions(settled=True))
    links = read_hand(root / "artifacts" / "hands.zarr", recs[0].hand).attrs["link_names"]
    try:
        assert viewer.current.q_settled is not None
        assert {k for k in viewer.handles if k.startswith("/settled/")} == \
            {f"/settled/{n}" for n in links}
        # the hand's colour follows the verdict: green exactly for stable (and IK'd) grasps
        for r in recs:
            viewer.slider.value = [c.row for c in viewer.chosen].index(r.row)
            assert viewer.current.row == r.row
            color = viewer.nodes[f"/hand/{links[0]}"].color
            ok = stable[r.row] and r.ik_converged is not False
            assert (color == VERDICT_COLORS[STABLE]) == ok, (r.row, color, stable[r.row])
            assert tuple(viewer.handles[f"/hand/{links[0]}"].color) == \
                tuple(int(c * 255) for c in color)
        assert {r.condition for r in recs} == {s.removeprefix("evaluate:") for s in
                                               table.column("source").to_pylist()}
        # a see-through object (the penetration points inside it show), the grasp framed
        viewer.object_opacity.value = 0.5
        assert viewer.nodes["/object"].opacity == 0.5
        assert viewer.handles["/object"].opacity == pytest.approx(0.5)
        viewer.frame_current()
        pts = np.concatenate(
            [n.vertices @ n.pose[:3, :3].T + n.pose[:3, 3] if hasattr(n, "vertices")
             else np.asarray(n.points).reshape(-1, 3) for n in viewer.nodes.values()])
        cam = viewer.server.initial_camera
        np.testing.assert_allclose(cam.look_at, (pts.min(0) + pts.max(0)) / 2, atol=1e-5)
        assert np.linalg.norm(np.asarray(cam.position) - cam.look_at) > \
            np.linalg.norm(pts.max(0) - pts.min(0)) / 2         # outside the scene
    finally:
        viewer.stop()
    if fmt == "synth+filter":
        assert True in stable and False in stable     # both colours were seen


def test_prior_samples_are_fk_of_their_joints(project):
    root = project["root"]
    assets = _assets(root)
    sh = read_hand(root / "artifacts" / "hands.zarr", THREE)
    ha = assets.hand(THREE)
    samples = prior_samples(root / "artifacts" / "prior" / f"{THREE}.zarr", ha,
                            sh.attrs["content_hash"])
    poses, q, attrs = read_prior(root / "artifacts" / "prior" / f"{THREE}.zarr")
    kin = HandKinematics(sh.kinematic_spec(), dtype=torch.float64)
    root_idx = list(attrs["link_names"]).index(sh.attrs["root_link"])
    viewer = PriorViewer(samples, ha, title="prior", port=0, start=3)
    try:
        for i in (3, 4, len(poses) - 1):
            if i != viewer.current:
                viewer.slider.value = i
            assert viewer.current == i
            v = poses[i].astype(np.float64)
            T = np.tile(np.eye(4), (len(v), 1, 1))
            T[:, :3, :3] = Rotation.from_rotvec(v[:, 3:]).as_matrix()
            T[:, :3, 3] = v[:, :3]
            # the stored poses are FK of the stored joints at the root link's pose
            with torch.no_grad():
                fk = kin.link_poses(torch.as_tensor(q[i:i + 1], dtype=torch.float64),
                                    torch.as_tensor(T[root_idx:root_idx + 1]))[0].numpy()
            np.testing.assert_allclose(fk, T, atol=1e-4)
            assert set(viewer.handles) == {f"/prior/{n}" for n in attrs["link_names"]}
            for k, n in enumerate(attrs["link_names"]):
                np.testing.assert_allclose(_pose(viewer.handles[f"/prior/{n}"]), T[k],
                                           atol=1e-5)
    finally:
        viewer.stop()


# --------------------------------------------------------------------------- the command


def test_bad_input_exits_2_with_one_line(project, tmp_path):
    root = project["root"]
    (tmp_path / "notes.parquet").write_text("not parquet\n")
    line = assert_one_error(in_project(root, "view", tmp_path / "notes.parquet"), "notes.parquet")
    assert "not a Parquet file" in line
    manifest = root / "artifacts" / "hands.parquet"
    assert "not a somo-data grasps file" in assert_one_error(
        in_project(root, "view", manifest), "hands.parquet")
    assert "does not exist" in assert_one_error(
        in_project(root, "view", tmp_path / "gone.parquet"), "gone.parquet")
    assert "nothing to show" in assert_one_error(in_project(root, "view"), "error")
    assert "gen_four" in assert_one_error(
        in_project(root, "view", project["synth"], "--hand", "gen_four"), "jaw_grasps.parquet")
    # a grasp of an object the objects store lacks
    t = pq.read_table(project["synth"])
    moved = root / "artifacts" / "objects_moved.zarr"
    (root / "artifacts" / "objects.zarr").rename(moved)
    try:
        assert_one_error(in_project(root, "view", project["synth"]), "objects.zarr")
    finally:
        moved.rename(root / "artifacts" / "objects.zarr")
    assert t.num_rows
    # --hand alone: a hand without a prior store
    prior = root / "artifacts" / "prior" / f"{JAW}.zarr"
    prior.rename(prior.with_suffix(".moved"))
    try:
        line = assert_one_error(in_project(root, "view", "--hand", JAW), f"{JAW}.zarr")
        assert "somo-data prior" in line
    finally:
        prior.with_suffix(".moved").rename(prior)
    assert "not in the hands store" in assert_one_error(
        in_project(root, "view", "--hand", "nope"), "hands.zarr")


def test_without_viser_the_command_says_how_to_install_it(project, monkeypatch):
    import pipeline.view

    monkeypatch.setitem(sys.modules, "viser", None)             # `import viser` fails
    monkeypatch.delitem(sys.modules, "pipeline.view.server")
    monkeypatch.delattr(pipeline.view, "server")
    line = assert_one_error(in_project(project["root"], "view", project["synth"]), "viser")
    assert 'pip install -e ".[view]"' in line


# What a background job of a non-interactive shell, or the child of a process that blocks SIGINT,
# inherits through exec: SIGINT ignored and blocked. The viewer must still stop on Ctrl-C.
_EXEC_WITH_SIGINT_IGNORED_AND_BLOCKED = (
    "import os, signal, sys; signal.signal(signal.SIGINT, signal.SIG_IGN); "
    "signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT}); "
    "os.execv(sys.executable, [sys.executable, '-c', 'from stages.cli import main; main()', "
    "*sys.argv[1:]])")


def _signal_state(pid: int) -> str:
    text = Path(f"/proc/{pid}/status").read_text() if Path(f"/proc/{pid}/status").exists() else ""
    return " ".join(line for line in text.splitlines() if line.startswith(("SigBlk", "SigIgn")))


def test_view_prints_its_url_serves_and_stops_on_ctrl_c(project):
    root = project["root"]
    env = {**os.environ, "PYTHONPATH": str(REPO), "SOMO_ROOT": str(root),
           "PYTHONFAULTHANDLER": "1"}       # a hang below is diagnosed by SIGABRT's tracebacks
    p = subprocess.Popen([sys.executable, "-c", _EXEC_WITH_SIGINT_IGNORED_AND_BLOCKED, "view",
                          str(project["somo+filter"]), "--port", "0"], cwd=root, env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = p.stdout.readline()
        m = re.search(r"→ (http://127\.0\.0\.1:\d+)", line)
        assert m, (line, p.poll())
        assert "grasps of" in line and "Ctrl-C" in line
        page = urllib.request.urlopen(m.group(1), timeout=30).read().decode()
        assert "<html" in page.lower()
        state = _signal_state(p.pid)
        p.send_signal(signal.SIGINT)
        try:
            out, err = p.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            p.send_signal(signal.SIGABRT)           # faulthandler: every thread's traceback
            out, err = p.communicate(timeout=30)
            pytest.fail(f"no exit 60 s after SIGINT ({state}); stdout {out[-500:]!r}; "
                        f"stderr {err[-4000:]}")
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 0, err[-2000:]
    assert "view: stopped" in out and "Traceback" not in err


@pytest.mark.skipif(CHROMIUM is None, reason=SKIP_REASON)
def test_the_served_scene_draws_in_a_browser(project, tmp_path):
    root, path = project["root"], project["synth+filter"]
    viewer = GraspViewer(grasp_records(pq.read_table(path)), _assets(root), title=path.name,
                         port=0)
    try:
        with Browser(width=1000, height=700) as b:
            b.open(viewer.url)
            b.wait_for("document.querySelector('canvas') !== null")
            deadline = time.monotonic() + 120
            while not viewer.server.get_clients() and time.monotonic() < deadline:
                time.sleep(0.25)
            assert viewer.server.get_clients(), "the page did not connect to the server"
            time.sleep(3.0)                      # the scene's messages arrive and draw
            shot = b.screenshot(tmp_path / "viewer.png",
                                clip={"x": 250, "y": 150, "width": 400, "height": 400})
    finally:
        viewer.stop()
    import matplotlib.image as mpimg

    img = (mpimg.imread(shot)[..., :3] * 255).astype(np.uint8)
    # the middle of the canvas holds the object (orange) and the hand, not a blank background
    colours = np.unique(img.reshape(-1, 3), axis=0)
    assert len(colours) > 50
    assert (img.astype(int).std(axis=2) > 25).mean() > 0.01   # saturated pixels: drawn meshes
