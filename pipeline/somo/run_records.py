"""What a training run writes beside its weights, the same for ``train`` and for every caller
that fine-tunes (``design``): the run's key (what it is: configurations, data, initial weights,
device — the resume state is kept under it), the checkpoint's metadata (hands, digests, split,
lineage, ``s_ref``), the loss history as TSV and the metrics summary."""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import numpy as np

from pipeline.hands.store import read_hand
from pipeline.somo.config import DenoiserConfig, DiffusionConfig, TrainConfig
from pipeline.grasps.splits import ObjectSplit
from pipeline.somo.dataset import TrainingSet
from pipeline.somo.denoiser import count_parameters
from pipeline.somo.lineage import is_annotation_free
from pipeline.somo.train import LOG_COLUMNS, TrainResult


def run_key(model_cfg: DenoiserConfig, diffusion: DiffusionConfig, cfg: TrainConfig,
            data: TrainingSet, init_digest: str | None, device: str) -> str:
    """sha256 of what a run is; a resume state of another key is not resumed."""
    run = {"denoiser": model_cfg.to_dict(), "diffusion": diffusion.to_dict(),
           "train": cfg.to_dict(), "data": data.digest(), "init": init_digest,
           "device": device}
    return hashlib.sha256(json.dumps(run, sort_keys=True).encode()).hexdigest()


def file_digest(path: Path) -> str:
    """sha256 of a file's bytes (the initial checkpoint of a fine-tuning run)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def loss_tail(result: TrainResult, n: int = 100) -> dict[str, float | None]:
    """Mean of each loss column over the last ``n`` steps (None where it never had a value)."""
    hist = result.history
    tail = hist[-min(len(hist), n):]
    return {c: float(np.nanmean(tail[:, k])) if np.isfinite(tail[:, k]).any() else None
            for k, c in enumerate(LOG_COLUMNS) if c != "step"}


def checkpoint_meta(data: TrainingSet, cfg: TrainConfig, result: TrainResult, *,
                    hands_store: Path, split: ObjectSplit, annotation_free: list[str],
                    lineage: dict[str, list[str]], init_from: str | None, device: str) -> dict:
    """The metadata :func:`pipeline.somo.checkpoint.save_model` stores with the weights
    (schemas/model.py). ``lineage``: :func:`pipeline.somo.lineage.run_lineage` of this run; a
    hand is labelled annotation-free only when no checkpoint of it saw the hand's GT."""
    counts = data.counts()
    hands_meta = {}
    for h in data.hands:
        sh = read_hand(hands_store, h.name)
        hands_meta[h.name] = {"links": list(h.link_names), "gt": counts[h.name]["gt"],
                              "prior": counts[h.name]["prior"] > 0,
                              "annotation_free": is_annotation_free(h.name, annotation_free,
                                                                    lineage),
                              "content_hash": sh.attrs["content_hash"]}
    return {"train": cfg.to_dict(), "s_ref": data.s_ref, "hands": hands_meta,
            "encoder_digest": data.sources["encoder_digest"], "data_digest": data.digest(),
            "sources": data.sources, "train_objects": list(split.train),
            "eval_objects": list(split.evaluate), "annotation_free": annotation_free,
            "lineage": lineage, "init_from": init_from,
            "steps_per_epoch": result.steps_per_epoch, "device": device}


def losses_tsv(result: TrainResult) -> str:
    """The loss history as TSV: the :data:`LOG_COLUMNS` then one ``loss_<hand>`` per hand."""
    header = list(LOG_COLUMNS) + [f"loss_{h}" for h in result.hands]
    lines = ["\t".join(header)]
    for row in result.history:
        lines.append("\t".join(str(int(v)) if k == 0 else ("" if math.isnan(v) else f"{v:.6g}")
                               for k, v in enumerate(row)))
    return "\n".join(lines) + "\n"


def training_metrics(data: TrainingSet, cfg: TrainConfig, result: TrainResult) -> dict:
    """``metrics.json`` of a run: steps, GT grasps, prior hands, parameters, seconds, the last
    100 steps' losses (overall and per hand)."""
    hist = result.history
    tail = hist[-min(len(hist), 100):]
    return {"steps": cfg.steps, "gt_grasps": len(data.gt_hand),
            "prior_hands": len(data.prior_poses), "parameters": count_parameters(result.model),
            "seconds": round(result.seconds, 1), "loss_last100": loss_tail(result),
            "per_hand_loss_last100": {
                h: (float(np.nanmean(tail[:, len(LOG_COLUMNS) + i]))
                    if np.isfinite(tail[:, len(LOG_COLUMNS) + i]).any() else None)
                for i, h in enumerate(result.hands)}}
