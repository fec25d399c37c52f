"""SOMO checkpoints (safetensors, written atomically).

- **Model checkpoint** (``train.out``, the ``train`` stage's output): the denoiser's weights and,
  in the safetensors metadata, everything needed to use them honestly — the denoiser and
  diffusion configurations, the training configuration, the prior's reference scale, the hands
  it was trained on (GT / prior path, link names), and the digests of what it was made from:
  each hand's content hash in the hands store, the encoder digest of the embeddings, the
  training data digest. :func:`load_model` checks a checkpoint against the embeddings it will
  be used with.
- **Resume state** (``train.resume_dir``): weights, the Adam state, the LR scheduler, the torch
  generator's state and the loss history, keyed by the run's key; a killed run restarts from it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, safe_open, save_file

from pipeline.core.atomic import atomic_path
from pipeline.core.errors import InputError, SchemaError
from pipeline.somo.config import DenoiserConfig, DiffusionConfig
from pipeline.somo.denoiser import SomoDenoiser
from schemas.model import FORMAT, parse_model_meta

META_KEY = "somo.model"          # JSON: configs, hands, digests, lineage (schemas/model.py)


# --------------------------------------------------------------------------- model checkpoint


@dataclass(frozen=True)
class ModelInfo:
    """What a model checkpoint says of itself (its metadata, parsed)."""

    denoiser: DenoiserConfig
    diffusion: DiffusionConfig
    meta: dict[str, Any]

    @property
    def hands(self) -> dict[str, dict]:
        """hand → {"links": [...], "gt": int, "prior": bool, "annotation_free": bool,
        "content_hash": str} (schemas/model.py HAND_FIELDS)."""
        return self.meta["hands"]

    @property
    def lineage(self) -> dict[str, list[str]]:
        """{"train_objects", "gt_hands", "checkpoints"}: over this run and every checkpoint it
        descends from (schemas/model.py LINEAGE_FIELDS)."""
        return self.meta["lineage"]

    @property
    def encoder_digest(self) -> str:
        return self.meta["encoder_digest"]

    @property
    def s_ref(self) -> float:
        return float(self.meta["s_ref"])


def save_model(path: Path, model: SomoDenoiser, diffusion: DiffusionConfig,
               meta: dict[str, Any]) -> None:
    """Write the weights + metadata (``meta``: hands, digests, s_ref, training config)."""
    full = {"format": FORMAT, "denoiser": model.cfg.to_dict(), "diffusion": diffusion.to_dict(),
            **meta}
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    with atomic_path(Path(path)) as tmp:
        save_file(tensors, str(tmp), metadata={META_KEY: json.dumps(full, sort_keys=True)})


def read_model_info(path: Path) -> ModelInfo:
    """A model checkpoint's metadata, without its weights (SchemaError when not one)."""
    path = Path(path)
    if not path.is_file():
        raise InputError("model checkpoint does not exist", path=path,
                         fix="run `somo-data train` or pass --checkpoint FILE")
    try:
        with safe_open(str(path), framework="pt") as f:
            raw = (f.metadata() or {}).get(META_KEY)
    except (SafetensorError, OSError) as e:
        raise SchemaError(f"not a safetensors file ({str(e)[:80]})", path=path,
                          fix="pass a checkpoint written by `somo-data train`") from None
    if raw is None:
        raise SchemaError("not a SOMO model checkpoint (no somo.model metadata)", path=path,
                          fix="pass a checkpoint written by `somo-data train`")
    meta = parse_model_meta(raw, path)
    configs = []
    for key, cls in (("denoiser", DenoiserConfig), ("diffusion", DiffusionConfig)):
        try:
            configs.append(cls.from_dict(meta[key]))
        except (InputError, TypeError, ValueError) as e:
            what = e.what if isinstance(e, InputError) else str(e)
            raise SchemaError(f"model metadata field {key} is not a {cls.__name__} ({what})"
                              [:300], path=path, fix="retrain with `somo-data train`") from None
    return ModelInfo(configs[0], configs[1], meta)


def load_model(path: Path, device: torch.device | str = "cpu"
               ) -> tuple[SomoDenoiser, ModelInfo]:
    """The denoiser (eval mode) and its :class:`ModelInfo`."""
    info = read_model_info(path)
    model = SomoDenoiser(info.denoiser)
    try:
        weights = load_file(str(path))
    except (SafetensorError, OSError) as e:
        raise SchemaError(f"the weights cannot be read ({str(e)[:80]})", path=path,
                          fix="the file is damaged: retrain or restore it") from None
    try:
        model.load_state_dict(weights, strict=True)
    except RuntimeError as e:
        raise SchemaError(f"weights do not fit the configuration it records "
                          f"({str(e).splitlines()[0][:100]})", path=path,
                          fix="retrain with `somo-data train`") from None
    return model.to(device).eval(), info


def check_compatible(info: ModelInfo, path: Path, *, link_latent: int, encoder_digest: str
                     ) -> None:
    """SchemaError unless the checkpoint was made for embeddings like these (width, encoder)."""
    if info.denoiser.link_latent != link_latent:
        raise SchemaError(f"the checkpoint's link-latent width is {info.denoiser.link_latent}, "
                          f"the embeddings' {link_latent}", path=path,
                          fix="retrain on these embeddings (somo-data train)")
    if info.encoder_digest != encoder_digest:
        raise SchemaError(f"the checkpoint was trained on embeddings of encoder "
                          f"{info.encoder_digest[:12]}…, these come from "
                          f"{encoder_digest[:12]}…", path=path,
                          fix="retrain on these embeddings, or embed with the encoder it used")


# --------------------------------------------------------------------------- resume state


@dataclass
class TrainState:
    """Everything a training run needs to continue exactly where it stopped."""

    run_key: str
    step: int
    model: dict[str, torch.Tensor]
    optimizer: dict
    scheduler: dict
    generator: torch.Tensor
    history: np.ndarray


def save_train_state(path: Path, state: TrainState) -> None:
    """Write a resume state (safetensors: tensors; JSON metadata: the rest), atomically."""
    tensors = {f"model.{k}": v.detach().cpu().contiguous() for k, v in state.model.items()}
    opt_meta = {"param_groups": state.optimizer["param_groups"], "state": {}}
    for i, st in state.optimizer["state"].items():
        opt_meta["state"][str(i)] = []
        for k, v in st.items():
            tensors[f"optim.{i}.{k}"] = v.detach().cpu().contiguous()
            opt_meta["state"][str(i)].append(k)
    tensors["rng"] = state.generator.contiguous()
    tensors["history"] = torch.from_numpy(np.ascontiguousarray(state.history, np.float64))
    meta = {"run_key": state.run_key, "step": str(state.step),
            "optimizer": json.dumps(opt_meta), "scheduler": json.dumps(state.scheduler)}
    with atomic_path(Path(path)) as tmp:
        save_file(tensors, str(tmp), metadata=meta)


def load_train_state(path: Path, run_key: str) -> TrainState | None:
    """The resume state at ``path`` when it belongs to ``run_key`` (else None)."""
    path = Path(path)
    if not path.is_file():
        return None
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
        if meta.get("run_key") != run_key:
            return None
        t = load_file(str(path))
    except (SafetensorError, OSError, ValueError):
        return None                       # unreadable: start again
    opt_meta = json.loads(meta["optimizer"])
    state = {int(i): {k: t[f"optim.{i}.{k}"] for k in keys}
             for i, keys in opt_meta["state"].items()}
    model = {k[len("model."):]: v for k, v in t.items() if k.startswith("model.")}
    return TrainState(run_key, int(meta["step"]), model,
                      {"state": state, "param_groups": opt_meta["param_groups"]},
                      json.loads(meta["scheduler"]), t["rng"], t["history"].numpy())
