"""``somo-data augment``: the ``augment`` DVC stage — grasps made by optimisation, for any hand.

From scratch (default): ``augment.per_object`` grasps of every hand in the hands store (or
``--hand``) on every object of the objects store (``augment.objects: all``; ``training``: all
but the evaluation objects of ``train.eval_objects``; or ``--object``), synthesised by
:func:`pipeline.synthesis.optimize.synthesize` (DexGraspNet/DFC energy, automatic contact
candidates; parameters ``augment.synthesis`` in ``params.yaml``). From seeds (``--from FILE``):
MultiDex-style growth — ``--copies`` perturbed, re-optimised copies of each seed grasp (the
stable rows of a filter output, or every row of a plain grasps file).

Output: one grasps Parquet (``schemas/grasps.py``) with the final energy terms as
``energy_*`` columns and ``source_format`` ``synth`` / ``augment``. Deterministic for a seed:
each (hand, object) pair draws from its own generator (:mod:`pipeline.synthesis.pairs`).
Finished pairs are kept as parts beside the output (``.<out name>.parts/``): a killed run,
rerun, resumes them and writes the same file as an uninterrupted run. The pairs run in local
worker processes or as Ray tasks (``augment.executor``, ``--executor``; the same output).
The DVC pipeline runs the output through ``filter``; the dataset is the stable subset.

``somo-data grow`` (the ``grow`` DVC stage) is the growth from seeds with the pipeline's own
seeds: every stable grasp of the filter output (``grow.seeds``) perturbed ``grow.copies`` times
and re-optimised on a shorter, cooler schedule (``augment.synthesis.seed_*``) into ``grow.out``
— MultiDex-style growth; the ``filter-grow`` stage tests those grasps and ``train`` reads the
union of both filter outputs. Seeds near a stable grasp land near one far more often than
from-scratch starts do: once the first stable grasps exist, the cheapest way to more.
"""

from __future__ import annotations

import time
from dataclasses import fields
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from pipeline.core.devices import default_workers, pick_device
from pipeline.core.errors import InputError, ParamsError
from pipeline.core.executors import (
    ADDRESS_HELP,
    EXECUTORS,
    INSTALL_FIX,
    executor_choice,
)
from pipeline.core.params import config_from_params, option_or_param, param
from pipeline.core.provenance import package_version
from stages.common import context, echo, reports_errors, stderr_is_tty, user_path

if TYPE_CHECKING:
    from pipeline.synthesis.pairs import PairResult


@reports_errors
def augment(hand: Annotated[list[str] | None, typer.Option(
                help="only these hands (repeatable) [default: every hand in the store]")] = None,
            object_id: Annotated[list[str] | None, typer.Option(
                "--object", help="only these objects (repeatable)")] = None,
            per_object: Annotated[int | None, typer.Option(
                help="grasps per (hand, object) from scratch [params: augment.per_object]")]
            = None,
            from_file: Annotated[Path | None, typer.Option(
                "--from", help="seed grasps (a filter output: its stable rows)")] = None,
            copies: Annotated[int | None, typer.Option(
                help="perturbed copies per seed grasp with --from [params: augment.copies]")]
            = None,
            out: Annotated[Path | None, typer.Option(
                help="output grasps Parquet [params: augment.out]")] = None,
            seed: Annotated[int | None, typer.Option(help="[params: seed]")] = None,
            workers: Annotated[int | None, typer.Option(
                help="processes, one (hand, object) pair each at a time "
                     "[params: augment.workers; 0 = every core; CUDA: 1]")] = None,
            device: Annotated[str | None, typer.Option(
                help="auto | cpu | cuda [params: augment.device]")] = None,
            executor: Annotated[str | None, typer.Option(
                help=f"where the pairs run: {' | '.join(EXECUTORS)} (Ray tasks: "
                     f"{INSTALL_FIX}) [params: augment.executor]")] = None,
            address: Annotated[str | None, typer.Option(help=ADDRESS_HELP)] = None,
            ) -> None:
    """The augment stage (DVC): synthesise grasps (or grow a seed set) by energy optimisation."""
    run_augment(hand=hand, object_id=object_id, per_object=per_object, from_file=from_file,
                copies=copies, out=out, seed=seed, workers=workers, device=device,
                executor=executor, address=address)


def run_augment(*, hand: list[str] | None, object_id: list[str] | None, per_object: int | None,
                from_file: Path | None, copies: int | None, out: Path | None, seed: int | None,
                workers: int | None, device: str | None, executor: str | None,
                address: str | None, copies_by_hand: dict[str, int] | None = None) -> None:
    """The augment command's work (also the grow command's): ``copies_by_hand`` gives a hand's
    seeds their own number of copies (from seeds only; others get ``copies``)."""
    import numpy as np
    import pyarrow as pa
    from tqdm import tqdm

    from pipeline.core.clock import process_tree_cpu, write_cost
    from pipeline.grasps.store import read_grasps, write_grasps
    from pipeline.grasps.table import grasp_table, hand_meta, select_rows
    from pipeline.hands.store import read_hand, require_hands
    from pipeline.objects.store import require_objects
    from pipeline.store.resume_parts import ResumeFolder, parts_folder
    from pipeline.synthesis.optimize import SynthesisConfig
    from pipeline.synthesis.pairs import (
        PairTask,
        energy_columns,
        pair_seed,
        pairs_key,
        run_pairs,
        seed_grasps,
        seeds_by_pair,
    )

    t0, c0 = time.perf_counter(), process_tree_cpu()
    root, params = context()
    hands_store = param(params, "hands.store", Path, root=root)
    objects_store = param(params, "objects.store", Path, root=root)
    dst = user_path(out, root) if out is not None else param(params, "augment.out", Path,
                                                             root=root)
    seed_ = option_or_param(seed, params, "seed", int, root=root)
    cfg = config_from_params(SynthesisConfig, params, "augment.synthesis", root=root)
    dev = pick_device(device or param(params, "augment.device", str, root=root))
    n_workers = option_or_param(workers, params, "augment.workers", int, root=root)
    n_workers = n_workers if n_workers > 0 else default_workers()
    where_executor, ray_address = executor_choice(executor, address, params, "augment.executor",
                                                  root=root)
    hand_names = require_hands(hand, hands_store)
    object_names = require_objects(object_id, objects_store)

    jobs: list[tuple[str, str, Any]] = []   # (hand, object, None | (root_pose, q))
    seed_ids: dict[tuple[str, str], list[str]] = {}
    if from_file is not None:
        m = option_or_param(copies, params, "augment.copies", int, root=root)
        if m < 1:
            raise ParamsError(f"--copies must be >= 1, got {m}", fix="pass a positive --copies")
        src = user_path(from_file, root)
        table, _ = read_grasps(src, hands_store)
        seeds = select_rows(seed_grasps(table, src), hands=hand, objects=object_id, path=src)
        missing = sorted(set(seeds.column("object").to_pylist()) - set(object_names))
        if missing:
            raise InputError(f"seed object(s) {missing[:5]} are not in the objects store",
                             path=src, fix="add them to data/objects/ and rerun objects build")
        grouped = seeds_by_pair(seeds)
        jobs = [(h, o, arrays) for h, o, arrays, _ in grouped]
        seed_ids = {(h, o): ids for h, o, _, ids in grouped}
        fmt, n_per, label = "augment", m, f"{m} copies per seed"
    else:
        n_per = option_or_param(per_object, params, "augment.per_object", int, root=root)
        if n_per < 1:
            raise ParamsError(f"--per-object must be >= 1, got {n_per}",
                              fix="pass a positive --per-object")
        chosen = object_id or _objects_of_choice(params, root, object_names)
        jobs = [(h, o, None) for h in hand or hand_names for o in chosen]
        fmt, label = "synth", f"{n_per} per (hand, object)"

    total = sum((copies_by_hand or {}).get(j[0], n_per) * len(j[2][1]) if j[2] is not None
                else n_per for j in jobs)
    on_ray = " (Ray tasks)" if where_executor == "ray" else ""
    echo(f"augment: {len(jobs)} (hand, object) pairs, {label}, {total} grasps on {dev}{on_ray}")
    bar = tqdm(total=total, unit="grasp", desc="augment", disable=not stderr_is_tty(),
               dynamic_ncols=True)
    per_hand: dict[str, list[float]] = {}

    def done(r: PairResult) -> None:
        per_hand.setdefault(r.hand, []).append(r.seconds)
        bar.update(len(r.result.q))
        bar.set_postfix_str(f"{r.hand} × {r.object_id}: "
                            f"{len(r.result.q) / max(r.seconds, 1e-9):.1f} grasps/s")

    def n_of(h: str) -> int:
        return (copies_by_hand or {}).get(h, n_per) if seeds_arr_mode else n_per

    seeds_arr_mode = from_file is not None
    tasks = [PairTask(str(hands_store), str(objects_store), h, o, n_of(h), cfg,
                      pair_seed(seed_, h, o), str(dev), seeds_arr) for h, o, seeds_arr in jobs]
    n_workers = 1 if dev.type == "cuda" else min(n_workers, len(tasks))
    parts = ResumeFolder(parts_folder(dst), pairs_key(tasks),
                         {"out": dst.name, "pairs": len(tasks), "mode": fmt})
    if parts.units():
        echo(f"resuming: {len(parts.units())} of {len(tasks)} pairs from an earlier run "
             f"({parts.folder.name})")
    results = run_pairs(tasks, n_workers, done, parts=parts, executor=where_executor,
                        address=ray_address)
    bar.close()
    version = package_version("augment/1")
    metas = {r.hand: hand_meta(read_hand(hands_store, r.hand)) for r in results}
    def extra(r: PairResult) -> dict:
        cols = energy_columns(r.result.energy)
        if seed_ids:                         # grown: which stable grasp each copy came from
            ids = np.asarray(seed_ids[(r.hand, r.object_id)], dtype=object)
            cols["seed_grasp_id"] = ids[np.asarray(r.result.seed_index, np.int64)].tolist()
        return cols

    table = pa.concat_tables([
        grasp_table(r.hand, r.object_id, r.result.root_pose, r.result.q,
                    source=f"augment:{fmt}", source_format=fmt, version=version,
                    extra=extra(r)) for r in results])
    cpu = process_tree_cpu() - c0
    pair_cpu = float(np.nansum([r.cpu_seconds for r in results]))
    info = {"augment": {"mode": fmt, "seed": seed_, "n": n_per, "device": str(dev),
                        "synthesis": {f.name: getattr(cfg, f.name) for f in fields(cfg)},
                        "from": str(from_file) if from_file else None}}
    write_grasps(table, dst, metas, extra=info)
    write_cost(dst, {"augment": {"cpu_seconds": round(cpu, 2),
                                 "pair_cpu_seconds": round(pair_cpu, 2),
                                 "wall_seconds": round(time.perf_counter() - t0, 2)}})
    ResumeFolder.remove(parts.folder)
    e = {c: table.column(c).to_numpy() for c in table.column_names if c.startswith("energy_")}
    echo(f"  wrote {table.num_rows} grasps → {dst}")
    for h, times in per_hand.items():
        n_h = int(np.sum(table.column("hand").to_numpy(zero_copy_only=False) == h))
        echo(f"  {h:<24} {n_h:>6} grasps in {sum(times):6.1f} s "
             f"({n_h / max(sum(times), 1e-9):6.1f} grasps/s)")
    if e:
        echo("  median energies: " + ", ".join(f"{k[7:]} {np.median(v):.4g}"
                                                for k, v in e.items()))
    n = table.num_rows
    echo(f"  throughput: {n} grasps, {cpu:.1f} CPU-s this run on this machine (workers "
         f"included; the pairs' own {pair_cpu:.1f}): {pair_cpu / max(n, 1):.3f} CPU-s per grasp, "
         f"{60 * n / max(pair_cpu, 1e-9):.0f} grasps per CPU-minute; "
         f"{time.perf_counter() - t0:.1f} s wall")


@reports_errors
def grow(seeds: Annotated[Path | None, typer.Option(
             help="a filter output whose stable rows are the seeds [params: grow.seeds]")] = None,
         copies: Annotated[int | None, typer.Option(
             help="perturbed, re-optimised copies per seed [params: grow.copies]")] = None,
         out: Annotated[Path | None, typer.Option(
             help="output grasps Parquet [params: grow.out]")] = None,
         workers: Annotated[int | None, typer.Option(
             help="processes, one (hand, object) pair each at a time "
                  "[params: augment.workers; 0 = every core]")] = None,
         executor: Annotated[str | None, typer.Option(
             help=f"where the pairs run: {' | '.join(EXECUTORS)} (Ray tasks: {INSTALL_FIX}) "
                  "[params: augment.executor]")] = None,
         address: Annotated[str | None, typer.Option(help=ADDRESS_HELP)] = None,
         ) -> None:
    """The grow stage (DVC): perturbed, re-optimised copies of every stable grasp.

    With ``grow.target_per_hand`` > 0 a hand with few stable seeds gets more copies of each:
    ``ceil((target − seeds) / (seeds · grow.expected_yield))``, between ``grow.copies`` and
    ``grow.max_copies`` — the budget goes where the stable grasps are missing.
    """
    import math

    from pipeline.grasps.store import read_grasps
    from pipeline.synthesis.pairs import seed_grasps

    root, params = context()
    src = user_path(seeds, root) if seeds is not None else param(params, "grow.seeds", Path,
                                                                 root=root)
    dst = user_path(out, root) if out is not None else param(params, "grow.out", Path, root=root)
    m = option_or_param(copies, params, "grow.copies", int, root=root)
    target = param(params, "grow.target_per_hand", int, root=root)
    top = param(params, "grow.max_copies", int, root=root)
    expected = param(params, "grow.expected_yield", float, root=root)
    if m < 1 or top < m or target < 0 or not 0 < expected <= 1:
        raise ParamsError(f"grow: copies {m}, max_copies {top}, target_per_hand {target}, "
                          f"expected_yield {expected}", path=root / "params.yaml",
                          fix="1 <= copies <= max_copies, target_per_hand >= 0, "
                              "0 < expected_yield <= 1")
    per_hand = None
    if target and copies is None:
        hands = seed_grasps(read_grasps(src)[0], src).column("hand").to_pylist()
        per_hand = {}
        for h in sorted(set(hands)):
            k = hands.count(h)
            need = math.ceil(max(target - k, 0) / (k * expected))
            per_hand[h] = min(max(m, need), top)
        echo("grow: copies per seed " + ", ".join(f"{h} {c} ({hands.count(h)} seeds)"
                                                  for h, c in per_hand.items()))
    run_augment(hand=None, object_id=None, per_object=None, from_file=src, copies=m, out=dst,
                seed=None, workers=workers, device=None, executor=executor, address=address,
                copies_by_hand=per_hand)


def _objects_of_choice(params: dict, root: Path, object_names: list[str]) -> list[str]:
    """The objects ``augment.objects`` names: ``all`` (every object of the store) or
    ``training`` (every object but the evaluation objects of ``train.eval_objects`` /
    ``train.split_file``, whose grasps no model trains on)."""
    choice = param(params, "augment.objects", str, root=root)
    if choice == "all":
        return object_names
    if choice != "training":
        raise ParamsError(f"augment.objects must be 'all' or 'training', got {choice!r}",
                          fix="set augment.objects: all | training in params.yaml")
    from pipeline.grasps.splits import split_of_params
    return list(split_of_params(params, root, object_names).train)
