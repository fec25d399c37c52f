"""Stability tests per second (``somo-data filter``, default protocol) on 2 cores.

For the ``allegro`` and ``shadow`` hands of ../shared/assets/hands on a fixed grasp set —
grasps synthesised once by the augment library (seed 0, ``N_PER_OBJECT`` per object on 5 objects
of ../shared/assets/objects) and kept in .cache/bench/filter/ — runs the real CLI with 2
workers and with 1 and prints tests/s of the simulation phase, wall time of the whole command
and the stable fraction; then the same grasps in this process without workers, the reference
for how fast the machine is at that moment (a shared VM's speed drifts).

    python bench/filter.py [N_PER_OBJECT]
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from bench_project import bench_project  # noqa: E402

HANDS = ["allegro", "shadow"]
OBJECTS = ["contactdb/cube_medium", "contactdb/cylinder_small", "ycb/banana",
           "ycb/tennis_ball", "ycb/mustard_bottle"]


def grasp_set(proj: Path, hand: str, n_per_object: int) -> Path:
    """The fixed grasp set of ``hand``: synthesised once (seed 0), then reused."""
    import numpy as np
    import pyarrow as pa

    from pipeline.grasps.store import write_grasps
    from pipeline.grasps.table import grasp_table, hand_meta
    from pipeline.hands.kinematics import HandKinematics
    from pipeline.hands.store import read_hand
    from pipeline.objects.store import open_objects_store, read_object
    from pipeline.synthesis.optimize import SynthesisConfig, synthesize

    out = proj / f"grasps_{hand}_{n_per_object}.parquet"
    if out.is_file():
        return out
    sh = read_hand(proj / "artifacts" / "hands.zarr", hand)
    kin = HandKinematics(sh.kinematic_spec())
    tables = []
    for i, oid in enumerate(open_objects_store(proj / "artifacts" / "objects.zarr")):
        obj = read_object(proj / "artifacts" / "objects.zarr", oid)
        r = synthesize(kin, sh, obj, n_per_object, SynthesisConfig(), seed=i)
        tables.append(grasp_table(hand, oid, r.root_pose, r.q, source="bench",
                                  source_format="synth", version="bench"))
    write_grasps(pa.concat_tables(tables), out, {hand: hand_meta(sh)})
    del np
    return out


def run_filter(proj: Path, grasps: Path, workers: int) -> tuple[float, float, str]:
    env = {k: v for k, v in os.environ.items() if k != "SOMO_ROOT"}
    out = proj / f"filtered_{grasps.stem}_{workers}.parquet"
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", "from stages.cli import app; app()", "filter",
                        "--grasps", str(grasps), "--out", str(out), "--workers", str(workers)],
                       cwd=proj, env=env, capture_output=True, text=True, check=True)
    wall = time.perf_counter() - t
    rate = float(re.search(r"\(([\d.]+) grasps/s", r.stdout).group(1))
    stable = re.search(r"stable\s+(\d+)\s*/\s*(\d+)", r.stdout)
    return rate, wall, f"{stable.group(1)}/{stable.group(2)}"


def one_process_rate(proj: Path, grasps: Path) -> float:
    """Tests/s of the same grasps simulated in this process, no workers: the reference for the
    machine's speed at the time (this VM's drifts by up to 1.7x within an hour)."""
    import pyarrow.parquet as pq

    from pipeline.grasps.table import pose_matrices
    from pipeline.physics.closing_targets import hand_closer
    from pipeline.physics.pair_assets import PhysicsAssets
    from pipeline.physics.runner import redirect_native_output, restore_native_output
    from pipeline.physics.stability import Protocol

    table = pq.read_table(grasps)
    hand = table.column("hand")[0].as_py()
    stores = proj / "artifacts"
    assets = PhysicsAssets(stores / "hands.zarr", stores / "objects.zarr", proj / "data" / "hands",
                           proj, proj / ".cache" / "physics")
    sh = assets.hand(hand)
    closer, T = hand_closer(sh), pose_matrices(table)
    objs = table.column("object").to_numpy(zero_copy_only=False)
    proto = Protocol()
    sys.stdout.flush()
    saved = redirect_native_output(os.devnull)     # pybullet's URDF parse chatter
    try:
        n, busy = _simulate(assets, hand, sh, closer, table, T, objs, proto)
    finally:
        restore_native_output(saved)
    return n / busy


def _simulate(assets, hand, sh, closer, table, T, objs, proto) -> tuple[int, float]:
    import numpy as np
    import pyarrow as pa

    from pipeline.grasps.table import q_matrix
    from pipeline.physics.closing_targets import grasp_targets
    from pipeline.physics.stability import StabilityWorld

    n, busy = 0, 0.0
    for oid in sorted(set(objs.tolist())):
        idx = np.flatnonzero(objs == oid)
        _, _, outer, inner = grasp_targets(
            closer, sh, assets.object(oid), q_matrix(table.take(pa.array(idx))), T[idx],
            min_cos=proto.closing_min_cos, open_fraction=proto.open_fraction,
            squeeze_fraction=proto.squeeze_fraction)
        pair = assets.pair(hand, oid)
        world = StabilityWorld(proto, pair.hand, pair.object_body, pair.object_file)
        for i in range(len(idx)):
            t = time.perf_counter()
            world.test(outer[i], inner[i], np.linalg.inv(T[idx[i]]))
            busy += time.perf_counter() - t
            n += 1
        world.close()
    return n, busy


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 20
    proj = bench_project("filter", HANDS, OBJECTS)
    print(f"cores available: {len(os.sched_getaffinity(0))}; grasps per hand: {5 * n} "
          f"({n} per object on {len(OBJECTS)} objects)")
    print(f"{'hand':10s} {'workers':>7s} {'tests/s':>8s} {'wall s':>7s} {'stable':>8s}")
    for hand in HANDS:
        g = grasp_set(proj, hand, n)
        for w in (2, 1):
            rate, wall, stable = run_filter(proj, g, w)
            print(f"{hand:10s} {w:7d} {rate:8.2f} {wall:7.1f} {stable:>8s}", flush=True)
        ref = one_process_rate(proj, g)
        print(f"{hand:10s} {'none':>7s} {ref:8.2f}   (one process, simulation only: the "
              "machine's speed now)", flush=True)


if __name__ == "__main__":
    main()
