"""``somo-data evaluate``: the ``evaluate`` DVC stage — the paper's tables on held-out objects.

For every hand × evaluation object (the checkpoint's held-out objects — never a training object,
unless ``--allow-train-objects``), ``evaluate.n`` grasps under each condition
(:mod:`pipeline.evaluation.run`): the model on full clouds over the guidance sweep, on one-side
partial clouds, the no-prior ablation model on the annotation-free hands, and the project's
grasp synthesis as the non-learned baseline; every grasp through the stability test in
evaluation mode. Writes to ``evaluate.dir``: ``pairs.parquet`` (one row per hand × object |
``all`` × condition), ``grasps/<condition>.parquet`` (the tested grasps), ``metrics.json``
(``dvc metrics``: deterministic for a checkpoint and seed — no timings), ``timings.json``
(seconds per grasp, stage times, device), ``success.csv`` and ``guidance.csv`` (``dvc plots``).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from pipeline.core.atomic import atomic_path
from pipeline.core.devices import default_workers
from pipeline.core.errors import InputError, ParamsError
from pipeline.core.params import config_from_params, option_or_param, param
from pipeline.core.paths import relative_to_root
from pipeline.physics.engines import SIMULATORS
from stages.common import context, echo, reports_errors, user_path, warn

if TYPE_CHECKING:
    from pipeline.evaluation.run import Row


def _summary(rows: list[Row], key: str) -> dict[str, dict]:
    """Per hand (object ``all``) figures of one condition, without timings."""
    out = {}
    for r in rows:
        if r.key == key and r.object_id == "all":
            m = r.metrics.to_dict()
            m.pop("seconds_per_grasp")
            m.pop("cpu_seconds_per_grasp")
            out[r.hand] = {k: (None if isinstance(v, float) and math.isnan(v) else v)
                           for k, v in m.items()}
            out[r.hand]["annotation_free"] = r.annotation_free
    return out


def _write_json(path: Path, data: dict) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(data, indent=2, sort_keys=True, allow_nan=False) + "\n")


@reports_errors
def evaluate_model(
        hand: Annotated[list[str] | None, typer.Option(
            help="only these hands (repeatable) [default: every hand in the store]")] = None,
        object_id: Annotated[list[str] | None, typer.Option(
            "--object", help="these objects (repeatable) [default: the checkpoint's evaluation "
                             "objects]")] = None,
        n: Annotated[int | None, typer.Option(help="grasps per hand × object × condition "
                                                   "[params: evaluate.n]")] = None,
        guidance: Annotated[list[float] | None, typer.Option(
            help="guidance scales of the sweep (repeatable) [params: evaluate.guidance]")]
        = None,
        partial: Annotated[bool | None, typer.Option(
            "--partial/--no-partial", help="also on one-side partial clouds "
                                           "[params: evaluate.partial_view >= 0]")] = None,
        checkpoint: Annotated[Path | None, typer.Option(
            help="model checkpoint [params: sample.checkpoint]")] = None,
        allow_train_objects: Annotated[bool, typer.Option(
            help="allow objects the model was trained on (their figures are not an "
                 "evaluation)")] = False,
        out_dir: Annotated[Path | None, typer.Option(help="[params: evaluate.dir]")] = None,
        main_only: Annotated[bool, typer.Option(
            help="only the main condition (no sweep, partial view, ablation, refinement or "
                 "synthesis baseline): a quick look at a checkpoint")] = False,
        seed: Annotated[int | None, typer.Option(help="[params: seed]")] = None,
) -> None:
    """The evaluate stage (DVC): success, diversity, efficiency, PF/DF on held-out objects."""
    import pyarrow.parquet as pq
    import torch

    from pipeline.evaluation.run import (
        EvalHand,
        conditions,
        evaluate,
        rows_table,
        success_time_points,
    )
    from pipeline.hands.ik import IKConfig
    from pipeline.hands.kinematics import HandKinematics
    from pipeline.objects.store import open_objects_store
    from pipeline.physics.pair_assets import PhysicsAssets
    from pipeline.physics.stability import Protocol
    from pipeline.somo.checkpoint import check_compatible, load_model
    from pipeline.somo.config import SampleConfig
    from pipeline.somo.heldout import check_held_out
    from pipeline.somo.inputs import load_sampling_inputs
    from pipeline.somo.schedule import DDPMSchedule
    from pipeline.synthesis.optimize import SynthesisConfig

    t0 = time.perf_counter()
    root, params = context()
    hands_store = param(params, "hands.store", Path, root=root)
    objects_store = param(params, "objects.store", Path, root=root)
    embed_dir = param(params, "embed.dir", Path, root=root)
    ckpt = user_path(checkpoint, root) if checkpoint is not None else param(
        params, "sample.checkpoint", Path, root=root)
    out = user_path(out_dir, root) if out_dir is not None else param(params, "evaluate.dir",
                                                                     Path, root=root)
    n_ = option_or_param(n, params, "evaluate.n", int, root=root)
    if n_ < 1:
        raise ParamsError(f"--n must be >= 1, got {n_}", fix="pass a positive --n")
    sweep = list(guidance) if guidance else [float(s) for s in param(
        params, "evaluate.guidance", list, root=root)]
    for s in sweep:
        if not math.isfinite(s):
            raise ParamsError(f"guidance {s} is not a finite number", fix="pass e.g. 1.25")
    view = param(params, "evaluate.partial_view", int, root=root)
    if partial is False:
        view = -1
    sample_cfg = config_from_params(SampleConfig, params, "sample.config", root=root)
    ik_cfg = config_from_params(IKConfig, params, "sample.ik", root=root)
    protocol = config_from_params(Protocol, params, "filter.protocol", root=root)
    simulator = param(params, "filter.simulator", str, root=root)
    if simulator not in SIMULATORS:
        raise ParamsError(f"filter.simulator = {simulator!r} is not a simulator",
                          path=root / "params.yaml", fix=f"choose one of {', '.join(SIMULATORS)}")
    synth_cfg = config_from_params(SynthesisConfig, params, "augment.synthesis", root=root)
    seed_ = option_or_param(seed, params, "seed", int, root=root)
    workers = param(params, "evaluate.workers", int, root=root) or default_workers()
    torch.manual_seed(seed_)

    inp = load_sampling_inputs(ckpt, hands_store=hands_store, objects_store=objects_store,
                               embed_dir=embed_dir, hands=hand, objects=object_id,
                               partial_view=max(view, -1))
    model, info, hand_names, object_ids = inp.model, inp.info, inp.hands, inp.objects
    stored, tokens, sets = inp.stored, inp.tokens, inp.sets
    store_ids = open_objects_store(objects_store)
    if not allow_train_objects:
        check_held_out(info, ckpt, object_ids, objects_store, known=store_ids)
    for h in inp.unseen:
        warn(f"hand {h!r} was never seen by {ckpt.name}, not even in its prior path — "
             "fine-tune with train.init_from and the hand in the prior path")
    hands = [EvalHand(h, stored[h], t, HandKinematics(stored[h].kinematic_spec(),
                                                      dtype=torch.float64),
                      inp.annotation_free(h))
             for h, t in zip(hand_names, tokens)]
    free = [h.name for h in hands if h.annotation_free]
    models = {"main": model}
    schedules = {"main": DDPMSchedule(info.diffusion)}
    noprior_s = param(params, "evaluate.noprior_checkpoint", str, root=root)
    noprior_hands = None
    if noprior_s and free and not main_only:
        np_model, np_info = load_model(root / noprior_s)
        check_compatible(np_info, root / noprior_s, link_latent=tokens[0].latent.shape[1],
                         encoder_digest=info.encoder_digest)
        if not allow_train_objects:
            check_held_out(np_info, root / noprior_s, object_ids, objects_store, known=store_ids)
        saw = sorted(set(free) & set(np_info.lineage["gt_hands"]))
        if saw:
            raise InputError(f"the no-prior checkpoint saw GT grasps of {saw}, which the main "
                             "model has as annotation-free: the ablation would not be one",
                             path=root / noprior_s,
                             fix="train it with the same train.annotation_free "
                                 "(somo-data train --prior-weight 0)")
        models["noprior"], schedules["noprior"] = np_model, DDPMSchedule(np_info.diffusion)
        noprior_hands = free
    steps_lists = {}
    for key in ("evaluate.refine_steps", "evaluate.synthesis_steps"):
        v = param(params, key, list, root=root)
        if not all(isinstance(k, int) and not isinstance(k, bool) and k >= 0 for k in v):
            raise ParamsError(f"{key} = {v!r} must be a list of step counts >= 0",
                              path=root / "params.yaml", fix=f"write {key}: [10, 25, 50]")
        steps_lists[key] = v
    if main_only:
        sweep, view, noprior_hands = [], -1, None
        steps_lists = {k: [] for k in steps_lists}
    conds = conditions(main_guidance=sample_cfg.guidance, sweep=sweep,
                       partial_view=view if view >= 0 else None, noprior_hands=noprior_hands,
                       synthesis=param(params, "evaluate.synthesis", bool, root=root)
                       and not main_only,
                       refine_steps=steps_lists["evaluate.refine_steps"],
                       synthesis_steps=steps_lists["evaluate.synthesis_steps"])
    assets = PhysicsAssets(hands_store, objects_store, param(params, "hands.dir", Path, root=root),
                           root, param(params, "filter.cache", Path, root=root),
                           param(params, "filter.hull_vertices", int, root=root))
    echo(f"evaluate: {len(hands)} hands × {len(object_ids)} held-out objects × {n_} grasps, "
         f"{len(conds)} conditions ({', '.join(c.key for c in conds)})")

    def on_condition(cond, secs: float) -> None:
        echo(f"  {cond.key:<24} {secs:6.1f} s")

    work = out / "grasps"
    rows, grasps, seconds = evaluate(models, schedules, hands, sets, conds, n=n_,
                                     sample=sample_cfg, ik=ik_cfg, seed=seed_, assets=assets,
                                     protocol=protocol, workers=workers, work_dir=work,
                                     synthesis=synth_cfg, on_condition=on_condition,
                                     simulator=simulator)
    table = rows_table(rows)
    with atomic_path(out / "pairs.parquet") as tmp:
        pq.write_table(table, tmp)
    for key, g in grasps.items():
        with atomic_path(work / f"{key}.parquet") as tmp:
            pq.write_table(g, tmp)
    main = conds[0].key
    metrics = {"checkpoint": relative_to_root(ckpt, root), "objects": object_ids, "n": n_,
               "seed": seed_, "annotation_free": free, "main_key": main,
               "main": _summary(rows, main),
               "conditions": {c.key: _summary(rows, c.key) for c in conds},
               "success_time": success_time_points(rows, conds, synth_cfg.n_steps)}
    _write_json(out / "metrics.json", metrics)
    timings = {"device": "cpu", "torch_threads": torch.get_num_threads(),
               "cores": default_workers(), "workers": workers,
               "eff_definition": "wall-clock seconds of each generator's whole run on these "
                                 "cores per grasp (grasps of a run sum to its wall time); "
                                 "cpu_seconds_per_grasp: CPU time of every thread and worker",
               "cpu_seconds_per_grasp": {
                   r.key + "/" + r.hand: r.metrics.cpu_seconds_per_grasp for r in rows
                   if r.object_id == "all"},
               "condition_seconds": {k: round(v, 1) for k, v in seconds.items()},
               "seconds_per_grasp": {
                   r.key + "/" + r.hand: r.metrics.seconds_per_grasp for r in rows
                   if r.object_id == "all"},
               "total_seconds": round(time.perf_counter() - t0, 1)}
    _write_json(out / "timings.json", timings)
    with atomic_path(out / "success.csv") as tmp:
        tmp.write_text("hand,success_rate,annotation_free\n" + "".join(
            f"{h},{v['success_rate']},{v['annotation_free']}\n"
            for h, v in metrics["main"].items()))
    with atomic_path(out / "guidance.csv") as tmp:
        lines = ["guidance,hand,success_rate"]
        for r in sorted((r for r in rows if r.object_id == "all" and r.partial_view < 0
                         and r.condition in ("full", "guidance")), key=lambda r: r.guidance):
            lines.append(f"{r.guidance},{r.hand},{r.metrics.success_rate}")
        tmp.write_text("\n".join(lines) + "\n")
    echo(f"  {'hand':<24} {'Suc. %':>7} {'Div.':>6} {'PF':>4} {'DF':>4} {'s/grasp':>8} "
         f"{'CPU-s':>7}  ({main}; Eff. = wall s per grasp on {default_workers()} cores)")
    for r in rows:
        if r.key in (main, "synthesis") and r.object_id == "all":
            m = r.metrics
            tag = "  annotation-free" if r.annotation_free else ""
            tag += "  synthesis" if r.key == "synthesis" else ""
            echo(f"  {r.hand:<24} {m.success_rate:7.1f} {m.diversity:6.3f} {m.pf:4d} {m.df:4d} "
                 f"{m.seconds_per_grasp:8.3f} {m.cpu_seconds_per_grasp:7.3f}{tag}")
    echo(f"  → {out} ({time.perf_counter() - t0:.0f} s)")


@reports_errors
def gather_loo(experiments: Annotated[Path, typer.Argument(
                   help="the output of `dvc exp show --json` after the leave-one-out runs")],
               out: Annotated[Path | None, typer.Option(
                   help="[default: <evaluate.dir>/loo.json]")] = None) -> None:
    """Leave-one-out: each hand's success annotation-free vs supervised, from DVC experiments."""
    from pipeline.evaluation.loo import leave_one_out

    root, params = context()
    src = user_path(experiments, root)
    try:
        tree = json.loads(src.read_text())
    except FileNotFoundError:
        raise InputError("file does not exist", path=src,
                         fix="write it with `dvc exp show --json > FILE`") from None
    except json.JSONDecodeError as e:
        raise InputError(f"not JSON ({e.msg})", path=src, line=e.lineno,
                         fix="write it with `dvc exp show --json > FILE`") from None
    rows = leave_one_out(tree)
    if not any(r["free"] is not None for r in rows):
        raise InputError("no run with an annotation-free hand and an evaluation in it", path=src,
                         fix="run the experiments first: dvc exp run --queue -S "
                             "'train.annotation_free=[HAND]' …; dvc queue start")
    dst = user_path(out, root) if out is not None else param(params, "evaluate.dir", Path,
                                                             root=root) / "loo.json"
    with atomic_path(dst) as tmp:
        tmp.write_text(json.dumps(rows, indent=2, sort_keys=True) + "\n")
    for r in rows:
        f = "–" if r["free"] is None else f"{r['free']:.1f}"
        s = "–" if r["supervised"] is None else f"{r['supervised']:.1f}"
        echo(f"  {r['hand']:<24} annotation-free {f:>6} %   supervised {s:>6} %")
    echo(f"loo: {len(rows)} hands → {dst}")
