"""Grasp synthesis + stability filter: throughput and yield, against batch size and steps.

For hands of ../shared/assets/hands (default: allegro, barrett, shadow) on objects of
../shared/assets/objects: synthesise grasps with the ``augment`` library (the real CLI,
``--per-object B``, every core) and test them with the ``filter`` (the real CLI, default
protocol, every core), then print per hand and per setting

- CPU-seconds per synthesised grasp (the pairs' own thread time: what the optimiser costs),
- the filter's CPU-seconds per test (the command's, worker processes included),
- yield (stable / synthesised) and stable grasps per CPU-minute (synthesis + test),
- the diversity of the stable grasps (SOMO's Div., rad).

Two sweeps: the batch per (hand, object) pair at the default optimiser steps (``--batch``,
default 4,16,64,256) and the optimiser steps at one batch (``--steps``, default 50,100,200;
``--steps-batch``, default 64). CPU time, not wall time, is the figure: the machine's other
load changes wall time, much less the CPU time a run needs.

    python bench/augment.py [--hands allegro,barrett,shadow] [--objects 3]
                            [--batch 4,16,64,256] [--steps 50,100,200] [--steps-batch 64]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from bench_project import bench_project  # noqa: E402

OBJECTS = ["contactdb/cube_medium", "contactdb/cylinder_small", "ycb/banana",
           "ycb/tennis_ball", "ycb/mustard_bottle"]


def _cli(proj: Path, *args: str) -> str:
    env = {k: v for k, v in os.environ.items() if k != "SOMO_ROOT"}
    r = subprocess.run([sys.executable, "-c", "from stages.cli import app; app()", *args],
                       cwd=proj, env=env, capture_output=True, text=True)
    if r.returncode:
        sys.exit(r.stderr)
    return r.stdout


def measure(proj: Path, hand: str, batch: int, steps: int | None) -> dict:
    """One setting: synthesise ``batch`` grasps per pair of ``hand`` (``steps`` optimiser
    steps, None = the default), test them; the figures."""
    tag = f"{hand}_b{batch}_s{steps or 'default'}"
    synth, filt = proj / f"bench_{tag}.parquet", proj / f"bench_{tag}_filtered.parquet"
    if steps is not None:
        text = (proj / "params.yaml").read_text()
        (proj / "params.yaml").write_text(text.replace("synthesis: {}",
                                                       f"synthesis: {{n_steps: {steps}}}"))
    try:
        _cli(proj, "augment", "--hand", hand, "--per-object", str(batch), "--out", str(synth))
    finally:
        if steps is not None:
            (proj / "params.yaml").write_text(text)
    _cli(proj, "filter", "--grasps", str(synth), "--out", str(filt))
    from pipeline.core.clock import read_cost
    from pipeline.grasps.store import read_grasps
    t, _ = read_grasps(filt)
    cost = read_cost(filt)                              # augment's record carried by filter's
    stable = np.asarray(t.column("stable").to_pylist())
    n = len(stable)
    pair_cpu = cost["augment"]["pair_cpu_seconds"]
    filt_cpu = cost["filter"]["cpu_seconds"]
    from pipeline.grasps.diversity import diversity
    from pipeline.hands.store import read_hand
    a = read_hand(proj / "artifacts" / "hands.zarr", hand).attrs
    dof = [list(a["joint_names"]).index(d) for d in a["dof_names"]]
    q = np.array(t.column("q").to_pylist())[stable]
    div = diversity(q, list(a["joint_types"]), dof)[0]
    return {"hand": hand, "batch": batch, "steps": steps, "grasps": n, "stable": int(stable.sum()),
            "synth_cpu_per_grasp": pair_cpu / n, "filter_cpu_per_test": filt_cpu / n,
            "yield": stable.mean(), "stable_per_cpu_min": 60 * stable.sum() /
            (pair_cpu + filt_cpu), "diversity": div}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hands", default="allegro,barrett,shadow")
    ap.add_argument("--objects", type=int, default=3, help="the first N of the bench objects")
    ap.add_argument("--batch", default="4,16,64,256")
    ap.add_argument("--steps", default="50,100,200")
    ap.add_argument("--steps-batch", type=int, default=64)
    a = ap.parse_args()
    hands = a.hands.split(",")
    proj = bench_project("augment", hands, OBJECTS[:a.objects])
    rows = []
    for h in hands:
        for b in [int(x) for x in a.batch.split(",") if x]:
            rows.append(measure(proj, h, b, None))
            print(json.dumps(rows[-1]), flush=True)
        for s in [int(x) for x in a.steps.split(",") if x]:
            rows.append(measure(proj, h, a.steps_batch, s))
            print(json.dumps(rows[-1]), flush=True)
    print(f"\n{a.objects} objects, {os.cpu_count()} cores; CPU-s, not wall")
    print(f"{'hand':<10} {'batch':>5} {'steps':>5} {'grasps':>6} {'synth CPU-s/g':>13} "
          f"{'test CPU-s':>10} {'yield %':>7} {'stable/CPU-min':>14} {'Div.':>6}")
    for r in rows:
        print(f"{r['hand']:<10} {r['batch']:>5} {r['steps'] or 'dflt':>5} {r['grasps']:>6} "
              f"{r['synth_cpu_per_grasp']:>13.3f} {r['filter_cpu_per_test']:>10.3f} "
              f"{100 * r['yield']:>7.1f} {r['stable_per_cpu_min']:>14.1f} {r['diversity']:>6.3f}")


if __name__ == "__main__":
    main()
