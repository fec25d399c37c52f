"""``somo-data encoder``: the frozen shape encoder — local pretraining and checkpoint import.

``encoder pretrain`` (the ``encoder`` DVC stage) trains a TripoSG-architecture VAE at a small
preset on a corpus that depends only on the installed packages and the project's code
(``pipeline/shape/corpus.py``: pybullet_data's objects and robot link meshes, generated hands and
objects), never on ``data/hands``: adding a hand does not retrain the encoder, it only embeds
the new hand's links. The evaluation objects (``train.eval_objects`` or the split file's
``validate`` list, meshes from the objects store) and every corpus shape that is a near-duplicate
of one of them are left out, so the frozen encoder has never seen a shape the model is judged on. It writes the checkpoint (encoder + decoder, config and digests in its
metadata) and a JSON report with the held-out reconstruction quality.

``encoder load PATH`` reads only the ``encoder.*``/``quant.*`` tensors of a TripoSG-layout
safetensors file (the released ``vae/diffusion_pytorch_model.safetensors`` with its
``config.json``, or any file of that layout) and writes an encoder-only project checkpoint that
``embed`` can use (``embed.checkpoint`` in params.yaml).
"""

from __future__ import annotations

import json
import platform
import time
from pathlib import Path
from typing import Annotated

import typer

from pipeline.core.atomic import atomic_path
from pipeline.core.devices import pick_device
from pipeline.core.errors import ParamsError
from pipeline.core.params import config_from_params, param, resolve_path
from stages.common import (
    context,
    echo,
    reports_errors,
    stderr_is_tty,
    user_path,
)

app = typer.Typer(no_args_is_help=True, add_completion=False,
                  help="The frozen shape encoder: pretrain it locally, or load TripoSG's.")


def encoder_config_from_params(params: dict, root: Path):
    """``encoder.preset`` + ``encoder.overrides`` → EncoderConfig."""
    from pipeline.shape.encoder import PRESETS, preset

    name = param(params, "encoder.preset", str, root=root)
    over = param(params, "encoder.overrides", dict, root=root)
    try:
        return preset(name, **over)
    except (KeyError, TypeError, ValueError) as e:
        raise ParamsError(f"bad encoder configuration: {e}", path=root / "params.yaml",
                          fix=f"encoder.preset is one of {', '.join(PRESETS)}; overrides are "
                              "EncoderConfig fields") from None


@app.command("pretrain")
@reports_errors
def pretrain_cmd(
        out: Annotated[Path | None, typer.Option(
            help="checkpoint [params: encoder.checkpoint]")] = None,
        steps: Annotated[int | None, typer.Option(
            help="optimisation steps [params: encoder.pretrain.steps]")] = None,
        device: Annotated[str | None, typer.Option(
            help="auto | cpu | cuda [params: encoder.device]")] = None,
) -> None:
    """Pretrain the shape VAE on the local corpus; report held-out reconstruction."""
    import torch
    from tqdm import tqdm

    from pipeline.grasps.splits import split_of_params
    from pipeline.objects.store import open_objects_store, read_object
    from pipeline.shape.checkpoint import save_checkpoint
    from pipeline.shape.corpus import (
        CorpusConfig,
        build_corpus,
        corpus_digest,
        split_holdout,
    )
    from pipeline.shape.encoder import ShapeVAE, count_parameters
    from pipeline.shape.pretraining import (
        PretrainConfig,
        pretrain,
        reconstruction_metrics,
    )

    root, params = context()
    ckpt = resolve_path(out, params, "encoder.checkpoint", root)
    report = ckpt.with_suffix(".json")
    enc_cfg = encoder_config_from_params(params, root)
    over: dict = {} if steps is None else {"steps": steps}
    if "seed" not in param(params, "encoder.pretrain", dict, root=root):
        over["seed"] = param(params, "seed", int, root=root)
    pcfg = config_from_params(PretrainConfig, params, "encoder.pretrain", root=root,
                              overrides=over)
    ccfg = config_from_params(CorpusConfig, params, "encoder.corpus", root=root)
    holdout = param(params, "encoder.holdout", float, root=root)
    cache = param(params, "encoder.cache", Path, root=root)
    dev = pick_device(device or param(params, "encoder.device", str, root=root))
    progress = stderr_is_tty()
    # the evaluation objects (and their near-duplicates) never enter the corpus
    objects_store = param(params, "objects.store", Path, root=root)
    split = split_of_params(params, root, open_objects_store(objects_store))
    held_out = {o: read_object(objects_store, o).mesh() for o in split.evaluate}

    t0 = time.perf_counter()
    bar = tqdm(desc="corpus", unit="shape", disable=not progress, leave=False)

    def on_shape(i: int, n: int) -> None:
        bar.total = n
        bar.update(1)

    records = build_corpus(ccfg, cache, progress=on_shape, held_out=held_out)
    bar.close()
    train, held = split_holdout(records, fraction=holdout, seed=pcfg.seed)
    t_corpus = time.perf_counter() - t0
    kinds = {k: sum(r.kind == k for r in records) for k in ("link", "object")}
    excluded = records.report.excluded
    echo(f"encoder corpus: {len(records)} shapes ({kinds['link']} links, {kinds['object']} "
         f"objects), {len(train)} train / {len(held)} held out, {t_corpus:.1f} s; "
         f"{len(excluded)} candidates dropped as near-duplicates of the {len(held_out)} "
         "evaluation objects")

    bar = tqdm(total=pcfg.steps, desc="pretrain", unit="step", disable=not progress,
               leave=False)

    def on_step(step: int, loss: float) -> None:
        bar.update(1)
        if step % 20 == 0:
            bar.set_postfix(loss=f"{loss:.4f}")

    torch.manual_seed(pcfg.seed)
    untrained = ShapeVAE(enc_cfg).eval()
    ev = {"n_points": enc_cfg.num_points, "num_tokens": enc_cfg.num_tokens,
          "truncation": pcfg.truncation, "seed": pcfg.seed}
    model, hist = pretrain(train, enc_cfg, pcfg, device=dev, progress=on_step)
    bar.close()
    held_m = reconstruction_metrics(model, held, **ev)
    train_m = reconstruction_metrics(model, train[:len(held)], **ev)
    init_m = reconstruction_metrics(untrained, held, **ev)
    meta = {
        "somo.corpus_digest": corpus_digest(records),
        "somo.pretrain_config": json.dumps(pcfg.to_dict(), sort_keys=True),
        "somo.metrics_heldout": json.dumps(held_m, sort_keys=True),
    }
    digest = save_checkpoint(ckpt, model, metadata=meta)
    rep = {
        "checkpoint": ckpt.relative_to(root).as_posix() if ckpt.is_relative_to(root) else str(ckpt),
        "encoder_digest": digest, "config": enc_cfg.to_dict(), "pretrain": pcfg.to_dict(),
        "corpus": {**ccfg.__dict__, "digest": meta["somo.corpus_digest"], "shapes": len(records),
                   "links": kinds["link"], "objects": kinds["object"], "train": len(train),
                   "heldout": len(held), "evaluation_objects": list(split.evaluate),
                   "excluded": [{"shape": n, "like": o, "distance": d} for n, o, d in excluded]},
        "encoder_parameters": count_parameters(model),
        "heldout": held_m, "train_subset": train_m, "heldout_untrained": init_m,
        "loss_first_50": sum(hist.loss[:50]) / max(1, len(hist.loss[:50])),
        "loss_last_50": sum(hist.loss[-50:]) / max(1, len(hist.loss[-50:])),
        "train_seconds": round(hist.seconds, 1), "corpus_seconds": round(t_corpus, 1),
        "device": str(dev), "torch_threads": torch.get_num_threads(),
        "machine": platform.machine(), "torch": torch.__version__,
    }
    with atomic_path(report) as tmp:
        tmp.write_text(json.dumps(rep, indent=2, sort_keys=True) + "\n")
    echo(f"encoder pretrain: {pcfg.steps} steps in {hist.seconds:.0f} s on {dev}; held-out "
         f"({len(held)} shapes) IoU {held_m['iou_uniform']:.3f} uniform / "
         f"{held_m['iou_near']:.3f} near-surface, SDF L1 {held_m['sdf_l1']:.4f} "
         f"(untrained: {init_m['iou_uniform']:.3f} / {init_m['iou_near']:.3f} / "
         f"{init_m['sdf_l1']:.4f}) → {ckpt.name} ({digest[:12]})")


@app.command("load")
@reports_errors
def load_cmd(
        path: Annotated[Path, typer.Argument(help="a TripoSG-layout .safetensors file "
                                                  "(e.g. vae/diffusion_pytorch_model.safetensors)")],
        out: Annotated[Path, typer.Option(help="encoder-only project checkpoint to write")]
        = Path("artifacts/encoder/loaded.safetensors"),
        heads: Annotated[int | None, typer.Option(
            help="attention heads, when neither metadata nor config.json say")] = None,
        num_tokens: Annotated[int | None, typer.Option(
            help="latent tokens the encoder uses by default (released: 2048)")] = None,
) -> None:
    """Read only the encoder tensors of a safetensors file and write a project checkpoint."""
    from pipeline.shape.checkpoint import encoder_digest, load_encoder, save_checkpoint
    from pipeline.shape.encoder import count_parameters

    root, _ = context()
    src = user_path(path, root)
    dst = user_path(out, root)
    model, digest = load_encoder(src, heads=heads)
    if num_tokens is not None:
        from dataclasses import replace
        model.config = replace(model.config, num_tokens=num_tokens)
        digest = encoder_digest(model.state_dict(), model.config)
    d2 = save_checkpoint(dst, model, encoder_only=True, metadata={"somo.source": str(src)})
    assert d2 == digest
    c = model.config
    echo(f"encoder load: {count_parameters(model):,} parameters (width {c.width}, {c.heads} "
         f"heads, {c.layers} self-attention layers, {c.latent_channels} latent channels) "
         f"→ {dst} ({digest[:12]}); set embed.checkpoint to use it")
