"""Benchmark: importing a 200,000-grasp CMap-style torch file, per layout.

    python bench/import.py [HAND_DIR] [--n 200000] [--variants cmap cmap-filtered multidex]
                           [--torch-load]

HAND_DIR defaults to ../shared/assets/hands/cmap_allegro. For each layout a child process writes
the file (joint values inside the hand's limits, random root rotations, 58 objects; for
``cmap`` a 2048-point contact map per row, 1.6 GB), then a fresh child imports it with
``pipeline.grasps.cmap_import.import_file``. Printed per layout: file size, import seconds (wall, inside the
child) and the child's peak resident memory (``ru_maxrss`` from ``os.wait4``: tracemalloc does
not see torch/numpy buffers), next to the peak of a child that only imports the modules.
``--torch-load`` also times plain ``torch.load(weights_only=True)`` of each file (what the
importer avoids). Prints figures; asserts nothing (targets: ≤ 10 s and ≤ 2 GB per layout on 2
cores).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

ROBOT = "allegro"  # the robot name written in the files (D(R,O)'s key), mapped to the hand
OBJECTS = [f"contactdb+{n}" for n in (
    "alarm_clock banana binoculars cell_phone cube_large cube_medium cube_small cylinder_large "
    "cylinder_small elephant flashlight hammer light_bulb mouse piggy_bank ps_controller "
    "pyramid_large pyramid_medium pyramid_small stanford_bunny stapler toothpaste torus_large "
    "torus_medium torus_small train apple camera cylinder_medium rubber_duck door_knob "
    "water_bottle").split()] + [f"ycb+{n}" for n in (
    "bleach_cleanser cracker_box foam_brick gelatin_box hammer lemon master_chef_can "
    "mini_soccer_ball mustard_bottle orange peach pitcher_base plum power_drill pudding_box "
    "rubiks_cube sponge strawberry sugar_box toy_airplane tuna_fish_can wood_block baseball pear "
    "potted_meat_can tomato_soup_can").split()]


# --------------------------------------------------------------------------- children


def generate(variant: str, path: Path, n: int, store: Path, hand: str) -> None:
    """Write an n-row file of ``variant`` for ``hand`` (q inside the limits)."""
    import numpy as np
    import torch
    from scipy.spatial.transform import Rotation

    from pipeline.hands.store import read_hand

    sh = read_hand(store, hand)
    lo, hi = sh.arrays["joint_lower"], sh.arrays["joint_upper"]
    rng = np.random.default_rng(0)
    joints = rng.uniform(lo, hi, size=(n, len(lo))).astype(np.float32)
    t = rng.normal(scale=0.1, size=(n, 3)).astype(np.float32)
    R = Rotation.random(n, random_state=1).as_matrix()
    if variant == "cmap-filtered":
        rot = Rotation.from_matrix(R).as_euler("XYZ").astype(np.float32)
    else:
        rot = np.concatenate([R[:, :, 0], R[:, :, 1]], axis=1).astype(np.float32)
    q = torch.from_numpy(np.concatenate([t, rot, joints], axis=1))
    obj = [OBJECTS[i % len(OBJECTS)] for i in range(n)]
    if variant == "cmap-filtered":
        # D(R,O) layout: each q is a row view of one (N, 6 + J) tensor per (robot, object)
        md = [None] * n
        for k in range(len(OBJECTS)):
            rows = list(range(k, n, len(OBJECTS)))
            block = q[rows].clone()
            for j, i in enumerate(rows):
                md[i] = (block[j], obj[i], ROBOT)
    elif variant == "multidex":
        md = [(q[i].clone(), obj[i], ROBOT) for i in range(n)]
    else:
        md = []
        for a in range(0, n, 8192):
            b = min(n, a + 8192)
            d = rng.uniform(0.0, 0.05, size=(b - a, 2048)).astype(np.float32)
            c = torch.from_numpy((2.0 - 2.0 / (1.0 + np.exp(-10.0 * np.sqrt(d))))
                                 .astype(np.float32)[..., None])
            md += [(c[i - a].clone(), q[i].clone(), obj[i], ROBOT) for i in range(a, b)]
    info = {ROBOT: {"robot_name": ROBOT, "num_total": n}}
    torch.save({"info": info, "metadata": md}, path)


def run_import(path: Path, store: Path, hand: str, project: Path) -> None:
    from pipeline.grasps.cmap_import import import_file

    t0 = time.perf_counter()
    rep = import_file(path, hands_store=store, hand_map={ROBOT: hand}, forced=None,
                      tolerance=1e-3, split=None, out=project / "out" / "grasps.parquet",
                      rejects=project / "out" / "rejects.parquet", project_root=project)
    secs = time.perf_counter() - t0
    print(json.dumps({"seconds": secs, "imported": rep.imported, "format": rep.layout.name,
                      "fast": rep.fast_reader, "rejected": sum(rep.rejected.values())}))


def run_torch_load(path: Path) -> None:
    import torch

    t0 = time.perf_counter()
    torch.load(path, weights_only=True)
    print(json.dumps({"seconds": time.perf_counter() - t0}))


def run_baseline() -> None:
    import pipeline.grasps.cmap_import  # noqa: F401  (the modules an import loads)
    print(json.dumps({"seconds": 0.0}))


def child(*args: str) -> tuple[dict, float]:
    """Run this script as a child with ``args``; (its JSON line, its peak RSS in GB)."""
    p = subprocess.Popen([sys.executable, __file__, *args], stdout=subprocess.PIPE, text=True)
    out = p.stdout.read() if p.stdout else ""
    _, status, usage = os.wait4(p.pid, 0)
    p.returncode = os.waitstatus_to_exitcode(status)
    if p.returncode != 0:
        raise SystemExit(f"child {args[0]} failed with exit code {p.returncode}")
    line = [ln for ln in out.splitlines() if ln.startswith("{")]
    return (json.loads(line[-1]) if line else {}), usage.ru_maxrss / 2**20  # KiB → GiB


# --------------------------------------------------------------------------- main


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1].startswith("--_"):
        cmd, args = sys.argv[1], sys.argv[2:]
        if cmd == "--_generate":
            generate(args[0], Path(args[1]), int(args[2]), Path(args[3]), args[4])
        elif cmd == "--_import":
            run_import(Path(args[0]), Path(args[1]), args[2], Path(args[3]))
        elif cmd == "--_torch_load":
            run_torch_load(Path(args[0]))
        elif cmd == "--_baseline":
            run_baseline()
        return
    ap = argparse.ArgumentParser()
    ap.add_argument("hand", nargs="?", default=str(ROOT.parent / "shared/assets/hands/"
                                                                 "cmap_allegro"))
    ap.add_argument("--n", type=int, default=200_000)
    ap.add_argument("--variants", nargs="+", default=["cmap", "cmap-filtered", "multidex"])
    ap.add_argument("--torch-load", action="store_true",
                    help="also time torch.load(weights_only=True) of each file")
    a = ap.parse_args()

    from pipeline.hands.model import load_hand
    from pipeline.hands.record import compute_hand_record
    from pipeline.hands.store import write_hands

    hand = load_hand(a.hand)
    with tempfile.TemporaryDirectory() as d:
        project = Path(d)
        store = project / "hands.zarr"
        write_hands([compute_hand_record(hand, n_points=16)], store, project / "hands.parquet",
                    project_root=project)
        _, base_gb = child("--_baseline")
        print(f"hand {hand.name} ({hand.n_joints} joints), {a.n} grasps per file, "
              f"{os.cpu_count()} CPUs; a child that only imports the modules peaks at "
              f"{base_gb:.2f} GiB")
        print(f"{'format':14s} {'file':>9s} {'import s':>9s} {'peak GiB':>8s} {'grasps':>8s}"
              + (f" {'torch.load s':>13s}" if a.torch_load else ""))
        for v in a.variants:
            f = project / f"{v}.pt"
            t = time.perf_counter()
            child("--_generate", v, str(f), str(a.n), str(store), hand.name)
            gen_s = time.perf_counter() - t
            res, gb = child("--_import", str(f), str(store), hand.name, str(project))
            line = (f"{v:14s} {f.stat().st_size / 2**20:7.0f}MB {res['seconds']:9.2f} "
                    f"{gb:8.2f} {res['imported']:8d}")
            if a.torch_load:
                tl, _ = child("--_torch_load", str(f))
                line += f" {tl['seconds']:13.1f}"
            print(line + ("" if res.get("fast") else "  (torch.load fallback)")
                  + f"   [generated in {gen_s:.0f} s]", flush=True)
            f.unlink()


if __name__ == "__main__":
    main()
