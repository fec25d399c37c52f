"""Grasp synthesis + stability filter throughput and yield (issue: data growth).

For the Allegro hand of ../shared/assets/hands on 5 objects of ../shared/assets/objects:
synthesise ``N`` grasps per object with the default ``augment`` configuration (the real CLI),
filter them with the default protocol (the real CLI, every core), and print

- synthesised grasps per CPU-minute (the augment command's CPU time, all threads),
- the filter pass rate (yield = stable / synthesised),
- stable grasps per CPU-minute (augment + filter CPU time, worker processes included),
- the same per wall-clock minute on this machine, and the diversity of the stable grasps
  (mean over joints of the per-joint std of q, rad — the paper's metric without the root).

    python bench/augment.py [N_PER_OBJECT] [HAND]
"""

from __future__ import annotations

import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

from bench_project import bench_project  # noqa: E402
from filter import HANDS, OBJECTS  # noqa: E402


def _cpu_children() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _cli(proj: Path, *args: str) -> tuple[float, float, str]:
    env = {k: v for k, v in os.environ.items() if k != "SOMO_ROOT"}
    c0, t0 = _cpu_children(), time.perf_counter()
    r = subprocess.run([sys.executable, "-c", "from stages.cli import app; app()", *args],
                       cwd=proj, env=env, capture_output=True, text=True)
    if r.returncode:
        sys.exit(r.stderr)
    return _cpu_children() - c0, time.perf_counter() - t0, r.stdout


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 40
    hand = sys.argv[2] if len(sys.argv) > 2 else "allegro"
    proj = bench_project("filter", HANDS, OBJECTS)
    synth = proj / f"synth_{hand}_{n}.parquet"
    filt = proj / f"synth_{hand}_{n}_filtered.parquet"
    cpu_a, wall_a, out_a = _cli(proj, "augment", "--hand", hand, "--per-object", str(n),
                                "--out", str(synth))
    cpu_f, wall_f, out_f = _cli(proj, "filter", "--grasps", str(synth), "--out", str(filt))
    t = pq.read_table(filt)
    stable = np.asarray(t.column("stable").to_pylist())
    total = len(stable)
    q = np.array(t.column("q").to_pylist())[stable]
    div = float(q.std(axis=0).mean()) if len(q) > 1 else float("nan")
    print(out_a.strip())
    print(out_f.strip())
    print(f"\n{hand}: {total} grasps on {len(OBJECTS)} objects ({n} each), "
          f"{os.cpu_count()} cores")
    print(f"  synthesis      {cpu_a:7.1f} CPU s  {wall_a:6.1f} wall s  "
          f"{total / cpu_a * 60:8.1f} grasps / CPU-min")
    print(f"  filter         {cpu_f:7.1f} CPU s  {wall_f:6.1f} wall s  "
          f"{total / cpu_f * 60:8.1f} tests / CPU-min")
    print(f"  yield          {stable.sum()} / {total} = {100 * stable.mean():.1f} %")
    print(f"  stable grasps  {stable.sum() / (cpu_a + cpu_f) * 60:8.1f} / CPU-min, "
          f"{stable.sum() / (wall_a + wall_f) * 60:8.1f} / wall-min")
    print(f"  diversity      {div:.3f} rad (mean per-joint std of q over stable grasps)")
    obj = np.asarray(t.column("object").to_pylist())
    for o in sorted(set(obj.tolist())):
        m = obj == o
        print(f"    {o:28s} {stable[m].sum():4d} / {m.sum():4d}")


if __name__ == "__main__":
    main()
