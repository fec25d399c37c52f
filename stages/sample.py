"""``somo-data sample``: the ``sample`` DVC stage — grasps from the trained SOMO model.

For every chosen hand × object (default: every hand of the hands store × the checkpoint's
evaluation objects), ``sample.n`` grasps: guided DDIM over per-link poses, un-normalised, then
batched IK (:mod:`pipeline.somo.sampler`). The output is a grasps Parquet in the grasps schema
(root pose, q in canonical order, ``source_format`` ``somo``) that ``somo-data filter`` reads as it
is, plus the sampling columns (``schemas/grasps.py`` ``SAMPLE_COLUMNS``): predicted link poses,
IK residuals, iterations, convergence, guidance, steps, seconds per grasp.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer

from pipeline.core.devices import pick_device
from pipeline.core.errors import ParamsError
from pipeline.core.params import config_from_params, option_or_param, param
from pipeline.core.paths import relative_to_root
from stages.common import context, echo, reports_errors, user_path, warn


@reports_errors
def sample(hand: Annotated[list[str] | None, typer.Option(
               help="only these hands (repeatable) [default: every hand in the store]")] = None,
           object_id: Annotated[list[str] | None, typer.Option(
               "--object", help="these objects (repeatable) [default: the checkpoint's "
                                "evaluation objects]")] = None,
           n: Annotated[int | None, typer.Option(help="grasps per (hand, object) "
                                                      "[params: sample.n]")] = None,
           guidance: Annotated[float | None, typer.Option(
               help="classifier-free guidance scale s [params: sample.guidance]")] = None,
           steps: Annotated[int | None, typer.Option(help="DDIM steps [params: sample.steps]")]
           = None,
           partial_view: Annotated[int | None, typer.Option(
               help="condition on the embed stage's one-side partial view V instead of the "
                    "full cloud [params: sample.partial_view; -1 = full]")] = None,
           checkpoint: Annotated[Path | None, typer.Option(
               help="model checkpoint [params: sample.checkpoint]")] = None,
           out: Annotated[Path | None, typer.Option(help="grasps Parquet [params: sample.out]")]
           = None,
           seed: Annotated[int | None, typer.Option(help="[params: seed]")] = None,
           device: Annotated[str | None, typer.Option(
               help="auto | cpu | cuda [params: sample.device]")] = None,
           ) -> None:
    """The sample stage (DVC): DDIM + guidance over link poses, then IK, to a grasps file."""
    import numpy as np
    import torch

    from pipeline.grasps.store import write_grasps
    from pipeline.grasps.table import hand_meta
    from pipeline.hands.ik import IKConfig
    from pipeline.hands.kinematics import HandKinematics
    from pipeline.somo.config import SampleConfig
    from pipeline.somo.inputs import load_sampling_inputs
    from pipeline.somo.sampler import object_conditions, sample_grasps, samples_table
    from pipeline.somo.schedule import DDPMSchedule

    t0 = time.perf_counter()
    root, params = context()
    hands_store = param(params, "hands.store", Path, root=root)
    objects_store = param(params, "objects.store", Path, root=root)
    embed_dir = param(params, "embed.dir", Path, root=root)
    ckpt = user_path(checkpoint, root) if checkpoint is not None else param(
        params, "sample.checkpoint", Path, root=root)
    dst = user_path(out, root) if out is not None else param(params, "sample.out", Path,
                                                             root=root)
    n_ = option_or_param(n, params, "sample.n", int, root=root)
    if n_ < 1:
        raise ParamsError(f"--n must be >= 1, got {n_}", fix="pass a positive --n")
    view = option_or_param(partial_view, params, "sample.partial_view", int, root=root)
    over = {k: v for k, v in (("guidance", guidance), ("steps", steps)) if v is not None}
    cfg = config_from_params(SampleConfig, params, "sample.config", root=root, overrides=over)
    ik_cfg = config_from_params(IKConfig, params, "sample.ik", root=root)
    seed_ = option_or_param(seed, params, "seed", int, root=root)
    dev = pick_device(device or param(params, "sample.device", str, root=root))

    inp = load_sampling_inputs(ckpt, hands_store=hands_store, objects_store=objects_store,
                               embed_dir=embed_dir, hands=hand, objects=object_id,
                               partial_view=view, device=dev)
    info, hand_names, object_ids, stored = inp.info, inp.hands, inp.objects, inp.stored
    if cfg.steps > info.diffusion.train_steps:
        raise ParamsError(f"--steps {cfg.steps} exceeds the model's {info.diffusion.train_steps} "
                          "diffusion steps", fix=f"pass --steps <= {info.diffusion.train_steps}")
    for h in inp.unseen:
        warn(f"hand {h!r} was never seen by {ckpt.name}, not even in its prior path: its "
             "grasps come from other hands' knowledge only — fine-tune with "
             "train.init_from and the hand in the prior path")
    conditions = object_conditions(inp.sets, view)
    kins = [HandKinematics(stored[h].kinematic_spec(), device=dev, dtype=torch.float64)
            for h in hand_names]
    pairs = [(i, j) for i in range(len(hand_names)) for j in range(len(object_ids))]
    gen = torch.Generator(device=dev).manual_seed(seed_)
    echo(f"sample: {len(hand_names)} hands × {len(object_ids)} objects × {n_} grasps, "
         f"{cfg.steps} DDIM steps, guidance {cfg.guidance}, "
         f"{'full clouds' if view < 0 else f'partial view {view}'}, {dev}")
    results = sample_grasps(inp.model, DDPMSchedule(info.diffusion), inp.tokens, kins, conditions,
                            pairs, n_, cfg, ik_cfg, gen)
    table = samples_table(results, cfg, view, source=f"somo:{relative_to_root(ckpt, root)}")
    refine_steps = param(params, "sample.refine.steps", int, root=root)
    if refine_steps < 0:
        raise ParamsError(f"sample.refine.steps = {refine_steps} must be >= 0",
                          path=root / "params.yaml", fix="0 (off) or a number of steps")
    if refine_steps:
        from pipeline.core.devices import default_workers
        from pipeline.synthesis.optimize import SynthesisConfig
        from pipeline.synthesis.refinement import refine_table
        synth = config_from_params(SynthesisConfig, params, "augment.synthesis", root=root)
        table, wall, _ = refine_table(table, refine_steps, hands_store=hands_store,
                                      objects_store=objects_store, config=synth, seed=seed_,
                                      workers=default_workers())
        echo(f"  refined every grasp by {refine_steps} steps: {1e3 * wall.mean():.1f} ms per "
             "grasp")
    info_meta = {"sample": {"checkpoint": relative_to_root(ckpt, root), "n": n_,
                            "config": cfg.to_dict(), "partial_view": view, "seed": seed_,
                            "refine_steps": refine_steps,
                            "device": dev.type, "hands": hand_names, "objects": object_ids,
                            "annotation_free": [h for h in hand_names
                                                if inp.annotation_free(h)]}}
    write_grasps(table, dst, {h: hand_meta(stored[h]) for h in hand_names}, extra=info_meta)
    echo(f"  wrote {table.num_rows} grasps → {dst}")
    for h in hand_names:
        rs = [r for r in results if r.hand == h]
        conv = np.concatenate([r.converged for r in rs])
        pos = np.concatenate([r.position_error.mean(1) for r in rs]) * 1e3
        secs = np.concatenate([r.sample_seconds + r.ik_seconds for r in rs])
        echo(f"  {h:<24} IK converged {100 * conv.mean():5.1f} %, link error {pos.mean():5.2f} "
             f"mm mean, {1e3 * secs.mean():.1f} ms per grasp")
    echo(f"  total {time.perf_counter() - t0:.1f} s")
