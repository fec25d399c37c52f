"""``somo-data design``: the hand-design study (SOMO Appendix C) — not a DVC stage; run it
after ``dvc repro`` (it reads the project's stores and model and writes only ``design.dir``).

For the base hand (``design.base``: any hand folder) and each variant of ``design.variants``
(name → the ``hands variant`` edits): the variant's hand folder, a study hands store (the
project's hands + the base hand + the variants), their priors and link tokens, a fine-tuning
run from the current model (``design.init_from``) with the variants — and the base hand, with
``design.base_annotation_free`` — annotation-free, i.e. in the prior path only, then
``design.n`` grasps per hand × held-out object (the checkpoint's evaluation objects:
``train.eval_objects`` / ``train.split_file``) through the stability test. Writes
``design.dir/table.csv`` (schemas/design.py: variant, edit, DOF, joints, links, success,
diversity, PF, DF, and the differences to the base hand) and ``design.json`` (what ran and the
seconds of each step).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from pipeline.core.atomic import atomic_path
from pipeline.core.devices import default_workers, pick_device
from pipeline.core.errors import InputError, ParamsError
from pipeline.core.params import (
    config_from_params,
    grasp_files,
    option_or_param,
    param,
    string_list,
)
from pipeline.core.paths import relative_to_root
from stages.common import context, echo, reports_errors, user_path

if TYPE_CHECKING:
    from pipeline.hands.variants import VariantEdits


def _variants(params: dict, root: Path, only: list[str] | None) -> dict[str, VariantEdits]:
    from pipeline.hands.variants import VariantEdits

    raw = param(params, "design.variants", dict, root=root)
    out = {}
    for name, spec in raw.items():
        if not isinstance(name, str) or not name.replace("_", "").replace("-", "").isalnum():
            raise ParamsError(f"design.variants: {name!r} is not a plain name",
                              path=root / "params.yaml", fix="use letters, digits, _ and -")
        if not isinstance(spec, dict):
            raise ParamsError(f"design.variants.{name} must be a mapping of edits",
                              path=root / "params.yaml",
                              fix="write e.g. short: {shorten_fingers: true}")
        try:
            out[name] = VariantEdits.from_mapping(spec)
        except ValueError as e:
            raise ParamsError(f"design.variants.{name}: {e}", path=root / "params.yaml",
                              fix="use the hands variant options in snake case") from None
    for name in only or []:
        if name not in out:
            raise ParamsError(f"--variant {name!r} is not in design.variants ({list(out)})",
                              path=root / "params.yaml", fix="name one of them")
    if only:
        out = {k: v for k, v in out.items() if k in only}
    if not out:
        raise ParamsError("design.variants is empty", path=root / "params.yaml",
                          fix="add e.g. short: {shorten_fingers: true}")
    return out


@reports_errors
def design(
        base: Annotated[Path | None, typer.Option(
            help="the hand folder the variants are made from [params: design.base]")] = None,
        variant: Annotated[list[str] | None, typer.Option(
            help="only these variants of design.variants (repeatable) [default: all]")] = None,
        steps: Annotated[int | None, typer.Option(
            help="fine-tuning steps [params: design.steps]")] = None,
        n: Annotated[int | None, typer.Option(
            help="grasps per hand × held-out object [params: design.n]")] = None,
        init_from: Annotated[Path | None, typer.Option(
            help="the model fine-tuned [params: design.init_from]")] = None,
        device: Annotated[str | None, typer.Option(
            help="auto | cpu | cuda [params: train.device]")] = None,
) -> None:
    """The hand-design study: variants of one hand, trained through the prior path only
    (fine-tuned from the current model), evaluated on the held-out objects → one table."""
    from pipeline.design.assess import assess
    from pipeline.design.finetune import fine_tune
    from pipeline.design.table import design_table
    from pipeline.design.workspace import (
        StudyPaths,
        build_study_store,
        study_embeddings,
        study_priors,
        write_variants,
    )
    from pipeline.grasps.splits import split_of_params
    from pipeline.hands.ik import IKConfig
    from pipeline.hands.model import load_hand
    from pipeline.hands.prior import PriorConfig
    from pipeline.hands.store import open_hands_store, read_hand
    from pipeline.objects.store import open_objects_store
    from pipeline.physics.stability import SIMULATORS, Protocol
    from pipeline.somo.config import SampleConfig, TrainConfig
    from pipeline.store.csv_tables import write_csv_table
    from schemas.design import DESIGN_TABLE

    t_start = time.perf_counter()
    root, params = context()
    paths = StudyPaths(param(params, "design.dir", Path, root=root))
    base_dir = user_path(base, root) if base is not None else param(params, "design.base",
                                                                    Path, root=root)
    variants = _variants(params, root, variant)
    steps_ = option_or_param(steps, params, "design.steps", int, root=root)
    n_ = option_or_param(n, params, "design.n", int, root=root)
    if steps_ < 1 or n_ < 1:
        raise ParamsError(f"design.steps and design.n must be >= 1 (got {steps_}, {n_})",
                          path=root / "params.yaml", fix="give positive counts")
    init = user_path(init_from, root) if init_from is not None else param(
        params, "design.init_from", Path, root=root)
    if not init.is_file():
        raise InputError("no model to fine-tune", path=init,
                         fix="run `dvc repro` (the train stage) first, or set design.init_from")
    seed = param(params, "seed", int, root=root)
    main_store = param(params, "hands.store", Path, root=root)
    objects_store = param(params, "objects.store", Path, root=root)
    dev = pick_device(device or param(params, "train.device", str, root=root))
    simulator = param(params, "filter.simulator", str, root=root)
    if simulator not in SIMULATORS:
        raise ParamsError(f"filter.simulator = {simulator!r} is not a simulator",
                          path=root / "params.yaml", fix=f"choose one of {', '.join(SIMULATORS)}")
    secs: dict[str, float] = {}

    t = time.perf_counter()
    base_hand = load_hand(base_dir)
    folders = write_variants(base_hand, variants, paths,
                             parent_label=relative_to_root(base_dir, root))
    secs["variants"] = time.perf_counter() - t
    echo(f"design: {len(folders)} variants of {base_hand.name} ({base_hand.n_dof} DOF, "
         f"{len(base_hand.token_links)} links) → {relative_to_root(paths.hands_dir, root)}")

    t = time.perf_counter()
    main_names = open_hands_store(main_store)
    study = {base_hand.name: base_hand.source.hand_dir, **folders}
    build_study_store(main_store, study, paths,
                      n_points=param(params, "hands.n_points", int, root=root), seed=seed,
                      project_root=root)
    new = [h for h in study if h not in main_names]
    secs["hands"] = time.perf_counter() - t

    t = time.perf_counter()
    prior_cfg = config_from_params(PriorConfig, params, "prior", root=root,
                                   ignore=("dir", "n", "chunk", "device"))
    sampled = study_priors(param(params, "prior.dir", Path, root=root), paths, new,
                           n=param(params, "prior.n", int, root=root),
                           chunk=param(params, "prior.chunk", int, root=root), cfg=prior_cfg,
                           seed=seed, device=pick_device(param(params, "prior.device", str,
                                                               root=root)))
    secs["prior"] = time.perf_counter() - t
    t = time.perf_counter()
    link_cfg = {"link_tokens": param(params, "embed.link_tokens", int, root=root),
                "link_pool": param(params, "embed.link_pool", str, root=root), "seed": seed}
    encoded = study_embeddings(param(params, "embed.dir", Path, root=root), paths, new,
                               open_objects_store(objects_store),
                               checkpoint=param(params, "embed.checkpoint", Path, root=root),
                               link_cfg=link_cfg,
                               device=pick_device(param(params, "embed.device", str, root=root)))
    secs["embed"] = time.perf_counter() - t
    echo(f"  hands store {len(main_names)} + {len(new)} hands; prior sampled for "
         f"{len(sampled)}, link tokens for {len(encoded)} ({secs['prior'] + secs['embed']:.0f} s)")

    t = time.perf_counter()
    free = list(dict.fromkeys(string_list(params, "train.annotation_free", root=root)
                              + ([base_hand.name] if param(params, "design.base_annotation_free",
                                                           bool, root=root) else [])
                              + list(folders)))
    prior_hands = string_list(params, "train.prior_hands", root=root, allow_null=True)
    if prior_hands is not None:
        prior_hands = list(dict.fromkeys(prior_hands + list(study)))
    grasps = grasp_files(params, "train.grasps", root)
    split = split_of_params(params, root, open_objects_store(objects_store))
    cfg = config_from_params(TrainConfig, params, "train.config", root=root,
                             overrides={"seed": seed, "steps": steps_})
    tuned = fine_tune(init, grasps=grasps,
                      hands_store=paths.hands_store, embed_dir=paths.embed_dir,
                      prior_dir=paths.prior_dir, split=split, annotation_free=free,
                      prior_hands=prior_hands, cfg=cfg, out_dir=paths.train_dir,
                      resume_dir=param(params, "train.resume_dir", Path, root=root),
                      device=dev, project_root=root)
    secs["train"] = time.perf_counter() - t
    echo(f"  fine-tuned {steps_} steps from {relative_to_root(init, root)} "
         f"({len(tuned.data.gt_hand)} GT grasps, {len(tuned.data.prior_poses)} prior hands; "
         f"loss {tuned.losses['loss']:.4f}, {secs['train']:.0f} s)")

    t = time.perf_counter()
    hands = list(study)
    res = assess(tuned.checkpoint, hands, hands_store=paths.hands_store,
                 objects_store=objects_store, embed_dir=paths.embed_dir,
                 hands_dir=paths.hands_dir, project_root=root,
                 cache_dir=param(params, "filter.cache", Path, root=root),
                 hull_vertices=param(params, "filter.hull_vertices", int, root=root), n=n_,
                 sample=config_from_params(SampleConfig, params, "sample.config", root=root),
                 ik=config_from_params(IKConfig, params, "sample.ik", root=root),
                 protocol=config_from_params(Protocol, params, "filter.protocol", root=root),
                 simulator=simulator, seed=seed,
                 workers=param(params, "evaluate.workers", int, root=root) or default_workers(),
                 work_dir=paths.evaluate_dir / "grasps")
    secs["evaluate"] = time.perf_counter() - t

    edits = {base_hand.name: "base", **{h: variants[name].describe()
                                        for h, name in zip(folders, variants)}}
    table = design_table(res.rows, [read_hand(paths.hands_store, h) for h in hands], edits,
                         base_hand.name)
    write_csv_table(table, DESIGN_TABLE, paths.table)
    secs["total"] = time.perf_counter() - t_start
    summary = {"base": relative_to_root(base_dir, root), "base_hand": base_hand.name,
               "variants": {k: v.to_mapping() for k, v in variants.items()},
               "init_from": relative_to_root(init, root), "steps": steps_, "n": n_,
               "objects": res.objects, "annotation_free": free, "condition": res.key,
               "simulator": simulator, "device": dev.type, "seed": seed,
               "losses_last100": tuned.losses,
               "seconds": {k: round(v, 1) for k, v in secs.items()}}
    with atomic_path(paths.summary) as tmp:
        tmp.write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n")
    echo(f"  {'hand':<34} {'edit':<36} {'DOF':>4} {'links':>5} {'Suc. %':>7} {'Div.':>6} "
         f"{'PF':>4} {'DF':>4} {'Δ Suc.':>7}")
    for r in table.to_pylist():
        echo(f"  {r['variant']:<34} {r['edit'][:36]:<36} {r['dof']:>4} {r['links']:>5} "
             f"{r['success_rate']:>7.1f} {r['diversity']:>6.3f} {r['pf']:>4} {r['df']:>4} "
             f"{r['success_vs_base']:>+7.1f}")
    echo(f"  → {relative_to_root(paths.table, root)} ({len(res.objects)} held-out objects × "
         f"{n_} grasps per hand; {secs['total']:.0f} s)")
