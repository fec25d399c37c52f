"""Stability tests per second (``somo-data filter``, default protocol) on 2 cores.

For the ``allegro`` and ``shadow`` hands of ../shared/assets/hands on a fixed grasp set —
grasps synthesised once by the augment library (seed 0, ``N_PER_OBJECT`` per object on 5 objects
of ../shared/assets/objects) and kept in .cache/bench/filter/ — runs the real CLI (the
installed ``somo-data`` script) with 2 workers and with 1 and prints tests/s of the simulation
phase, wall time of the whole command and the stable fraction; then the same grasps in this
process without workers, the reference for how fast the machine is at that moment (a shared
VM's speed drifts).

``--simulator both`` runs every measurement in pybullet and in MuJoCo, one after the other on
the same grasps, and prints them side by side with the ratio MuJoCo / pybullet of tests/s and
how often the two engines' verdicts (``stable``) agree.

    python bench/filter.py [N_PER_OBJECT] [--simulator pybullet|mujoco|both] [--workers 2,1]
"""

from __future__ import annotations

import argparse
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


def filtered_path(proj: Path, grasps: Path, workers: int, simulator: str) -> Path:
    return proj / f"filtered_{grasps.stem}_{workers}_{simulator}.parquet"


def somo_data() -> list[str]:
    """The command users run: the installed ``somo-data`` console script beside this Python
    (its spawned workers re-run that script first, see stages/launcher.py), else the same entry
    point through ``python -c``."""
    script = Path(sys.executable).with_name("somo-data")
    if script.is_file():
        return [str(script)]
    return [sys.executable, "-c", "from stages.launcher import main; main()"]


def run_filter(proj: Path, grasps: Path, workers: int, simulator: str = "pybullet"
               ) -> tuple[float, float, str]:
    env = {k: v for k, v in os.environ.items() if k != "SOMO_ROOT"}
    out = filtered_path(proj, grasps, workers, simulator)
    t = time.perf_counter()
    r = subprocess.run([*somo_data(), "filter",
                        "--grasps", str(grasps), "--out", str(out), "--workers", str(workers),
                        "--simulator", simulator],
                       cwd=proj, env=env, capture_output=True, text=True, check=True)
    wall = time.perf_counter() - t
    rate = float(re.search(r"\(([\d.]+) grasps/s", r.stdout).group(1))
    stable = re.search(r"stable\s+(\d+)\s*/\s*(\d+)", r.stdout)
    return rate, wall, f"{stable.group(1)}/{stable.group(2)}"


def one_process_rate(proj: Path, grasps: Path, simulator: str = "pybullet") -> float:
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
        n, busy = _simulate(assets, hand, sh, closer, table, T, objs, proto, simulator)
    finally:
        restore_native_output(saved)
    return n / busy


def _simulate(assets, hand, sh, closer, table, T, objs, proto, simulator
              ) -> tuple[int, float]:
    import numpy as np
    import pyarrow as pa

    from pipeline.grasps.table import q_matrix
    from pipeline.physics.closing_targets import grasp_targets
    from pipeline.physics.stability import make_world

    n, busy = 0, 0.0
    for oid in sorted(set(objs.tolist())):
        idx = np.flatnonzero(objs == oid)
        _, _, outer, inner = grasp_targets(
            closer, sh, assets.object(oid), q_matrix(table.take(pa.array(idx))), T[idx],
            min_cos=proto.closing_min_cos, open_fraction=proto.open_fraction,
            squeeze_fraction=proto.squeeze_fraction)
        pair = assets.pair(hand, oid)
        world = make_world(simulator, proto, pair.hand, pair.object_body, pair.object_file)
        for i in range(len(idx)):
            t = time.perf_counter()
            world.test(outer[i], inner[i], np.linalg.inv(T[idx[i]]))
            busy += time.perf_counter() - t
            n += 1
        world.close()
    return n, busy


def agreement(a: Path, b: Path) -> str:
    """How many grasps the two filtered files give the same ``stable`` verdict, and the split
    of the others (stable in a only / in b only)."""
    import numpy as np
    import pyarrow.parquet as pq

    sa = np.array(pq.read_table(a, columns=["stable"]).column("stable").to_pylist())
    sb = np.array(pq.read_table(b, columns=["stable"]).column("stable").to_pylist())
    return (f"{int((sa == sb).sum())}/{len(sa)} agree ({int((sa & ~sb).sum())} stable in "
            f"pybullet only, {int((~sa & sb).sum())} in mujoco only)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("n", nargs="?", type=int, default=20, help="grasps per object")
    ap.add_argument("--simulator", choices=("pybullet", "mujoco", "both"), default="pybullet")
    ap.add_argument("--workers", default="2,1", help="worker counts of the CLI runs")
    ap.add_argument("--hands", default=",".join(HANDS))
    args = ap.parse_args()
    n = args.n
    sims = ("pybullet", "mujoco") if args.simulator == "both" else (args.simulator,)
    workers = [int(w) for w in args.workers.split(",") if w]
    hands = args.hands.split(",")
    proj = bench_project("filter", HANDS, OBJECTS)
    print(f"cores available: {len(os.sched_getaffinity(0))}; grasps per hand: {5 * n} "
          f"({n} per object on {len(OBJECTS)} objects)")
    head = "".join(f" | {s[:8]:>8s} tests/s {'wall s':>7s} {'stable':>8s}" for s in sims)
    print(f"{'hand':10s} {'workers':>7s}{head}" + ("  mujoco/pybullet" if len(sims) == 2 else ""))
    for hand in hands:
        g = grasp_set(proj, hand, n)
        for w in workers:
            res = {s: run_filter(proj, g, w, s) for s in sims}
            cells = "".join(f" | {r[0]:16.2f} {r[1]:7.1f} {r[2]:>8s}" for r in res.values())
            ratio = f"  {res['mujoco'][0] / res['pybullet'][0]:15.2f}x" if len(sims) == 2 \
                else ""
            print(f"{hand:10s} {w:7d}{cells}{ratio}", flush=True)
        ref = {s: one_process_rate(proj, g, s) for s in sims}
        cells = "".join(f" | {r:16.2f} {'':7s} {'':>8s}" for r in ref.values())
        ratio = f"  {ref['mujoco'] / ref['pybullet']:15.2f}x" if len(sims) == 2 else ""
        print(f"{hand:10s} {'none':>7s}{cells}{ratio}   (one process, simulation only: the "
              "machine's speed now)", flush=True)
        if len(sims) == 2 and workers:
            print(f"{hand:10s} verdicts: " + agreement(
                filtered_path(proj, g, workers[-1], "pybullet"),
                filtered_path(proj, g, workers[-1], "mujoco")), flush=True)


if __name__ == "__main__":
    main()
