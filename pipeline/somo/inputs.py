"""What sampling from a checkpoint needs, read and checked together: the model, the hands (store
entries and link tokens), the objects (token sets), and that the checkpoint was made for these
embeddings (link-latent width, encoder digest)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from pipeline.core.errors import ParamsError
from pipeline.hands.store import StoredHand, read_hand, require_hands
from pipeline.objects.store import require_objects
from pipeline.somo.checkpoint import ModelInfo, check_compatible, load_model
from pipeline.somo.dataset import (
    HandTokens,
    ObjectTokenSets,
    encoder_digest_of,
    read_hand_tokens,
    read_object_token_sets,
)
from pipeline.somo.denoiser import SomoDenoiser


@dataclass
class SamplingInputs:
    """A loaded checkpoint and the hands / objects it will be sampled for (in this order)."""

    checkpoint: Path
    model: SomoDenoiser
    info: ModelInfo
    hands: list[str]
    stored: dict[str, StoredHand]
    tokens: list[HandTokens]
    objects: list[str]
    sets: list[ObjectTokenSets]

    @property
    def unseen(self) -> list[str]:
        """Hands the checkpoint never saw, not even in its prior path."""
        return [h for h in self.hands if h not in self.info.hands]

    def annotation_free(self, hand: str) -> bool:
        """Labelled annotation-free by the checkpoint and in no GT of its lineage."""
        return bool(self.info.hands.get(hand, {}).get("annotation_free")) and \
            hand not in self.info.lineage["gt_hands"]


def load_sampling_inputs(checkpoint: Path, *, hands_store: Path, objects_store: Path,
                         embed_dir: Path, hands: list[str] | None = None,
                         objects: list[str] | None = None, partial_view: int = -1,
                         device: torch.device | str = "cpu") -> SamplingInputs:
    """The checkpoint and its hands (default: every hand of the store) and objects (default:
    the checkpoint's evaluation objects), checked: every hand and object in its store, an
    embedding for each, the checkpoint made for these embeddings, ``partial_view`` (−1 = full
    clouds) among every object's views."""
    model, info = load_model(checkpoint, device)
    names = list(hands) if hands else require_hands(None, hands_store)
    require_hands(names, hands_store)
    ids = list(objects) if objects else list(info.meta["eval_objects"])
    if not ids:
        raise ParamsError("the checkpoint has no evaluation objects", path=checkpoint,
                          fix="pass --object ID (or set train.eval_objects and retrain)")
    require_objects(ids, objects_store)
    stored = {h: read_hand(hands_store, h) for h in names}
    tokens = [read_hand_tokens(embed_dir, h, list(stored[h].attrs["link_names"])) for h in names]
    sets = [read_object_token_sets(embed_dir, o) for o in ids]
    check_compatible(info, checkpoint, link_latent=tokens[0].latent.shape[1],
                     encoder_digest=encoder_digest_of(tokens, sets))
    for s in sets:
        if partial_view >= len(s.partial_scale):
            raise ParamsError(f"partial view {partial_view}: object {s.object_id!r} has "
                              f"{len(s.partial_scale)} partial views",
                              fix="choose a view below embed.partial_views, or -1")
    return SamplingInputs(Path(checkpoint), model, info, names, stored, tokens, ids, sets)
