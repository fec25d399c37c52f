"""Build every object of ../shared/assets/objects (or a given folder of <dataset>/<name>/) with the
default parameters and print, per object: faces, watertight as loaded / after repair, convex
parts, mass and seconds; then totals. Convex decompositions are cached in .cache/decomposition.

    python bench/objects.py [OBJECTS_DIR]
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline.objects.folder import discover_objects  # noqa: E402
from pipeline.objects.record import compute_object_record  # noqa: E402
from pipeline.objects.store import open_objects_store, write_objects  # noqa: E402


def main() -> None:
    d = Path(sys.argv[1]) if len(sys.argv) > 1 else ROOT.parent / "shared/assets/objects"
    srcs = discover_objects(d)
    recs, t_all = [], time.perf_counter()
    print(f"{'object':32s} {'faces':>7s} {'input':>10s} {'used':>10s} {'parts':>5s} "
          f"{'mass g':>8s} {'s':>6s}")
    for s in srcs:
        t = time.perf_counter()
        r = compute_object_record(s, cache_dir=ROOT / ".cache" / "decomposition")
        recs.append(r)
        used = "watertight" if r.mesh.watertight else "open"
        print(f"{s.object_id:32s} {len(r.mesh.mesh.faces):7d} "
              f"{'watertight' if r.mesh.watertight_input else 'open':>10s} "
              f"{used + ('*' if r.mesh.repaired else ''):>10s} {r.parts.n_parts:5d} "
              f"{r.mass * 1e3:8.1f} {time.perf_counter() - t:6.1f}", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        write_objects(recs, Path(tmp) / "o.zarr", Path(tmp) / "o.parquet", project_root=ROOT)
        n = len(open_objects_store(Path(tmp) / "o.zarr"))
    open_ = [r.source.object_id for r in recs if not r.mesh.watertight]
    print(f"{n} objects built in {time.perf_counter() - t_all:.1f} s; "
          f"{sum(r.mesh.repaired for r in recs)} repaired to watertight (*), "
          f"{len(open_)} still open: {', '.join(open_) or '-'}")


if __name__ == "__main__":
    main()
