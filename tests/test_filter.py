"""The stability filter (``somo-data filter``, pipeline/physics/stability.py) on real inputs: the
generated parallel-jaw gripper and a 4 cm box made by the objects stage, real pybullet.

Physics sanity (the issue's acceptance): closed on the box between its pads → stable; the same
grasp with the jaws 2 cm away → not; the hand 10 cm away → not; a grasp deep inside the box →
flagged by the penetration column; the same input twice → the same result. Also: a test's
result does not depend on the grasps simulated before it in the same world (what makes a
resumed run equal an uninterrupted one), SIGKILL + rerun equals an uninterrupted run, a worker
killed mid-run is reported on its grasp and the run goes on, bad inputs exit 2 with one line,
and every hand of ../shared plus a hand the code has never seen runs through.

The physics tests run in both engines (``filter.simulator``: pybullet, mujoco — the same protocol,
different motor and contact models): ``SIMULATORS`` parametrises them; what is engine-specific
(friction combination, the verdict of a start deep inside the object) is tested per engine.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from cli import assert_ok as _ok
from cli import assert_one_error, run
from processes import children, cli_process, wait_gone
from shared_assets import SHARED_HANDS, needs_shared
from stage_project import REPO, build_project

from pipeline.grasps.store import write_grasps
from pipeline.grasps.table import grasp_table, hand_meta
from pipeline.hands.generator import change_phalanges, preset, remove_finger, write_hand
from pipeline.hands.kinematics import HandKinematics
from pipeline.hands.model import load_hand
from pipeline.hands.store import read_hand
from pipeline.objects.store import read_object
from pipeline.physics.assets import (
    object_body_parts,
    physics_hand_urdf,
    write_parts_obj,
)
from pipeline.physics.closing_targets import (
    closing_geometry,
    closing_signs,
    closing_targets,
)
from pipeline.physics.stability import (
    SIMULATORS,
    Protocol,
    StabilityWorld,
    make_world,
    simulator_name,
)
from schemas.grasps import FILTER_COLUMN_NAMES

JAW = "gen_parallel_jaw"
BOX = "somo+box_4cm"
# jaw geometry (pipeline/hands/generator.py parallel_jaw preset): the pads' inner faces are at
# x = ±(0.04 − q) in the palm frame, centred at z = 0.095; the 4 cm box is centred at
# (0, 0, 0.02) in its own frame, so root_t = (0, 0, −0.075) puts it between the pads and
# q = 0.02 makes them touch its faces.
ROOT_T = np.array([0.0, 0.0, -0.075])
Q_TOUCH = 0.02
# the held grasp: pads 2.5 mm short of the faces, the protocol's squeeze closes them on the box.
# A start already touching is knife-edge in pybullet (measured: a 0.1 mm shift of the box, or
# the order of the jaws in the URDF, decides between held and squeezed out); from 1.5 to 4 mm
# short it is held under every shift and order tried.
Q_HOLD = 0.0175


@pytest.fixture(scope="module")
def project(tmp_path_factory) -> Path:
    """A project with the jaw gripper and the 4 cm box built into its stores."""
    return build_project(tmp_path_factory.mktemp("filter") / "proj",
                         params=(REPO / "params.yaml").read_text(), hands=[JAW],
                         objects=["somo/box_4cm"])


@pytest.fixture
def in_project(project, monkeypatch) -> Path:
    monkeypatch.delenv("SOMO_ROOT", raising=False)
    monkeypatch.chdir(project)
    return project


def jaw_poses(cases: list[tuple[float, float]]) -> tuple[np.ndarray, np.ndarray]:
    """[(q, dx)] → root poses (N, 4, 4) shifted by dx along x, q (N, 2)."""
    T = np.tile(np.eye(4), (len(cases), 1, 1))
    T[:, :3, 3] = ROOT_T
    T[:, 0, 3] += [dx for _, dx in cases]
    return T, np.array([[q, q] for q, _ in cases])


def write_jaw_grasps(project: Path, path: Path, cases: list[tuple[float, float]],
                     object_id: str = BOX) -> Path:
    sh = read_hand(project / "artifacts" / "hands.zarr", JAW)
    T, q = jaw_poses(cases)
    write_grasps(grasp_table(JAW, object_id, T, q, source="test", source_format="synth",
                             version="test"), path, {JAW: hand_meta(sh)})
    return path


# --------------------------------------------------------------------------- physics sanity


def jaw_world_inputs(project: Path, cases: list[tuple[float, float]]):
    """(physics hand, object body, cache dir, outer_q, inner_q, root poses) for jaw cases."""
    store = project / "artifacts"
    sh = read_hand(store / "hands.zarr", JAW)
    so = read_object(store / "objects.zarr", BOX)
    kin = HandKinematics(sh.kinematic_spec())
    cache = project / ".cache" / "physics"
    ph = physics_hand_urdf(load_hand(project / "data" / "hands" / JAW), cache)
    body = object_body_parts(so.arrays["hull_vertices"][...], so.arrays["hull_faces"][...],
                             so.arrays["hull_offsets"][...], so.attrs["density"])
    T, q = jaw_poses(cases)
    geom = closing_geometry(kin, sh.arrays["link_points"][..., :3], sh.arrays["joint_axis"],
                            sh.attrs["joint_types"])
    sign = closing_signs(geom, q, T, so.sdf(), 0.2)
    outer, inner = closing_targets(q, sign, sh.arrays["joint_lower"], sh.arrays["joint_upper"],
                                   0.25, 0.15)
    return ph, body, cache, outer, inner, T




@pytest.mark.parametrize("simulator", SIMULATORS)
def test_physics_sanity(in_project, simulator):
    cases = [(Q_HOLD, 0.0),         # pads just short of the box faces
             (0.0, 0.0),            # jaws 2 cm from the faces
             (Q_TOUCH, 0.10),       # the hand 10 cm beside the box
             (0.035, 0.0)]          # pads 1.5 cm inside the box
    src = write_jaw_grasps(in_project, in_project / "cases.parquet", cases)
    a_out, b_out = f"a_{simulator}.parquet", f"b_{simulator}.parquet"
    sim = ("--simulator", simulator)
    _ok(run("filter", "--grasps", str(src), "--out", a_out, "--workers", "2", *sim))
    _ok(run("filter", "--grasps", str(src), "--out", b_out, "--workers", "1", *sim))
    a, b = pq.read_table(in_project / a_out), pq.read_table(in_project / b_out)
    assert a.num_rows == 4
    assert a.column("simulator").to_pylist() == [simulator_name(simulator)] * 4
    stable = a.column("stable").to_pylist()
    # a start 1.5 cm inside the box is no grasp in either engine (pybullet ejects the box;
    # MuJoCo's soft contacts can hold it between the pads: the penetration rule refuses it)
    assert stable == [True, False, False, False]
    assert a.column("sim_status").to_pylist() == ["ok"] * 4
    disp = np.array(a.column("displacement").to_pylist())
    assert disp[0] < 0.002 and disp[1] > 0.1 and disp[2] > 0.1
    pen = np.array(a.column("penetration").to_pylist())
    assert pen[0] == 0 and pen[1] == 0 and pen[2] == 0
    assert 0.013 < pen[3] < 0.017                       # 1.5 cm: the pads' depth in the box
    # both jaws close by +q (the generator's ground truth), from geometry alone
    assert a.column("closing_sign").to_pylist()[0] == [1, 1]
    # held: the jaws stop on the box faces, the object stays between them
    q_set = np.array(a.column("q_settled").to_pylist()[0])
    assert np.all(np.abs(q_set - Q_TOUCH) < 0.002)
    assert a.column("contacts_settled").to_pylist()[0] >= 2
    # the same input twice (and with another worker count) → the same result, bit for bit
    for c in FILTER_COLUMN_NAMES:
        assert a.column(c).to_pylist() == b.column(c).to_pylist(), c
    # input rows kept unchanged
    src_t = pq.read_table(src)
    for c in src_t.column_names:
        assert a.column(c).to_pylist() == src_t.column(c).to_pylist(), c


def test_filter_compare_of_the_two_engines(in_project, tmp_path):
    """``somo-data filter-compare``: the same grasps through both engines, per hand; the three
    clear-cut cases (held, 2 cm off, 10 cm off) agree in every engine."""
    cases = [(Q_HOLD, 0.0), (0.0, 0.0), (Q_TOUCH, 0.10)]
    src = write_jaw_grasps(in_project, in_project / "cmp.parquet", cases)
    for engine in SIMULATORS:
        _ok(run("filter", "--grasps", str(src), "--out", f"cmp_{engine}.parquet",
                "--simulator", engine))
    out = _ok(run("filter-compare", "cmp_pybullet.parquet", "cmp_mujoco.parquet", "--out",
                  str(tmp_path / "agree.json")))
    assert "pybullet" in out and "mujoco" in out
    rep = json.loads((tmp_path / "agree.json").read_text())
    assert rep["engines"] == [[simulator_name("pybullet")], [simulator_name("mujoco")]]
    rows = {r["hand"]: r for r in rep["hands"]}
    assert set(rows) == {JAW, "all"}
    r = rows[JAW]
    assert (r["n"], r["stable_a"], r["stable_b"], r["only_a"], r["only_b"]) == (3, 1, 1, 0, 0)
    assert r["agreement"] == 1.0 and r["kappa"] == pytest.approx(1.0)
    assert_one_error(run("filter-compare", "cmp.parquet", "cmp_mujoco.parquet"), "cmp.parquet")


@pytest.mark.parametrize("simulator", SIMULATORS)
def test_result_does_not_depend_on_history(in_project, simulator):
    """A world reused across grasps gives each grasp the result of a fresh world, in any order
    (what makes a resumed run, or one split differently over the workers, equal an
    uninterrupted one). The cases are touching and penetrating starts, where pybullet's
    contact caches decided the outcome before the object body was re-created per test
    (MuJoCo: ``mj_resetData`` before every test)."""
    proto = Protocol(push_time=0.3, grasp_time=0.6)
    cases = [(0.021, 0.0), (Q_TOUCH, 0.0), (0.019, 0.001), (Q_HOLD, 0.0), (0.022, -0.001)]
    ph, body, cache, outer, inner, T = jaw_world_inputs(in_project, cases)
    obj_file = write_parts_obj(body, cache)

    def fresh(i: int):
        w = make_world(simulator, proto, ph, body, obj_file)
        try:
            return w.test(outer[i], inner[i], np.linalg.inv(T[i]))
        finally:
            w.close()

    alone = [fresh(i) for i in range(len(cases))]
    for order in (range(len(cases)), reversed(range(len(cases)))):
        w = make_world(simulator, proto, ph, body, obj_file)
        for i in order:
            r = w.test(outer[i], inner[i], np.linalg.inv(T[i]))
            assert r.displacement == alone[i].displacement, i
            np.testing.assert_array_equal(r.push_displacement, alone[i].push_displacement)
            np.testing.assert_array_equal(r.q_settled, alone[i].q_settled)
            np.testing.assert_array_equal(r.root_settled, alone[i].root_settled)
        w.close()


def test_friction_is_the_combined_coefficient_at_a_contact(in_project):
    """``friction`` is what a hand–object contact gets (D(R,O)'s 3.0, PhysX averaging), not what
    each body gets: Bullet multiplies the two, so each body has sqrt(friction). The jaw holds
    the 32 g box by friction alone against pushes along its faces: 6.4 N (push_scale 200)
    needs μ between 3 and 9 (measured: held at 3.84 N with μ = 3, lost at 6.4 N; held to 14 N
    with μ = 9). With the per-body coefficient set to ``friction`` — the old behaviour — the
    contact got μ = 9 and this grasp was held at friction 3."""
    from pipeline.core.errors import ParamsError
    from pipeline.core.params import config_from_params
    from pipeline.physics.stability import body_friction

    assert body_friction(3.0) ** 2 == pytest.approx(3.0)
    cases = [(Q_HOLD, -0.0005), (Q_HOLD, 0.0), (Q_HOLD, 0.0005)]
    ph, body, cache, outer, inner, T = jaw_world_inputs(in_project, cases)
    obj_file = write_parts_obj(body, cache)
    disp = {}
    for mu in (3.0, 9.0):
        w = StabilityWorld(Protocol(friction=mu, push_scale=200.0), ph, body, obj_file)
        try:
            disp[mu] = [w.test(outer[i], inner[i], np.linalg.inv(T[i])).displacement
                        for i in range(len(cases))]
        finally:
            w.close()
    assert all(d > 0.1 for d in disp[3.0]), disp        # slips at the μ = 3 it asks for
    assert all(d < 0.002 for d in disp[9.0]), disp      # held at μ = 9 (the old μ at 3)
    # the engine clamps the combined coefficient at 10: more is refused, not silently capped
    with pytest.raises(ParamsError, match="friction"):
        config_from_params(Protocol, {"p": {"friction": 12.0}}, "p", root=in_project)


def test_mujoco_friction_is_the_combined_coefficient_at_a_contact(in_project):
    """MuJoCo combines two geoms' friction by their maximum (pybullet multiplies them: the test
    above), so hand and object geoms both get ``friction`` and every hand–object contact of the
    held jaw grasp has sliding friction ``friction``, no torsional or rolling friction
    (``condim`` 3). Friction is what holds the box: without it the squeezed box slips out; with
    it the box stays put whatever μ (elliptic cones: the normal contact does not soften with μ,
    as it does with MuJoCo's pyramidal ones)."""
    from pipeline.physics.mujoco_world import MujocoWorld

    ph, body, cache, outer, inner, T = jaw_world_inputs(in_project, [(Q_HOLD, 0.0)])
    obj_file = write_parts_obj(body, cache)
    disp = {}
    for mu in (0.0, 1.0, 3.0, 9.0):
        w = MujocoWorld(Protocol(friction=mu), ph, body, obj_file)
        try:
            r = w.test(outer[0], inner[0], np.linalg.inv(T[0]))
            d, n = w.data, w.data.ncon
            disp[mu] = r.displacement
            if mu > 0:
                assert r.contacts == 2 and n >= 2, (r.contacts, n)
                np.testing.assert_array_equal(d.contact.friction[:n, :2], mu)
                assert (d.contact.dim[:n] == 3).all()
        finally:
            w.close()
    assert disp[0.0] > 0.1 and max(disp[1.0], disp[3.0], disp[9.0]) < 0.002, disp


def test_mujoco_is_deterministic(in_project):
    """The same grasp twice — in one world and in a fresh one — gives the same TestResult, bit
    for bit."""
    ph, body, cache, outer, inner, T = jaw_world_inputs(in_project, [(Q_HOLD, 0.0),
                                                                     (0.019, 0.001)])
    obj_file = write_parts_obj(body, cache)
    results = []
    for _ in range(2):
        w = make_world("mujoco", Protocol(), ph, body, obj_file)
        results += [w.test(outer[i], inner[i], np.linalg.inv(T[i])) for i in (0, 1, 0, 1)]
        w.close()
    for k in (0, 1):
        runs = results[k::2]
        for r in runs[1:]:
            for f in ("push_displacement", "q_settled", "root_settled"):
                np.testing.assert_array_equal(getattr(r, f), getattr(runs[0], f), err_msg=f)
            for f in ("displacement", "max_displacement", "drift", "contacts", "exited_at"):
                assert getattr(r, f) == getattr(runs[0], f), f


@pytest.mark.parametrize("simulator", SIMULATORS)
def test_the_object_sits_where_the_grasp_puts_it(in_project, simulator):
    """An asymmetric two-part object (COM off its frame's origin, tilted principal axes) at a
    rotated pose, nothing touching, no push: it stays there (``root_settled`` = inv(pose),
    drift 0) and, in MuJoCo, every part's mesh lies where the pose puts it and the body's COM
    where the pose puts the object's COM."""
    import trimesh
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(0)
    a = trimesh.convex.convex_hull(rng.normal(size=(30, 3)) * [0.03, 0.01, 0.02]
                                   + [0.05, 0.0, 0.01])
    b = trimesh.creation.box((0.02, 0.04, 0.01))
    b.apply_translation([0.0, 0.03, 0.0])
    V = np.concatenate([a.vertices, b.vertices])
    F = np.concatenate([a.faces, b.faces + len(a.vertices)])
    body = object_body_parts(V, F, np.array([[0, 0], [len(a.vertices), len(a.faces)],
                                             [len(V), len(F)]]), 500.0)
    assert np.linalg.norm(body.com) > 0.01 and abs(body.inertia_rotation[0, 0]) < 0.999
    ph = physics_hand_urdf(load_hand(in_project / "data" / "hands" / JAW),
                           in_project / ".cache" / "physics")
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_euler("xyz", [0.3, -0.7, 1.2]).as_matrix()
    pose[:3, 3] = [1.0, 2.0, 3.0]                          # far from the hand
    proto = Protocol(grasp_time=0.05, ramp=0.01, push_time=0.01, push_scale=0.0)
    w = make_world(simulator, proto, ph, body,
                   write_parts_obj(body, in_project / ".cache" / "physics"))
    try:
        r = w.test(np.zeros(2), np.zeros(2), pose)
        np.testing.assert_allclose(r.root_settled @ pose, np.eye(4), atol=1e-12)
        assert r.drift == 0.0 and r.contacts == 0
        if simulator == "mujoco":
            import mujoco
            m, d = w.model, w.data
            for gi in np.flatnonzero(w.is_object_geom):
                k = int(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, gi)[len("object_part"):])
                mid = m.geom_dataid[gi]
                v = m.mesh_vert[m.mesh_vertadr[mid]:m.mesh_vertadr[mid] + m.mesh_vertnum[mid]]
                got = d.geom_xpos[gi] + v @ d.geom_xmat[gi].reshape(3, 3).T
                want = body.parts[k] @ pose[:3, :3].T + pose[:3, 3]
                gap = np.linalg.norm(got[:, None] - want[None], axis=2).min(axis=1)
                assert gap.max() < 1e-6, (k, gap.max())    # MuJoCo stores float32 vertices
            np.testing.assert_allclose(d.xipos[w.object_body], pose[:3, :3] @ body.com
                                       + pose[:3, 3], atol=1e-12)
    finally:
        w.close()


def test_cli_simulator_choice(short_project):
    """``--simulator mujoco`` writes the same columns (same schema) with ``simulator`` = the
    MuJoCo version and a protocol hash of its own; ``filter.simulator`` in params.yaml is the
    default; a value that names no engine exits 2 with one line naming params.yaml."""
    from pipeline.grasps.store import read_grasps

    src = write_jaw_grasps(short_project, short_project / "two.parquet",
                           [(Q_HOLD, 0.0), (0.0, 0.0)])
    hands = short_project / "artifacts" / "hands.zarr"
    tables, metas = {}, {}
    for sim in SIMULATORS:
        _ok(run("filter", "--grasps", str(src), "--out", f"{sim}.parquet", "--workers", "1",
                "--simulator", sim))
        tables[sim], metas[sim] = read_grasps(short_project / f"{sim}.parquet", hands)
    pb, mj = tables["pybullet"], tables["mujoco"]
    assert mj.schema.remove_metadata() == pb.schema.remove_metadata()
    assert mj.column_names[-len(FILTER_COLUMN_NAMES):] == list(FILTER_COLUMN_NAMES)
    assert mj.column("simulator").to_pylist() == [simulator_name("mujoco")] * 2
    assert simulator_name("mujoco").startswith("mujoco ")
    assert pb.column("simulator").to_pylist() == [simulator_name("pybullet")] * 2
    assert mj.column("stable").to_pylist() == pb.column("stable").to_pylist() == [True, False]
    h_pb, h_mj = pb.column("protocol_hash")[0].as_py(), mj.column("protocol_hash")[0].as_py()
    proto = Protocol(**metas["mujoco"]["filter"]["protocol"])
    assert h_pb == proto.digest("pybullet") == proto.digest()
    assert h_mj == proto.digest("mujoco") != h_pb
    assert metas["mujoco"]["filter"]["simulator"] == simulator_name("mujoco")
    assert metas["mujoco"]["filter"]["protocol_hash"] == h_mj
    # the default comes from params.yaml
    params = short_project / "params.yaml"
    text = params.read_text()
    assert "  simulator: pybullet" in text
    params.write_text(text.replace("  simulator: pybullet", "  simulator: mujoco"))
    _ok(run("filter", "--grasps", str(src), "--out", "default.parquet", "--workers", "1"))
    t = pq.read_table(short_project / "default.parquet")
    assert t.column("simulator").to_pylist() == [simulator_name("mujoco")] * 2
    for c in FILTER_COLUMN_NAMES:
        assert t.column(c).to_pylist() == mj.column(c).to_pylist(), c
    params.write_text(text.replace("  simulator: pybullet", "  simulator: physx"))
    line = assert_one_error(run("filter", "--grasps", str(src), "--out", "bad.parquet"),
                            "params.yaml")
    assert "filter.simulator" in line and "physx" in line
    assert not (short_project / "bad.parquet").exists()


# --------------------------------------------------------------------------- resume, crashes


def _cli(project: Path, *args: str):
    return cli_process(project, "filter", *args)


def _many_cases(n: int) -> list[tuple[float, float]]:
    rng = np.random.default_rng(0)
    return [(float(q), float(dx)) for q, dx in zip(rng.uniform(0.012, 0.024, n),
                                                   rng.uniform(-0.004, 0.004, n))]


def _short_protocol(project: Path) -> None:
    """Shorter simulated time for the process tests (the protocol's code path is the same)."""
    text = (project / "params.yaml").read_text()
    text = text.replace("grasp_time: 1.0 ", "grasp_time: 0.5 ").replace(
        "push_time: 1.0 ", "push_time: 0.25").replace("chunk: 32 ", "chunk: 3  ")
    (project / "params.yaml").write_text(text)


@pytest.fixture
def short_project(project, tmp_path, monkeypatch) -> Path:
    """A copy of the project with a short protocol (separate params.yaml)."""
    root = tmp_path / "short"
    shutil.copytree(project, root, symlinks=True)
    _short_protocol(root)
    monkeypatch.delenv("SOMO_ROOT", raising=False)
    monkeypatch.chdir(root)
    return root


def test_sigkill_and_rerun_equals_uninterrupted(short_project):
    src = write_jaw_grasps(short_project, short_project / "many.parquet", _many_cases(18))
    ref = _cli(short_project, "--grasps", str(src), "--out", "ref.parquet", "--workers", "2")
    assert ref.wait(timeout=300) == 0, ref.stderr.read()
    parts = short_project / ".killed.parquet.parts"
    p = _cli(short_project, "--grasps", str(src), "--out", "killed.parquet", "--workers", "2")
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and len(list(parts.glob("unit-*.parquet"))) < 2:
        time.sleep(0.05)
    n_parts = len(list(parts.glob("unit-*.parquet")))
    kids = children(p.pid)
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert 2 <= n_parts < 6, n_parts                     # killed mid-run (6 units in all)
    assert not (short_project / "killed.parquet").exists()
    assert not wait_gone(kids, 10.0)                     # orphaned workers exit by themselves
    again = _cli(short_project, "--grasps", str(src), "--out", "killed.parquet", "--workers",
                 "2")
    out, err = again.communicate(timeout=300)
    assert again.returncode == 0, err
    assert "resuming:" in out
    a = pq.read_table(short_project / "ref.parquet")
    b = pq.read_table(short_project / "killed.parquet")
    assert a.num_rows == b.num_rows == 18
    for c in a.column_names:
        assert a.column(c).to_pylist() == b.column(c).to_pylist(), c
    assert not parts.exists()


def test_worker_killed_mid_run_is_reported_and_run_goes_on(short_project):
    src = write_jaw_grasps(short_project, short_project / "crash.parquet", _many_cases(12))
    p = _cli(short_project, "--grasps", str(src), "--out", "crash_out.parquet", "--workers",
             "1")
    parts = short_project / ".crash_out.parquet.parts"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not list(parts.glob("unit-*.parquet")):
        time.sleep(0.05)
    # the spawn start method's resource tracker is a child too; the worker is the busy one
    busy = max(children(p.pid),
               key=lambda k: int(Path(f"/proc/{k}/stat").read_text().split()[13]))
    os.kill(busy, signal.SIGKILL)
    out, err = p.communicate(timeout=300)
    assert p.returncode == 0, err
    t = pq.read_table(short_project / "crash_out.parquet")
    status = t.column("sim_status").to_pylist()
    assert t.num_rows == 12
    assert status.count("crashed") == 1 and status.count("ok") == 11
    i = status.index("crashed")
    assert "SIGKILL" in t.column("sim_message")[i].as_py()
    assert t.column("stable")[i].as_py() is False
    assert "crashed" in err and t.column("grasp_id")[i].as_py() in err


# --------------------------------------------------------------------------- bad input


def test_bad_inputs_exit_2_with_one_line(in_project, tmp_path):
    # joint names that do not match the hand
    src = write_jaw_grasps(in_project, tmp_path / "ok.parquet", [(Q_TOUCH, 0.0)])
    sh = read_hand(in_project / "artifacts" / "hands.zarr", JAW)
    meta = hand_meta(sh)
    meta["joint_names"] = list(reversed(meta["joint_names"]))
    t = pq.read_table(src)
    bad = tmp_path / "bad_joints.parquet"
    write_grasps(t, bad, {JAW: meta})
    line = assert_one_error(run("filter", "--grasps", str(bad), "--out", "x.parquet"), bad.name)
    assert "joint names" in line
    # an object that is not in the objects store (no mesh for it)
    nomesh = write_jaw_grasps(in_project, tmp_path / "nomesh.parquet", [(Q_TOUCH, 0.0)],
                              object_id="somo+no_such_object")
    line = assert_one_error(run("filter", "--grasps", str(nomesh), "--out", "x.parquet"),
                            nomesh.name)
    assert "somo+no_such_object" in line and "objects store" in line
    # a hand that is not in the hands store
    line = assert_one_error(run("filter", "--grasps", str(src), "--hand", "xhand"),
                            "hands.zarr")
    assert "xhand" in line
    # an engine that is not one
    line = assert_one_error(run("filter", "--grasps", str(src), "--out", "x.parquet",
                                "--simulator", "bullet"), "--simulator")
    assert "bullet" in line and "mujoco" in line
    assert not (in_project / "x.parquet").exists()


# --------------------------------------------------------------------------- any hand


def _front_of_palm_grasps(sh, obj, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """n grasps: the hand half closed, the object's centroid where its fingertips meet, a
    random rotation about that point (no hand-specific knowledge)."""
    kin = HandKinematics(sh.kinematic_spec())
    q = 0.5 * (sh.arrays["q_open"] + sh.arrays["q_closed"])
    T = kin.link_poses(torch.as_tensor(q[None], dtype=torch.float32))[0].double().numpy()
    pts = sh.arrays["link_points"][..., :3].astype(np.float64)
    world = np.einsum("lij,lpj->lpi", T[:, :3, :3], pts) + T[:, None, :3, 3]
    parents = set(sh.arrays["token_parent"].tolist())
    tips = [i for i in range(len(world)) if i not in parents]
    grip = world[tips].reshape(-1, 3).mean(0)
    rng = np.random.default_rng(seed)
    from scipy.spatial.transform import Rotation
    R = Rotation.random(n, random_state=rng).as_matrix()
    roots = np.tile(np.eye(4), (n, 1, 1))
    roots[:, :3, :3] = R
    roots[:, :3, 3] = np.asarray(obj.attrs["centroid"]) - R @ grip
    return roots, np.tile(q, (n, 1))


def _any_hand_project(tmp_path: Path, hand_dirs: dict[str, Path]) -> Path:
    root = tmp_path / "anyhand"
    (root / "data" / "hands").mkdir(parents=True)
    (root / "data" / "objects" / "somo").mkdir(parents=True)
    shutil.copy(REPO / "params.yaml", root / "params.yaml")
    _short_protocol(root)
    for name, d in hand_dirs.items():
        os.symlink(d, root / "data" / "hands" / name)
    shutil.copytree(REPO / "data" / "objects" / "somo" / "box_8cm",
                    root / "data" / "objects" / "somo" / "box_8cm")
    return root


def _filter_every_hand(root: Path, monkeypatch, simulators: tuple[str, ...] = ("pybullet",)
                       ) -> None:
    monkeypatch.delenv("SOMO_ROOT", raising=False)
    monkeypatch.chdir(root)
    _ok(run("hands", "build", "--n-points", "64"))
    _ok(run("objects", "build", "--n-points", "4096"))
    store = root / "artifacts" / "hands.zarr"
    obj = read_object(root / "artifacts" / "objects.zarr", "somo+box_8cm")
    tables, metas = [], {}
    names = sorted(p.name for p in (root / "data" / "hands").iterdir())
    for i, name in enumerate(names):
        sh = read_hand(store, name)
        T, q = _front_of_palm_grasps(sh, obj, 2, seed=i)
        tables.append(grasp_table(name, "somo+box_8cm", T, q, source="test",
                                  source_format="synth", version="test"))
        metas[name] = hand_meta(sh)
    src = root / "every_hand.parquet"
    write_grasps(pa.concat_tables(tables), src, metas)
    for name, sim in ((n, s) for n in names for s in simulators):
        out = root / "artifacts" / "filter" / f"grasps.{name}.{sim}.parquet"
        r = run("filter", "--grasps", str(src), "--hand", name, "--workers", "2",
                "--simulator", sim, "--out", str(out))
        _ok(r)
        t = pq.read_table(out)
        assert t.column("simulator").to_pylist() == [simulator_name(sim)] * 2
        assert t.num_rows == 2 and set(t.column("hand").to_pylist()) == {name}
        assert t.column("sim_status").to_pylist() == ["ok", "ok"], \
            t.column("sim_message").to_pylist()
        assert all(np.isfinite(t.column("displacement").to_pylist()))
        q_set = np.array(t.column("q_settled").to_pylist())
        assert q_set.shape == (2, len(metas[name]["joint_names"]))
        assert np.isfinite(q_set).all()


@needs_shared
def test_every_shared_hand_runs(tmp_path, monkeypatch):
    hands = {p.name: p for p in sorted(SHARED_HANDS.iterdir()) if p.is_dir()}
    assert len(hands) >= 8
    _filter_every_hand(_any_hand_project(tmp_path, hands), monkeypatch)


def test_a_hand_never_seen_runs(tmp_path, monkeypatch):
    made = tmp_path / "made"
    a = write_hand(remove_finger(preset("four_finger"), 1, name="odd_three"), made / "odd_three")
    b = write_hand(change_phalanges(preset("three_finger"), 1, name="long_three"),
                   made / "long_three")
    _filter_every_hand(_any_hand_project(tmp_path, {"odd_three": a.parent,
                                                  "long_three": b.parent}),
                       monkeypatch, SIMULATORS)


@needs_shared
def test_every_shared_hand_runs_in_mujoco(tmp_path):
    """Every hand of ../shared loads into MuJoCo through its simulator URDF (meshes resolved,
    every canonical joint with an actuator) and a grasp — a 6 cm box where the fingers meet,
    half-closed start, closing target — runs to a finite result."""
    import mujoco
    import trimesh

    from pipeline.physics.mujoco_world import MujocoWorld

    box = trimesh.creation.box((0.06, 0.06, 0.06))
    body = object_body_parts(box.vertices, box.faces,
                             np.array([[0, 0], [len(box.vertices), len(box.faces)]]), 500.0)
    obj_file = write_parts_obj(body, tmp_path / "cache")
    hands = sorted(p for p in SHARED_HANDS.iterdir() if p.is_dir())
    assert len(hands) >= 8
    proto = Protocol(grasp_time=0.4, ramp=0.2, push_time=0.1)
    for d in hands:
        hand = load_hand(d)
        ph = physics_hand_urdf(hand, tmp_path / "cache")
        joints = [hand.robot.joint_map[n] for n in ph.joint_names]
        lo = np.clip([j.lower for j in joints], -np.pi, np.pi)
        hi = np.clip([j.upper for j in joints], -np.pi, np.pi)
        w = MujocoWorld(proto, ph, body, obj_file)
        try:
            m = w.model
            assert m.nu == len(ph.joint_names), d.name
            assert (m.actuator_forcerange[:, 1] > 0).all(), d.name
            # where the finger geoms are at mid-range: the box goes there
            w.data.qpos[w.q_adr] = 0.5 * (lo + hi)
            mujoco.mj_forward(m, w.data)
            moving = m.geom_bodyid[~w.is_object_geom] > 0
            centre = w.data.geom_xpos[~w.is_object_geom][moving].mean(0)
            pose = np.eye(4)
            pose[:3, 3] = centre
            r = w.test(lo + 0.25 * (hi - lo), lo + 0.75 * (hi - lo), pose)
        finally:
            w.close()
        assert np.isfinite(r.displacement) and np.isfinite(r.q_settled).all(), d.name
        assert r.q_settled.shape == (len(ph.joint_names),)
        assert np.isfinite(r.root_settled).all(), d.name


@pytest.mark.parametrize("simulator", SIMULATORS)
def test_early_exit_equals_full_simulation(in_project, simulator):
    """Stopping once the object is out of reach for good gives the full run's displacements."""
    ph, body, cache, outer, inner, T = jaw_world_inputs(
        in_project, [(0.0, 0.0), (Q_TOUCH, 0.10), (Q_HOLD, 0.0), (0.03, 0.0)])
    runs = {}
    for early in (False, True):
        w = make_world(simulator, Protocol(early_exit=early), ph, body,
                       write_parts_obj(body, cache))
        runs[early] = [w.test(outer[i], inner[i], np.linalg.inv(T[i])) for i in range(len(T))]
        w.close()
    exited = [r.exited_at is not None for r in runs[True]]
    assert exited[:2] == [True, True] and not exited[2]       # lost ones exit, the held one not
    for a, b in zip(runs[False], runs[True]):
        assert a.exited_at is None
        np.testing.assert_allclose(b.push_displacement, a.push_displacement, atol=1e-9)
        assert abs(a.displacement - b.displacement) < 1e-9
        assert abs(a.max_displacement - b.max_displacement) < 1e-9
        assert abs(a.drift - b.drift) < 1e-9


def _free_motion(files: list[Path], joint_names: tuple[str, ...], q0: np.ndarray,
                 target: np.ndarray, steps: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Joint values (J,) and link frames {link: (4, 4)} after ``steps`` steps of position
    control from ``q0`` to ``target``, the hand loaded as the bodies ``files``, no object."""
    import pybullet as p

    from pipeline.physics.stability import stdout_to_stderr
    with stdout_to_stderr():
        cid = p.connect(p.DIRECT)
    try:
        p.setGravity(0, 0, 0, physicsClientId=cid)
        p.setPhysicsEngineParameter(fixedTimeStep=0.01, numSubSteps=2, physicsClientId=cid)
        flags = p.URDF_USE_INERTIA_FROM_FILE | p.URDF_MERGE_FIXED_LINKS
        with stdout_to_stderr():
            bodies = [p.loadURDF(str(f), useFixedBase=True, flags=flags, physicsClientId=cid)
                      for f in files]
        index, links = {}, {}
        for b in bodies:
            for i in range(-1, p.getNumJoints(b, physicsClientId=cid)):   # no hand-hand contact
                p.setCollisionFilterGroupMask(b, i, 1, 2, physicsClientId=cid)
            for i in range(p.getNumJoints(b, physicsClientId=cid)):
                info = p.getJointInfo(b, i, physicsClientId=cid)
                index[info[1].decode()] = (b, i)
                links[info[12].decode()] = (b, i)
        for n, v in zip(joint_names, q0):
            b, i = index[n]
            p.changeDynamics(b, i, jointDamping=0.0, physicsClientId=cid)
            p.resetJointState(b, i, float(v), 0.0, physicsClientId=cid)
        for n, v in zip(joint_names, target):
            b, i = index[n]
            p.setJointMotorControl2(b, i, p.POSITION_CONTROL, targetPosition=float(v), force=1.0,
                                    positionGain=0.1, velocityGain=1.0, physicsClientId=cid)
        for _ in range(steps):
            p.stepSimulation(physicsClientId=cid)
        q = np.array([p.getJointState(*index[n], physicsClientId=cid)[0] for n in joint_names])
        frames = {}
        for name, (b, i) in links.items():
            pos, orn = p.getLinkState(b, i, physicsClientId=cid)[4:6]
            T = np.eye(4)
            T[:3, :3] = np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
            T[:3, 3] = pos
            frames[name] = T
        return q, frames
    finally:
        p.disconnect(cid)


def test_branch_bodies_move_like_the_whole_hand(tmp_path):
    """The hand simulated as one fixed-base body per branch of its root (the filter's speed-up)
    follows the same equations of motion as the whole hand in one body: after 2 s of position
    control from random joint values, every joint value and link frame agrees to 1e-9."""
    urdf = write_hand(preset("four_finger"), tmp_path / "four")
    hand = load_hand(urdf.parent)
    ph = physics_hand_urdf(hand, tmp_path / "cache")
    assert len(ph.bodies) >= 5                       # the palm + one body per finger
    rng = np.random.default_rng(0)
    lo = np.array([j.lower for j in (hand.robot.joint_map[n] for n in hand.joint_names)])
    hi = np.array([j.upper for j in (hand.robot.joint_map[n] for n in hand.joint_names)])
    q0, target = rng.uniform(lo, hi), rng.uniform(lo, hi)
    q_whole, f_whole = _free_motion([ph.urdf], ph.joint_names, q0, target, 200)
    q_split, f_split = _free_motion(list(ph.bodies), ph.joint_names, q0, target, 200)
    assert np.abs(q_whole - q0).max() > 0.1          # the joints did move
    np.testing.assert_allclose(q_split, q_whole, atol=1e-9)
    assert set(f_split) == set(f_whole)
    for name in f_whole:
        np.testing.assert_allclose(f_split[name], f_whole[name], atol=1e-9, err_msg=name)
