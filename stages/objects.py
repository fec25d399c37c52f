"""``somo-data objects …``: build the objects store (the ``objects`` DVC stage), generate the
default objects, list objects."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from pipeline.core.errors import InputError, ParamsError
from pipeline.core.params import option_or_param, param, resolve_path
from stages.common import context, echo, reports_errors, stderr_is_tty, user_path, warn

app = typer.Typer(no_args_is_help=True, help="Objects: build the objects store, generate the "
                                             "default objects, list.")

DirOpt = Annotated[Optional[Path], typer.Option("--dir",
                                                help="objects folder [params: objects.dir]")]


@app.command("list")
@reports_errors
def list_objects(objects_dir: DirOpt = None) -> None:
    """List object folders (<dataset>/<name>/) and the mesh each uses."""
    from pipeline.objects.folder import discover_objects

    root, params = context()
    for src in discover_objects(resolve_path(objects_dir, params, "objects.dir", root)):
        echo(f"{src.object_id:32s} {src.mesh_ref}  scale {src.scale[0]:g}")


@app.command("build")
@reports_errors
def build(objects_dir: DirOpt = None,
          out: Annotated[Optional[Path], typer.Option(help="[params: objects.store]")] = None,
          manifest: Annotated[Optional[Path], typer.Option(
              help="[params: objects.manifest]")] = None,
          n_points: Annotated[Optional[int], typer.Option(
              help="surface samples per object [params: objects.n_points]")] = None,
          density: Annotated[Optional[float], typer.Option(
              help="kg/m³ [params: objects.density]")] = None,
          seed: Annotated[Optional[int], typer.Option(help="[params: seed]")] = None,
          workers: Annotated[Optional[int], typer.Option(
              help="processes, one object each at a time [params: objects.workers; 0 = every "
                   "core]")] = None,
          ) -> None:
    """The objects stage (DVC): every object → surface sample, SDF grid, mass, convex parts
    (one object per worker process at a time; the output does not depend on the workers)."""
    from functools import partial

    from tqdm import tqdm

    from pipeline.core.devices import default_workers
    from pipeline.core.process_pool import ordered_map
    from pipeline.objects.decomposition import METHODS, DecompositionParams
    from pipeline.objects.folder import discover_objects
    from pipeline.objects.record import compute_object_record
    from pipeline.objects.store import write_objects

    root, params = context()
    d = resolve_path(objects_dir, params, "objects.dir", root)
    store = resolve_path(out, params, "objects.store", root)
    man = resolve_path(manifest, params, "objects.manifest", root)
    cache = param(params, "objects.cache", Path, root=root)
    n = option_or_param(n_points, params, "objects.n_points", int, root=root)
    dens = option_or_param(density, params, "objects.density", float, root=root)
    s = option_or_param(seed, params, "seed", int, root=root)
    method = param(params, "objects.decomposition.method", str, root=root)
    if method not in METHODS:
        raise ParamsError(f"objects.decomposition.method {method!r} unknown",
                          path=root / "params.yaml", fix=f"use one of {METHODS}")
    if n < 1 or dens <= 0:
        raise ParamsError("n_points must be >= 1 and density > 0", fix="pass positive values")
    dp = DecompositionParams(
        method=method,
        threshold=param(params, "objects.decomposition.threshold", float, root=root),
        max_parts=param(params, "objects.decomposition.max_parts", int, root=root),
        preprocess_resolution=param(params, "objects.decomposition.preprocess_resolution", int,
                                    root=root),
        mcts_iterations=param(params, "objects.decomposition.mcts_iterations", int, root=root),
        mcts_depth=param(params, "objects.decomposition.mcts_depth", int, root=root),
        max_input_faces=param(params, "objects.decomposition.max_input_faces", int, root=root),
        seed=s)
    if dp.max_input_faces < 4:
        raise ParamsError(f"objects.decomposition.max_input_faces {dp.max_input_faces} is below 4",
                          path=root / "params.yaml", fix="use a face budget such as 20000")
    sources = discover_objects(d)
    if not sources:
        raise InputError("no object folder (<dataset>/<name>/ with a mesh) here", path=d,
                         fix="add objects or run `somo-data objects generate`")
    w = option_or_param(workers, params, "objects.workers", int, root=root)
    if w < 0:
        raise ParamsError(f"objects.workers {w} is negative", path=root / "params.yaml",
                          fix="0 = every core, else the number of processes")
    job = partial(compute_object_record, n_points=n, seed=s, density=dens,
                  sdf_resolution=param(params, "objects.sdf_resolution", int, root=root),
                  sdf_margin=param(params, "objects.sdf_margin", float, root=root),
                  decomposition=dp, cache_dir=cache)
    with tqdm(total=len(sources), desc="objects", unit="object", leave=False,
              disable=not stderr_is_tty()) as bar:
        records = ordered_map(job, sources, w or default_workers(),
                              on_result=lambda i, r: bar.update(1))
    write_objects(records, store, man, project_root=root)
    echo(f"objects: {len(records)} objects → {store}")
    for r in records:
        state = ("watertight" if r.mesh.watertight_input else
                 "repaired to watertight" if r.mesh.repaired else "NOT watertight")
        echo(f"  {r.source.object_id:32s} {state:24s} {len(r.mesh.mesh.faces):7d} faces  "
             f"mass {r.mass * 1000:8.1f} g  {r.parts.n_parts:2d} convex parts"
             f"{' (cached)' if r.parts_cached else ''}")
        if not r.mesh.watertight:
            warn(f"{r.source.object_id}: mesh is not watertight and the cheap repair did not "
                 "close it; volume/mass use its convex hull and the SDF sign uses normals")


@app.command("generate")
@reports_errors
def generate(out: Annotated[Path, typer.Option(help="dataset folder to write into")]
             = Path("data/objects/somo"),
             overwrite: Annotated[bool, typer.Option(help="replace existing meshes")] = False
             ) -> None:
    """Write the project's procedural default objects (boxes, cylinders, spheres, tori,
    pyramids at 4/8/12 cm, a mug, a bottle) as STL folders."""
    from pipeline.objects.generator import default_objects, write_object

    root, _ = context()
    target = user_path(out, root)
    for name, make in default_objects().items():
        f = target / name
        if (f / f"{name}.stl").exists() and not overwrite:
            echo(f"kept {f} (exists; --overwrite to replace)")
            continue
        echo(f"wrote {write_object(make(), f)}")
