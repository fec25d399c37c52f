"""Shape-VAE checkpoints in safetensors: the project's own and TripoSG's released ``vae/``.

One layout for both: tensors named as in TripoSG (``encoder.*``, ``quant.*``, ``post_quant.*``,
``decoder.*``). The project's files carry their :class:`EncoderConfig` as JSON in the
safetensors metadata (key ``somo.encoder_config``); TripoSG's ``diffusion_pytorch_model
.safetensors`` has its ``config.json`` beside it instead. The configuration is resolved from,
in order: an explicit config, the file's metadata, a ``config.json`` next to the file, the tensor
shapes (width, layer count, latent channels; heads must then be given unless width is 512,
the released model's 8 heads).

The **encoder digest** (sha256 over the configuration and every ``encoder.*`` / ``quant.*``
tensor's name, dtype, shape and bytes) identifies a frozen encoder: ``embed`` keys its cache on
it, so a retrained or different encoder recomputes every embedding.
"""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from pipeline.core.atomic import atomic_path
from pipeline.core.errors import InputError
from pipeline.shape.encoder import EncoderConfig, ShapeVAE

ENCODER_PREFIXES = ("encoder.", "quant.")
CONFIG_KEY = "somo.encoder_config"
FORMAT_KEY = "format"
FORMAT = "somo.shape_vae"
RELEASED_HEADS = 8

# TripoSG config.json name → EncoderConfig field
_TRIPOSG_KEYS = {"width_encoder": "width", "num_attention_heads": "heads",
                 "num_layers_encoder": "layers", "latent_channels": "latent_channels",
                 "embed_frequency": "embed_frequency", "embed_include_pi": "embed_include_pi",
                 "width_decoder": "decoder_width", "num_layers_decoder": "decoder_layers"}


def config_from_triposg(cfg: dict, *, path: Path | None = None) -> EncoderConfig:
    """TripoSG's ``vae/config.json`` dict → EncoderConfig (num_tokens 2048, the pipeline's,
    unless the file names it)."""
    if cfg.get("in_channels", 3) != 3 or cfg.get("embedding_type", "frequency") != "frequency":
        raise InputError("config.json describes a VAE this loader does not implement "
                         f"(in_channels {cfg.get('in_channels')}, embedding_type "
                         f"{cfg.get('embedding_type')})", path=path,
                         fix="use a TripoSG VAE config (in_channels 3, frequency embedding)")
    kw = {f: cfg[k] for k, f in _TRIPOSG_KEYS.items() if k in cfg}
    kw.update({k: cfg[k] for k in ("num_tokens", "num_points") if k in cfg})  # ours only
    return EncoderConfig(**kw)


def config_to_triposg(cfg: EncoderConfig) -> dict:
    """EncoderConfig → TripoSG-style config.json (plus ``num_tokens``/``num_points``)."""
    out = {k: getattr(cfg, f) for k, f in _TRIPOSG_KEYS.items()}
    out.update(in_channels=3, embedding_type="frequency", num_tokens=cfg.num_tokens,
               num_points=cfg.num_points, _class_name="TripoSGVAEModel")
    return out


def encoder_digest(state: dict[str, torch.Tensor], cfg: EncoderConfig) -> str:
    """sha256 of the configuration + the encoder/quant tensors (names, dtypes, shapes, bytes)."""
    h = hashlib.sha256(json.dumps(cfg.to_dict(), sort_keys=True).encode())
    for k in sorted(k for k in state if k.startswith(ENCODER_PREFIXES)):
        t = state[k].detach().to("cpu").contiguous()
        h.update(f"{k}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def save_checkpoint(path: Path, model: ShapeVAE, *, encoder_only: bool = False,
                    metadata: dict[str, str] | None = None) -> str:
    """Write ``model`` (or only its encoder + quant) to ``path`` atomically; returns the
    encoder digest. ``metadata`` values must be strings (safetensors' rule)."""
    state = {k: v.detach().to("cpu").contiguous() for k, v in model.state_dict().items()
             if not encoder_only or k.startswith(ENCODER_PREFIXES)}
    meta = {FORMAT_KEY: FORMAT, CONFIG_KEY: json.dumps(model.config.to_dict(), sort_keys=True)}
    digest = encoder_digest(state, model.config)
    meta["somo.encoder_digest"] = digest
    meta.update(metadata or {})
    with atomic_path(Path(path)) as tmp:
        save_file(state, str(tmp), metadata=meta)
    return digest


def _open(path: Path):
    if not path.is_file():
        raise InputError("no such checkpoint file", path=path,
                         fix="give the path of a .safetensors file")
    try:
        return safe_open(str(path), framework="pt", device="cpu")
    except Exception as e:  # safetensors raises its own error types for bad headers
        raise InputError(f"not a readable safetensors file ({type(e).__name__}: {e})",
                         path=path, fix="give a .safetensors checkpoint") from None


def _infer_config(shapes: dict[str, tuple[int, ...]], heads: int | None, path: Path
                  ) -> EncoderConfig:
    try:
        width, in_dim = shapes["encoder.proj_in.weight"]
        latent = shapes["quant.weight"][0] // 2
    except KeyError as e:
        raise InputError(f"the file has no {e.args[0]!r} tensor: not a TripoSG-layout VAE",
                         path=path, fix="give a TripoSG VAE checkpoint (encoder.* tensors)") from None
    blocks = {int(m.group(1)) for k in shapes
              if (m := re.match(r"encoder\.blocks\.(\d+)\.", k))}
    freq = (in_dim - 3 - 3) // 6
    if heads is None:
        if width != 512:
            raise InputError(f"cannot tell the attention head count of a width-{width} encoder "
                             "from its tensors", path=path,
                             fix="pass --heads N (or put a config.json beside the file)")
        heads = RELEASED_HEADS
    return EncoderConfig(width=width, heads=heads, layers=max(blocks), latent_channels=latent,
                         embed_frequency=freq)


def resolve_config(path: Path, *, config: EncoderConfig | None = None, heads: int | None = None
                   ) -> EncoderConfig:
    """The EncoderConfig of the checkpoint at ``path`` (see the module docstring's order)."""
    if config is not None:
        return config
    f = _open(path)
    meta = f.metadata() or {}
    try:
        if CONFIG_KEY in meta:
            return EncoderConfig.from_dict(json.loads(meta[CONFIG_KEY]))
        side = path.parent / "config.json"
        if side.is_file():
            cfg = config_from_triposg(json.loads(side.read_text()), path=side)
            return cfg if heads is None else EncoderConfig(**{**cfg.to_dict(), "heads": heads})
    except (ValueError, TypeError) as e:
        raise InputError(f"bad encoder configuration ({e})", path=path,
                         fix="rewrite the checkpoint with `somo-data encoder load`") from None
    shapes = {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()
              if k.startswith(ENCODER_PREFIXES)}
    return _infer_config(shapes, heads, path)


def read_encoder_tensors(path: Path) -> dict[str, torch.Tensor]:
    """Only the ``encoder.*`` and ``quant.*`` tensors of a safetensors file (the decoder half
    of a full VAE file is never read into memory)."""
    f = _open(path)
    return {k: f.get_tensor(k) for k in f.keys() if k.startswith(ENCODER_PREFIXES)}


def _strict_load(model: ShapeVAE, state: dict[str, torch.Tensor], path: Path) -> None:
    want = model.state_dict()
    missing = sorted(set(want) - set(state))
    extra = sorted(set(state) - set(want))
    bad = sorted(k for k in set(want) & set(state) if tuple(want[k].shape) != tuple(state[k].shape))
    if missing or extra or bad:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing (e.g. {missing[0]})")
        if extra:
            parts.append(f"{len(extra)} unexpected (e.g. {extra[0]})")
        if bad:
            k = bad[0]
            parts.append(f"{len(bad)} of another shape (e.g. {k}: {tuple(state[k].shape)} vs "
                         f"{tuple(want[k].shape)})")
        raise InputError("the checkpoint's tensors do not match the encoder configuration: "
                         + "; ".join(parts), path=path,
                         fix="check --heads / the config.json beside the file, or re-export it")
    model.load_state_dict({k: v.to(torch.float32) for k, v in state.items()}, strict=True)


def load_encoder(path: Path, *, config: EncoderConfig | None = None, heads: int | None = None
                 ) -> tuple[ShapeVAE, str]:
    """A frozen encoder (eval mode, no grad) from any TripoSG-layout file; returns
    (model without decoder, encoder digest)."""
    path = Path(path)
    cfg = resolve_config(path, config=config, heads=heads)
    state = read_encoder_tensors(path)
    model = ShapeVAE(cfg, decoder=False)
    _strict_load(model, state, path)
    model.eval().requires_grad_(False)
    return model, encoder_digest(model.state_dict(), cfg)


def load_vae(path: Path) -> tuple[ShapeVAE, dict[str, str]]:
    """A full project checkpoint (encoder + decoder) and its metadata."""
    path = Path(path)
    cfg = resolve_config(path)
    f = _open(path)
    state = {k: f.get_tensor(k) for k in f.keys()}
    model = ShapeVAE(cfg, decoder=True)
    _strict_load(model, state, path)
    return model, dict(f.metadata() or {})


def checkpoint_metadata(path: Path) -> dict[str, str]:
    """The safetensors metadata of ``path`` (empty for files without any)."""
    return dict(_open(Path(path)).metadata() or {})
