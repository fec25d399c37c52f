"""Each stage's wall time and peak memory on a dense hand + dense object against light ones.

Two throw-away projects, the same in all but mesh density: the generated three-finger hand and a
torus object — light (the generator's meshes: 1,688 vertices in all; a 1,536-face torus) or
dense (palm and first finger link at 255k vertices each, 510k in all; a 312k-vertex torus; the
fixtures of tests/dense_assets.py). Each runs ``hands build``, ``objects build``, ``prior``,
``augment``, ``filter`` (pybullet, then MuJoCo), ``embed``, ``train``, ``sample``, ``evaluate``
and ``report`` through the installed ``somo-data`` script at the test sizes (tests/somo_project's
parameters; a tiny random encoder) and prints per stage: seconds of wall clock and the peak
resident memory of the stage's process tree (``wait4``'s ``ru_maxrss``: the largest of the
process and the children it waited for; the projects are built in a child process, so the
bench's own memory is not in it).

    python bench/dense_meshes.py [--keep DIR]
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

STAGES = [("hands build", ["hands", "build", "--n-points", "128"]),
          ("objects build", ["objects", "build", "--n-points", "8192"]),
          ("prior", ["prior"]), ("augment", ["augment"]), ("filter pybullet", ["filter"]),
          ("filter mujoco", ["filter", "--simulator", "mujoco", "--out",
                             "artifacts/filter/mujoco.parquet"]),
          ("embed", ["embed"]), ("train", ["train"]), ("sample", ["sample"]),
          ("evaluate", ["evaluate"]), ("report", ["report"])]


def _project(root: Path, dense: bool) -> None:
    import torch
    import trimesh
    import yaml
    from dense_assets import write_dense_hand, write_dense_object
    from somo_project import somo_params

    from pipeline.hands.generator import preset, write_hand
    from pipeline.shape.checkpoint import save_checkpoint
    from pipeline.shape.encoder import ShapeVAE
    from pipeline.shape.encoder import preset as encoder_preset

    hand_dir, obj_dir = root / "data" / "hands" / "hand", root / "data" / "objects" / "scan" / "torus"
    if dense:
        write_dense_hand(hand_dir, name="hand")
        write_dense_object(obj_dir)
    else:
        import dataclasses
        write_hand(dataclasses.replace(preset("three_finger"), name="hand"), hand_dir)
        obj_dir.mkdir(parents=True)
        trimesh.creation.torus(major_radius=0.03, minor_radius=0.012).export(obj_dir / "torus.ply")
    shutil.copytree(ROOT / "data" / "objects" / "somo" / "box_4cm",
                    root / "data" / "objects" / "somo" / "box_4cm")
    p = somo_params()
    p["train"].update(eval_objects=["scan+torus"], annotation_free=[])
    p["evaluate"].update(noprior_checkpoint="", synthesis=False)
    (root / "params.yaml").write_text(yaml.safe_dump(p))
    torch.manual_seed(0)
    save_checkpoint(root / "artifacts" / "encoder" / "encoder.safetensors",
                    ShapeVAE(encoder_preset("tiny"), decoder=False), encoder_only=True)


def _run(cmd: list[str], cwd: Path) -> tuple[float, float]:
    """(seconds, peak RSS in MiB) of one ``somo-data`` command; exits on failure."""
    beside = Path(sys.executable).with_name("somo-data")      # the running venv's script first
    exe = str(beside) if beside.exists() else shutil.which("somo-data") or "somo-data"
    with tempfile.TemporaryFile("w+") as log:                  # no pipe to fill while we wait
        t0 = time.perf_counter()
        proc = subprocess.Popen([exe, *cmd], cwd=cwd, stdout=subprocess.DEVNULL, stderr=log,
                                text=True)
        _, status, usage = os.wait4(proc.pid, 0)
        dt = time.perf_counter() - t0
        log.seek(0)
        err = log.read()
    if os.waitstatus_to_exitcode(status) != 0:
        sys.exit(f"somo-data {' '.join(cmd)} failed in {cwd}:\n{err[-2000:]}")
    return dt, usage.ru_maxrss / 1024


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--keep", type=Path, help="build the projects here and keep them")
    ap.add_argument("--build", type=Path, help=argparse.SUPPRESS)     # internal: one project
    ap.add_argument("--dense", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.build is not None:
        _project(a.build, a.dense)
        return
    base = a.keep or Path(tempfile.mkdtemp(prefix="bench-dense-"))
    rows: dict[str, dict[str, tuple[float, float]]] = {}
    try:
        for name, dense in (("light", False), ("dense", True)):
            proj = base / name
            if proj.exists():
                shutil.rmtree(proj)
            # built in a child process: Linux counts the RSS a process had before exec in
            # the ru_maxrss of what it runs, so this process stays small (stdlib only) and each
            # stage's peak is the stage's own
            subprocess.run([sys.executable, __file__, "--build", str(proj),
                            *(["--dense"] if dense else [])], check=True)
            rows[name] = {}
            for label, cmd in STAGES:
                rows[name][label] = _run(cmd, proj)
                print(f"  {name:5s} {label:22s} {rows[name][label][0]:7.1f} s "
                      f"{rows[name][label][1]:7.0f} MiB", flush=True)
    finally:
        if a.keep is None:
            shutil.rmtree(base, ignore_errors=True)
    print(f"\n{'stage':22s} {'light s':>8s} {'dense s':>8s} {'light MiB':>10s} {'dense MiB':>10s}")
    for label in rows["light"]:
        (ls, lm), (ds, dm) = rows["light"][label], rows["dense"][label]
        print(f"{label:22s} {ls:8.1f} {ds:8.1f} {lm:10.0f} {dm:10.0f}")
    print(f"{'total':22s} {sum(v[0] for v in rows['light'].values()):8.1f} "
          f"{sum(v[0] for v in rows['dense'].values()):8.1f}")


if __name__ == "__main__":
    main()
