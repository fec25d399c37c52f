"""Fine-tuning the current model with the study's hands in the prior path only.

The training set is the project's (the GT path: the stable grasps of the supervised hands on
the training objects — so the conditional path keeps what it learned) with the study's hands
store, prior and embeddings (the prior path: every hand, the variants and the base hand
included), the base hand and every variant annotation-free; the held-out objects must be the
initial model's (otherwise it has trained on what the study evaluates on). The weights start from
``init_from`` (``train.init_from``'s mechanism: same denoiser and diffusion configuration);
the training configuration is ``train.config`` with the study's step count. The checkpoint,
``losses.tsv`` and ``metrics.json`` are written as the ``train`` stage writes them; a killed
run resumes from its resume state.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch

from pipeline.core.atomic import atomic_path
from pipeline.core.errors import InputError
from pipeline.core.paths import relative_to_root
from pipeline.somo.checkpoint import check_compatible, load_model, save_model
from pipeline.somo.config import TrainConfig
from pipeline.grasps.splits import ObjectSplit
from pipeline.somo.dataset import TrainingSet, build_training_set
from pipeline.somo.lineage import run_lineage
from pipeline.somo.run_records import (
    checkpoint_meta,
    file_digest,
    loss_tail,
    losses_tsv,
    run_key,
    training_metrics,
)
from pipeline.somo.train import train

MODEL_FILE, LOSSES_FILE, METRICS_FILE = "model.safetensors", "losses.tsv", "metrics.json"


@dataclass(frozen=True)
class FineTuned:
    """The fine-tuned checkpoint, its training set and losses (last 100 steps), seconds."""

    checkpoint: Path
    data: TrainingSet
    losses: dict[str, float | None]
    seconds: float
    resumed_from: int


def fine_tune(init_from: Path, *, grasps: Path | list[Path] | None, hands_store: Path,
              embed_dir: Path,
              prior_dir: Path, split: ObjectSplit, annotation_free: list[str],
              prior_hands: list[str] | None, cfg: TrainConfig, out_dir: Path, resume_dir: Path,
              device: torch.device, project_root: Path,
              on_step: Callable[[int, dict], None] | None = None) -> FineTuned:
    """Train from ``init_from``'s weights on the study's training set; write ``out_dir``'s
    model, losses and metrics. ``prior_hands``: None = every hand of ``hands_store``."""
    data = build_training_set(grasps=grasps, hands_store=hands_store, embed_dir=embed_dir,
                              prior_dir=prior_dir, split=split, annotation_free=annotation_free,
                              prior_hands=prior_hands)
    base, info = load_model(init_from)
    held_out = set(info.meta.get("eval_objects", []))
    if held_out != set(split.evaluate):
        raise InputError(f"the model was trained with other held-out objects "
                         f"({sorted(held_out)[:5]}) than train.eval_objects / train.split_file "
                         f"say now ({sorted(split.evaluate)[:5]}): its evaluation would not be "
                         "on unseen objects", path=init_from,
                         fix="retrain it with the current split (dvc repro), or restore the "
                             "split it was trained with")
    check_compatible(info, init_from, link_latent=data.hands[0].latent.shape[1],
                     encoder_digest=data.sources["encoder_digest"])
    key = run_key(info.denoiser, info.diffusion, cfg, data, file_digest(init_from), device.type)
    resume = resume_dir / f"{key[:24]}.safetensors"
    torch.manual_seed(cfg.seed)
    result = train(data, info.denoiser, info.diffusion, cfg, checkpoint=resume, run_key=key,
                   device=device, init_weights=base.state_dict(), on_step=on_step)
    counts = data.counts()
    lineage = run_lineage(split.train, [h for h, c in counts.items() if c["gt"] > 0],
                          info.lineage, file_digest(init_from))
    meta = checkpoint_meta(data, cfg, result, hands_store=hands_store, split=split,
                           annotation_free=annotation_free, lineage=lineage,
                           init_from=relative_to_root(init_from, project_root),
                           device=device.type)
    dst = out_dir / MODEL_FILE
    save_model(dst, result.model, info.diffusion, meta)
    with atomic_path(out_dir / LOSSES_FILE) as tmp:
        tmp.write_text(losses_tsv(result))
    with atomic_path(out_dir / METRICS_FILE) as tmp:
        tmp.write_text(json.dumps(training_metrics(data, cfg, result), indent=2, sort_keys=True)
                       + "\n")
    resume.unlink(missing_ok=True)
    return FineTuned(dst, data, loss_tail(result), result.seconds, result.resumed_from)
