"""``somo-data filter``: the ``filter`` DVC stage — every grasp through the stability test
(protocol: :mod:`pipeline.physics.stability`, parameters ``filter.protocol`` in ``params.yaml``)
in pybullet or MuJoCo (``filter.simulator``, ``--simulator``), in local worker processes or as
Ray tasks (``filter.executor``, ``--executor``; the same output).

Reads a grasps Parquet, tests its (selected) rows with :func:`pipeline.physics.filter.filter_table`
— which resumes a killed run from the parts beside the output — and writes a grasps Parquet with
every selected input row kept and the filter columns added (``stable`` marks the dataset).
``somo-data filter-compare A B``: how two filter outputs of the same grasps agree, per hand
(:mod:`pipeline.physics.agreement`).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from pipeline.core.atomic import atomic_path
from pipeline.core.devices import default_workers
from pipeline.core.errors import InputError, ParamsError
from pipeline.core.executors import (
    ADDRESS_HELP,
    EXECUTORS,
    INSTALL_FIX,
    executor_choice,
)
from pipeline.core.params import config_from_params, option_or_param, param
from pipeline.core.paths import relative_to_root
from pipeline.physics.engines import SIMULATORS
from stages.common import context, echo, reports_errors, stderr_is_tty, user_path, warn

if TYPE_CHECKING:
    from pipeline.physics.runner import RowResult

@reports_errors
def filter_grasps(grasps: Annotated[Path | None, typer.Option(
                      help="grasps Parquet to test [params: filter.input]")] = None,
                  out: Annotated[Path | None, typer.Option(
                      help="output Parquet [params: filter.out; with --hand/--object/--limit "
                           "a suffixed name beside it]")] = None,
                  hand: Annotated[str | None, typer.Option(help="only this hand's grasps")]
                  = None,
                  object_id: Annotated[str | None, typer.Option(
                      "--object", help="only grasps of this object (<dataset>+<name>)")] = None,
                  limit: Annotated[int | None, typer.Option(
                      help="only the first N selected grasps")] = None,
                  workers: Annotated[int | None, typer.Option(
                      help="worker processes [params: filter.workers; 0 = every core]")] = None,
                  dataset_mode: Annotated[bool | None, typer.Option(
                      "--dataset-mode/--no-dataset-mode",
                      help="also require the object within max_drift of its start "
                           "[params: filter.dataset_mode]")] = None,
                  simulator: Annotated[str | None, typer.Option(
                      help=f"physics engine: {' | '.join(SIMULATORS)} "
                           "[params: filter.simulator]")] = None,
                  executor: Annotated[str | None, typer.Option(
                      help=f"where the work units run: {' | '.join(EXECUTORS)} (Ray tasks: "
                           f"{INSTALL_FIX}) [params: filter.executor]")] = None,
                  address: Annotated[str | None, typer.Option(help=ADDRESS_HELP)] = None,
                  ) -> None:
    """The filter stage (DVC): simulate every grasp (pybullet or MuJoCo) and mark the stable
    ones."""
    from tqdm import tqdm

    from pipeline.core.clock import process_tree_cpu, read_cost, write_cost
    from pipeline.grasps.store import read_grasps, write_grasps
    from pipeline.grasps.table import select_rows
    from pipeline.hands.store import require_hands
    from pipeline.objects.store import open_objects_store
    from pipeline.physics.filter import filter_table, finish
    from pipeline.physics.pair_assets import PhysicsAssets
    from pipeline.physics.stability import PUSH_ORDER, Protocol, simulator_name

    t0, c0 = time.perf_counter(), process_tree_cpu()
    root, params = context()
    src = user_path(grasps, root) if grasps is not None else param(params, "filter.input",
                                                                   Path, root=root)
    hands_store = param(params, "hands.store", Path, root=root)
    objects_store = param(params, "objects.store", Path, root=root)
    chunk = param(params, "filter.chunk", int, root=root)
    protocol = config_from_params(Protocol, params, "filter.protocol", root=root)
    n_workers = option_or_param(workers, params, "filter.workers", int, root=root)
    n_workers = n_workers if n_workers > 0 else default_workers()
    ds_mode = option_or_param(dataset_mode, params, "filter.dataset_mode", bool, root=root)
    engine = option_or_param(simulator, params, "filter.simulator", str, root=root)
    if engine not in SIMULATORS:
        where = "--simulator" if simulator is not None else "filter.simulator"
        raise ParamsError(f"{where} = {engine!r} is not a simulator",
                          path=None if simulator is not None else root / "params.yaml",
                          fix=f"choose one of {', '.join(SIMULATORS)}")
    where_executor, ray_address = executor_choice(executor, address, params, "filter.executor",
                                                  root=root)
    if limit is not None and limit < 1:
        raise ParamsError(f"--limit must be >= 1, got {limit}", fix="pass a positive --limit")
    if chunk < 1:
        raise ParamsError(f"filter.chunk must be >= 1, got {chunk}", path=root / "params.yaml",
                          fix="set a positive filter.chunk")

    table, meta = read_grasps(src, hands_store)
    require_hands([hand] if hand else None, hands_store)
    table = select_rows(table, hands=[hand] if hand else None,
                        objects=[object_id] if object_id else None, limit=limit, path=src)
    if out is not None:
        dst = user_path(out, root)
    else:
        dst = param(params, "filter.out", Path, root=root)
        suffix = "".join(f".{s}" for s in (hand, object_id, f"first{limit}" if limit else None)
                         if s)
        if suffix:
            dst = dst.with_name(dst.stem + suffix.replace("+", "_") + dst.suffix)
    missing = sorted(set(table.column("object").to_pylist())
                     - set(open_objects_store(objects_store)))
    if missing:
        raise InputError(f"object(s) {missing[:5]} of the grasps are not in the objects store "
                         f"{objects_store}", path=src,
                         fix="add their mesh folders to data/objects/ and run "
                             "`somo-data objects build`")

    assets = PhysicsAssets(hands_store, objects_store, param(params, "hands.dir", Path, root=root),
                           root, param(params, "filter.cache", Path, root=root),
                           param(params, "filter.hull_vertices", int, root=root))
    source = relative_to_root(src, root)       # the metadata names no machine's absolute path
    selection = {"hand": hand, "object": object_id, "limit": limit, "dataset_mode": ds_mode,
                 "source": source}
    bar = tqdm(unit="grasp", desc="filter", disable=not stderr_is_tty(), dynamic_ncols=True)

    def on_start(to_test: int, resumed: int, units_resumed: int) -> None:
        bar.total = to_test
        bar.refresh()
        if resumed:
            echo(f"resuming: {resumed} of {table.num_rows} grasps already tested "
                 f"({units_resumed} units)")

    def on_row(pair: tuple[str, str], grasp_id: str, res: RowResult) -> None:
        if res.status != "ok":
            warn(f"grasp row {res.row} ({grasp_id}, {pair[0]} on {pair[1]}): {res.status}: "
                 f"{res.message}")
        bar.update(1)

    run = filter_table(table, assets, protocol, out_path=dst, selection=selection, chunk=chunk,
                       workers=n_workers, dataset_mode=ds_mode, on_start=on_start, on_row=on_row,
                       simulator=engine, executor=where_executor, address=ray_address)
    bar.close()
    result = run.result
    extra = {k: v for k, v in meta.items() if k not in ("schema", "schema_version", "pose_repr",
                                                         "frames", "hands")}
    cpu = process_tree_cpu() - c0
    extra["filter"] = {"protocol": asdict(protocol), "protocol_hash": protocol.digest(engine),
                       "simulator": simulator_name(engine), "dataset_mode": ds_mode,
                       "push_order": list(PUSH_ORDER), "input": source, "selection": selection}
    write_grasps(result, dst, meta["hands"], extra=extra)
    # what this run cost (a resumed run counts only what it tested), beside what made the input
    write_cost(dst, {**read_cost(src),
                     "filter": {"cpu_seconds": round(cpu, 2), "tested": run.tested,
                                "wall_seconds": round(time.perf_counter() - t0, 2),
                                "executor": where_executor}})
    finish(dst)

    stable = result.column("stable").to_numpy(zero_copy_only=False)
    hand_col = result.column("hand").to_numpy(zero_copy_only=False)
    echo(f"filter ({simulator_name(engine)}): {result.num_rows} grasps → {dst}")
    for h in sorted(set(hand_col.tolist())):
        m = hand_col == h
        echo(f"  {h:<24} stable {int(stable[m].sum()):>6} / {int(m.sum()):<6} "
             f"({100 * stable[m].mean():.1f} %)")
    rate = run.tested / run.sim_seconds if run.sim_seconds > 0 and run.tested else 0.0
    ran_on = f"{n_workers} worker(s)" if where_executor == "local" else "on Ray"
    echo(f"  simulated {run.tested} grasps in {run.sim_seconds:.1f} s ({rate:.2f} grasps/s, "
         f"{ran_on}); setup {run.setup_seconds:.1f} s; total "
         f"{time.perf_counter() - t0:.1f} s; errors {run.counts['error']}, crashed "
         f"{run.counts['crashed']}")
    n_stable = int(stable.sum())
    echo(f"  throughput: {result.num_rows} grasps, {n_stable} stable "
         f"({100 * n_stable / max(result.num_rows, 1):.1f} %), {cpu:.1f} CPU-s this run on this "
         f"machine (workers included): {60 * n_stable / max(cpu, 1e-9):.1f} stable grasps per "
         "CPU-minute of the test")


@reports_errors
def compare_filters(a: Annotated[Path, typer.Argument(help="a filter output (e.g. pybullet)")],
                    b: Annotated[Path, typer.Argument(help="a filter output of the same grasps "
                                                           "(e.g. --simulator mujoco)")],
                    out: Annotated[Path | None, typer.Option(
                        help="also write the table as JSON here")] = None) -> None:
    """Do two filter outputs of the same grasps agree? Per hand: verdict agreement, Cohen's
    kappa, displacement rank correlation (grasps simulated ok in both)."""
    from pipeline.grasps.store import read_grasps
    from pipeline.physics.agreement import compare_verdicts

    root, _ = context()
    paths = [user_path(p, root) for p in (a, b)]
    (ta, _), (tb, _) = (read_grasps(p) for p in paths)
    for p, t in zip(paths, (ta, tb)):
        if "stable" not in t.column_names:
            raise InputError("not a filter output (no `stable` column)", path=p,
                             fix="run `somo-data filter` on it first")
    rows = compare_verdicts(ta, tb)
    engines = [sorted(set(t.column("simulator").to_pylist())) for t in (ta, tb)]
    echo(f"A: {paths[0].name} ({', '.join(engines[0])})   B: {paths[1].name} "
         f"({', '.join(engines[1])})")
    echo(f"  {'hand':<24} {'n':>5} {'stable A':>9} {'stable B':>9} {'A only':>7} {'B only':>7} "
         f"{'agree %':>8} {'kappa':>6} {'rank r':>7}")
    for r in rows:
        echo(f"  {r.hand:<24} {r.n:>5} {r.stable_a:>9} {r.stable_b:>9} {r.only_a:>7} "
             f"{r.only_b:>7} {100 * r.agreement:>8.1f} {r.kappa:>6.2f} {r.spearman:>7.2f}")
    if out is not None:
        dst = user_path(out, root)
        dst.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(dst) as tmp:
            tmp.write_text(json.dumps({"a": str(paths[0]), "b": str(paths[1]),
                                       "engines": engines,
                                       "hands": [r.as_dict() for r in rows]}, indent=2))
        echo(f"  wrote {dst}")
