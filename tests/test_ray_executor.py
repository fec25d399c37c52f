"""The Ray executor of ``filter`` and ``augment`` (``--executor ray``): the same work units as the
local pool, simulated / synthesised by Ray tasks, results collected in the driver — so the output
file is byte for byte the local pool's; a SIGKILLed driver (that had started its own local Ray
instance) leaves no Ray process behind and its rerun, on a running cluster, resumes from the
parts to the same file; a Ray worker process killed mid-unit has its task re-executed, and the
run ends with every row ``ok`` and equal to the reference.

One local Ray instance (2 CPUs) serves the module; the in-process CLI runs use it (a session that
is already initialised is reused, never shut down by the run), the subprocess runs reach it with
``--address``. Small real inputs: the generated parallel-jaw gripper on a 4 cm box with a short
protocol (as tests/test_filter.py), a short synthesis schedule (as tests/test_augment.py).
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from dataclasses import asdict
from pathlib import Path

import pytest

ray = pytest.importorskip("ray", reason="the Ray executor needs ray: pip install -e \".[ray]\"")

import numpy as np
import pyarrow.parquet as pq
from cli import assert_ok, in_project
from processes import children, cli_process, wait_gone
from stage_project import REPO, build_project

from pipeline.core.errors import InputError
from pipeline.grasps.store import write_grasps
from pipeline.grasps.table import grasp_table, hand_meta
from pipeline.hands.store import read_hand
from pipeline.physics import ray_units
from pipeline.physics.bodies import PhysicsHand
from pipeline.physics.runner import PairAssets, Unit
from pipeline.physics.stability import SIMULATORS, Protocol
from pipeline.synthesis.optimize import SynthesisConfig
from pipeline.synthesis.pairs import PairTask, run_pairs

JAW, THREE = "gen_parallel_jaw", "gen_three_finger"
BOX = "somo+box_4cm"
ROOT_T = np.array([0.0, 0.0, -0.075])       # the box between the jaw's pads (tests/test_filter.py)
TASK_TITLE = b"ray::simulate_unit"          # a Ray worker's process title while it runs a unit
AGENTS = (b"ray::DashboardAgent", b"ray::RuntimeEnvAgent")


@pytest.fixture(scope="module")
def cluster():
    """A local Ray instance for the module: its address (what ``--address`` takes)."""
    assert not ray.is_initialized()
    ray.init(num_cpus=2, log_to_driver=False, include_dashboard=False)
    try:
        yield ray.get_runtime_context().gcs_address
    finally:
        ray.shutdown()


@pytest.fixture(scope="module")
def project(tmp_path_factory) -> Path:
    """Jaw + three-finger hands, 4 cm box + 8 cm sphere; short protocol, units of 3 grasps,
    short synthesis schedule."""
    text = (REPO / "params.yaml").read_text()
    text = text.replace("grasp_time: 1.0 ", "grasp_time: 0.5 ").replace(
        "push_time: 1.0 ", "push_time: 0.25").replace("chunk: 32 ", "chunk: 3  ")
    start = text.index("  synthesis:")
    end = text.index("\n", start) + 1
    text = text[:start] + "  synthesis:\n    batch_size: 16\n    n_steps: 40\n" + text[end:]
    return build_project(tmp_path_factory.mktemp("ray") / "proj", params=text,
                         hands=[JAW, THREE], objects=["somo/box_4cm", "somo/sphere_8cm"])


def jaw_grasps(project: Path, name: str, n: int) -> Path:
    """``n`` jaw grasps of the box, pads 0–1.6 cm short of its faces, up to ±4 mm off centre."""
    rng = np.random.default_rng(n)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, 3] = ROOT_T
    T[:, 0, 3] += rng.uniform(-0.004, 0.004, n)
    q = np.repeat(rng.uniform(0.004, 0.02, n)[:, None], 2, axis=1)
    path = project / name
    write_grasps(grasp_table(JAW, BOX, T, q, source="test", source_format="synth",
                             version="test"), path,
                 {JAW: hand_meta(read_hand(project / "artifacts" / "hands.zarr", JAW))})
    return path


def descendants(pid: int) -> list[int]:
    """Every process below ``pid``."""
    out, todo = [], children(pid)
    while todo:
        k = todo.pop()
        out.append(k)
        todo += children(k)
    return out


def same_file(a: Path, b: Path) -> None:
    """Equal tables column by column and schema metadata, and equal bytes."""
    ta, tb = pq.read_table(a), pq.read_table(b)
    assert ta.column_names == tb.column_names
    for c in ta.column_names:
        assert ta.column(c).to_pylist() == tb.column(c).to_pylist(), c
    ma, mb = (json.loads(t.schema.metadata[b"somo"]) for t in (ta, tb))
    assert ma == mb, [(k, ma.get(k), mb.get(k)) for k in ma if ma.get(k) != mb.get(k)]
    assert ta.schema.metadata == tb.schema.metadata
    assert a.read_bytes() == b.read_bytes()


def local_reference(project: Path, src: Path, out: str, *args: str) -> Path:
    assert_ok(in_project(project, "filter", "--grasps", src, "--out", out, "--workers", "2",
                         *args))
    return project / out


@pytest.mark.parametrize("simulator", SIMULATORS)
def test_filter_on_ray_writes_the_local_pools_file(cluster, project, simulator):
    src = jaw_grasps(project, "a.parquet", 9)                       # 3 units of 3
    sim = ("--simulator", simulator)
    ref = local_reference(project, src, f"a_{simulator}_local.parquet", *sim)
    out = assert_ok(in_project(project, "filter", "--grasps", src, "--out",
                               f"a_{simulator}_ray.parquet", "--executor", "ray", *sim))
    assert "on Ray" in out
    same_file(ref, project / f"a_{simulator}_ray.parquet")
    t = pq.read_table(ref)
    assert t.column("sim_status").to_pylist() == ["ok"] * 9
    assert 0 < sum(t.column("stable").to_pylist()) < 9               # both verdicts occur
    assert not (project / f".a_{simulator}_ray.parquet.parts").exists()


def test_augment_on_ray_writes_the_local_pools_file(cluster, project):
    args = ("augment", "--per-object", "2", "--workers", "2")       # 2 hands x 2 objects
    assert_ok(in_project(project, *args, "--out", "g_local.parquet"))
    out = assert_ok(in_project(project, *args, "--out", "g_ray.parquet", "--executor", "ray"))
    assert "Ray tasks" in out
    same_file(project / "g_local.parquet", project / "g_ray.parquet")
    assert pq.read_table(project / "g_ray.parquet").num_rows == 8


def test_killed_driver_leaves_nothing_and_rerun_on_a_cluster_resumes(cluster, project):
    src = jaw_grasps(project, "k.parquet", 18)                      # 6 units of 3
    ref = local_reference(project, src, "k_local.parquet")
    parts = project / ".k_ray.parquet.parts"
    # the driver starts its own local Ray instance (2 CPUs) ...
    p = cli_process(project, "filter", "--grasps", src, "--out", "k_ray.parquet", "--executor",
                    "ray", "--address", "local", "--workers", "2")
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and not list(parts.glob("unit-*.parquet")):
        assert p.poll() is None, p.communicate()
        time.sleep(0.02)
    kids = descendants(p.pid)                   # its GCS, raylet, agents, workers
    p.send_signal(signal.SIGKILL)
    p.wait()
    n_parts = len(list(parts.glob("unit-*.parquet")))
    assert 1 <= n_parts < 6, n_parts                                # killed mid-run
    assert not (project / "k_ray.parquet").exists()
    # ... which goes with it: GCS, raylet and workers at once. (Ray's dashboard and runtime-env
    # agents first wait out Ray's GCS reconnect timeout: measured, they exit after ~60 s, idle;
    # not waited for here)
    agents = [k for k in kids if _title(k).startswith(AGENTS)]
    core = [k for k in kids if k not in agents]
    assert core and not wait_gone(core, 10.0), "Ray processes outlived their killed driver"
    # the rerun joins the running cluster and resumes
    again = cli_process(project, "filter", "--grasps", src, "--out", "k_ray.parquet",
                        "--executor", "ray", "--address", cluster)
    out, err = again.communicate(timeout=300)
    assert again.returncode == 0, err
    assert f"resuming: {3 * n_parts} of 18 grasps already tested ({n_parts} units)" in out
    same_file(ref, project / "k_ray.parquet")
    assert not parts.exists()


def _title(pid: int) -> bytes:
    """A process's title (what ps shows; b"" when it is gone)."""
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return b""


def _unit_workers() -> list[int]:
    """Ray worker processes running a unit now (by their process title)."""
    return [int(d.name) for d in Path("/proc").iterdir()
            if d.name.isdigit() and _title(int(d.name)).startswith(TASK_TITLE)]


@pytest.mark.parametrize("retries", [None, 0])
def test_a_lost_worker_has_its_unit_run_again(cluster, project, retries, monkeypatch):
    """Ray re-executes the task of a unit whose worker process was killed (``max_retries``);
    with no retries left, the unit is split into one task per grasp, which run them again."""
    if retries is not None:
        monkeypatch.setattr(ray_units, "MAX_RETRIES", retries)
    src = jaw_grasps(project, "w.parquet", 12)                      # 4 units of 3
    ref = local_reference(project, src, "w_local.parquet")
    result = {}
    run = threading.Thread(target=lambda: result.setdefault("r", in_project(
        project, "filter", "--grasps", src, "--out", "w_ray.parquet", "--executor", "ray")))
    run.start()
    killed = None
    deadline = time.monotonic() + 120
    while killed is None and run.is_alive() and time.monotonic() < deadline:
        busy = _unit_workers()
        if busy:
            killed = busy[0]
            os.kill(killed, signal.SIGKILL)
        time.sleep(0.01)
    run.join(300)
    assert killed is not None, "no Ray worker was seen running a unit"
    out = assert_ok(result["r"])
    assert "errors 0, crashed 0" in out
    t = pq.read_table(project / "w_ray.parquet")
    assert t.column("sim_status").to_pylist() == ["ok"] * 12
    same_file(ref, project / "w_ray.parquet")


def test_a_node_without_the_inputs_stops_the_run_with_one_error(cluster, tmp_path):
    """Tasks read their inputs by path: a node that does not see them (here: files that do not
    exist) stops the run with an InputError naming the file, not with error rows."""
    gone = tmp_path / "not-shared"
    assets = PairAssets(PhysicsHand(gone / "hand.urdf", ("j",), 0.1), None, gone / "box.obj")
    n = 2

    def prepare(u: Unit) -> Unit:
        return Unit(u.uid, u.pair, u.rows, np.zeros((n, 1)), np.zeros((n, 1)),
                    np.tile(np.eye(4), (n, 1, 1)))

    with pytest.raises(InputError, match=r"does not see .*hand\.urdf.*shared filesystem"):
        ray_units.run_units_ray([Unit(0, ("h", "o"), np.arange(n))], {("h", "o"): assets},
                                asdict(Protocol()), prepare=prepare,
                                on_row=lambda uid, r: None, on_unit=lambda uid: None)
    task = PairTask(str(gone / "hands.zarr"), str(gone / "objects.zarr"), "h", "o", 1,
                    SynthesisConfig(), 0, "cpu")
    with pytest.raises(InputError, match=r"does not see .*hands\.zarr"):
        run_pairs([task], 1, executor="ray")
