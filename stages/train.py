"""``somo-data train``: the ``train`` DVC stage — SOMO's morphology-prior diffusion model.

Reads the filter output (its stable rows: the GT path), the prior stores (the prior path), the
embeddings and the hands store (:mod:`pipeline.somo.dataset`), trains the denoiser
(:mod:`pipeline.somo.train`) and writes the model checkpoint (``model.safetensors`` with its
configuration and the digests of what it was made from), the loss history (``losses.tsv``:
``dvc plots``) and ``metrics.json`` (``dvc metrics``), all in ``train.dir``. A killed run resumes from its
last resume state in ``train.resume_dir``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated

import typer

from pipeline.core.atomic import atomic_path
from pipeline.core.devices import pick_device
from pipeline.core.errors import InputError, ParamsError
from pipeline.core.params import config_from_params, grasp_files, param, string_list
from pipeline.core.paths import relative_to_root
from stages.common import context, echo, reports_errors, stderr_is_tty, user_path, warn

MODEL_FILE, LOSSES_FILE, METRICS_FILE = "model.safetensors", "losses.tsv", "metrics.json"


@reports_errors
def train_model(
        steps: Annotated[int | None, typer.Option(help="optimiser steps [params: "
                                                       "train.config.steps]")] = None,
        init_from: Annotated[Path | None, typer.Option(
            help="fine-tune from this model checkpoint [params: train.init_from]")] = None,
        prior_weight: Annotated[float | None, typer.Option(
            help="λ of L = L_GT + λ L_noGT; 0 = the no-prior ablation "
                 "[params: train.config.prior_weight]")] = None,
        out_dir: Annotated[Path | None, typer.Option(
            help="folder of model.safetensors, losses.tsv, metrics.json [params: train.dir]")]
        = None,
        device: Annotated[str | None, typer.Option(
            help="auto | cpu | cuda [params: train.device]")] = None,
        grasps: Annotated[list[Path] | None, typer.Option(
            "--grasps", help="filter outputs whose stable rows are the GT path (repeatable) "
                             "[params: train.grasps]")] = None,
) -> None:
    """The train stage (DVC): SOMO's denoiser on GT grasps + the morphology prior."""
    import torch
    from tqdm import tqdm

    from pipeline.grasps.splits import split_of_params
    from pipeline.objects.store import open_objects_store
    from pipeline.somo.checkpoint import check_compatible, load_model, save_model
    from pipeline.somo.config import DiffusionConfig, TrainConfig, preset
    from pipeline.somo.dataset import build_training_set
    from pipeline.somo.denoiser import count_parameters
    from pipeline.somo.heldout import check_split_shapes
    from pipeline.somo.lineage import is_annotation_free, run_lineage
    from pipeline.somo.run_records import (
        checkpoint_meta,
        file_digest,
        loss_tail,
        losses_tsv,
        run_key,
        training_metrics,
    )
    from pipeline.somo.train import train

    t0 = time.perf_counter()
    root, params = context()
    hands_store = param(params, "hands.store", Path, root=root)
    objects_store = param(params, "objects.store", Path, root=root)
    embed_dir = param(params, "embed.dir", Path, root=root)
    prior_dir = param(params, "prior.dir", Path, root=root)
    out_d = user_path(out_dir, root) if out_dir is not None else param(params, "train.dir", Path,
                                                                       root=root)
    dst = out_d / MODEL_FILE
    gt_files = [user_path(g, root) for g in grasps] if grasps else \
        grasp_files(params, "train.grasps", root)
    split = split_of_params(params, root, open_objects_store(objects_store))
    split_s = param(params, "train.split_file", str, root=root)
    check_split_shapes(split, objects_store,
                       where=root / split_s if split_s else root / "params.yaml")
    annotation_free = string_list(params, "train.annotation_free", root=root)
    prior_hands = string_list(params, "train.prior_hands", root=root, allow_null=True)
    over = {"seed": param(params, "seed", int, root=root)}
    if steps is not None:
        over["steps"] = steps
    if prior_weight is not None:
        over["prior_weight"] = prior_weight
    cfg = config_from_params(TrainConfig, params, "train.config", root=root, overrides=over)
    diffusion = config_from_params(DiffusionConfig, params, "train.diffusion", root=root)
    dev = pick_device(device or param(params, "train.device", str, root=root))
    init_s = str(init_from) if init_from is not None else param(params, "train.init_from", str,
                                                               root=root)
    init_path = user_path(Path(init_s), root) if init_s else None

    data = build_training_set(grasps=gt_files, hands_store=hands_store, embed_dir=embed_dir,
                              prior_dir=prior_dir, split=split, annotation_free=annotation_free,
                              prior_hands=prior_hands)
    encoder_digest = data.sources["encoder_digest"]
    init_weights, parent_lineage = None, None
    if init_path is not None:
        base, info = load_model(init_path)
        check_compatible(info, init_path, link_latent=data.hands[0].latent.shape[1],
                         encoder_digest=encoder_digest)
        seen = sorted(set(split.evaluate) & set(info.lineage["train_objects"]))
        if seen:
            raise InputError(f"evaluation object(s) {seen[:5]} were training objects of this "
                             "checkpoint or one it descends from: the fine-tune could not be "
                             "evaluated on them", path=init_path,
                             fix="fine-tune from a checkpoint that held them out, or choose "
                                 "other train.eval_objects")
        model_cfg, diffusion = info.denoiser, info.diffusion
        init_weights = base.state_dict()
        parent_lineage = info.lineage
    else:
        try:
            model_cfg = preset(param(params, "train.preset", str, root=root),
                               **param(params, "train.overrides", dict, root=root))
        except TypeError as e:
            raise ParamsError(f"bad train.overrides ({e})", path=root / "params.yaml",
                              fix="use DenoiserConfig fields (pipeline/somo/config.py)") from None
    if model_cfg.link_latent != data.hands[0].latent.shape[1]:
        raise ParamsError(f"the denoiser's link_latent {model_cfg.link_latent} differs from the "
                          f"embeddings' {data.hands[0].latent.shape[1]}",
                          path=root / "params.yaml", fix="set train.overrides.link_latent")
    init_digest = file_digest(init_path) if init_path else None
    key = run_key(model_cfg, diffusion, cfg, data, init_digest, dev.type)
    resume = param(params, "train.resume_dir", Path, root=root) / f"{key[:24]}.safetensors"

    counts = data.counts()
    echo(f"train: {len(data.gt_hand)} GT grasps on {len(split.train)} training objects "
         f"({len(split.evaluate)} held out), prior path {len(data.prior_poses)} hands; "
         f"{cfg.steps} steps of batch {cfg.batch_size} on {dev}")
    for h, c in counts.items():
        tag = " (annotation-free)" if h in annotation_free else ""
        echo(f"  {h:<24} GT {c['gt']:>6}  prior {c['prior']:>7}{tag}")
    torch.manual_seed(cfg.seed)
    bar = tqdm(total=cfg.steps, desc="train", unit="step", disable=not stderr_is_tty(),
               dynamic_ncols=True)

    def on_step(step: int, losses: dict) -> None:
        bar.n = step
        bar.set_postfix(loss=f"{losses['loss']:.4f}", refresh=False)
        bar.update(0)

    result = train(data, model_cfg, diffusion, cfg, checkpoint=resume, run_key=key,
                   device=dev, init_weights=init_weights, on_step=on_step)
    bar.close()
    if result.resumed_from:
        echo(f"  resumed at step {result.resumed_from} ({resume.name})")

    lineage = run_lineage(split.train, [h for h, c in counts.items() if c["gt"] > 0],
                          parent_lineage, init_digest)
    for h in annotation_free:
        if h in counts and not is_annotation_free(h, annotation_free, lineage):
            warn(f"hand {h!r} is listed in train.annotation_free but "
                 f"{init_path.name if init_path else 'this run'} or a checkpoint it descends "
                 "from saw its GT grasps: it is not labelled annotation-free")
    meta = checkpoint_meta(data, cfg, result, hands_store=hands_store, split=split,
                           annotation_free=annotation_free, lineage=lineage,
                           init_from=relative_to_root(init_path, root) if init_path else None,
                           device=dev.type)
    save_model(dst, result.model, diffusion, meta)
    with atomic_path(out_d / LOSSES_FILE) as tmp:
        tmp.write_text(losses_tsv(result))
    with atomic_path(out_d / METRICS_FILE) as tmp:
        tmp.write_text(json.dumps(training_metrics(data, cfg, result), indent=2, sort_keys=True)
                       + "\n")
    final = loss_tail(result)
    resume.unlink(missing_ok=True)
    echo(f"  {count_parameters(result.model):,} parameters; loss (last 100 steps) "
         f"{final['loss']:.4f}: GT {final['loss_gt'] if final['loss_gt'] is not None else '-'}, "
         f"prior {final['loss_prior'] if final['loss_prior'] is not None else '-'}; "
         f"{result.seconds:.0f} s training, {time.perf_counter() - t0:.0f} s total → {dst}")
