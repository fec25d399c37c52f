"""Schema of the ``embed`` stage outputs: ``<embed.dir>/hands/<hand>.zarr`` and
``<embed.dir>/objects/<object id>.zarr``, one store per hand and per object.

Latents are the frozen encoder's posterior means (C = 64 channels). Link tokens are computed in
each link's own frame after normalising its K points to the unit ball (``center``, ``scale``:
``x_unit = (x − center) / scale``, metres). Object tokens likewise in the object frame;
``center`` is c_O and ``scale`` s_O of SOMO §3.2. Beside the full-cloud tokens: one-side partial
views (evaluation on partial observations) and seeded subsets of the surface (training
augmentation), each normalised by its own points. ``cache_key`` = sha256 of (input arrays,
encoder digest, embedding parameters, schema version): a rerun with an equal key is skipped.
"""

from __future__ import annotations

from schemas.core import ArraySpec, AttrSpec, GroupSpec

_COMMON_ATTRS = (
    AttrSpec("encoder_digest", str, doc="sha256 of the encoder configuration + tensors"),
    AttrSpec("encoder_config", dict, doc="EncoderConfig of the encoder used"),
    AttrSpec("config", dict, doc="embedding parameters (tokens, pooling, points, seed, views)"),
    AttrSpec("input_hash", str, doc="sha256 of the input point arrays"),
    AttrSpec("cache_key", str, doc="sha256 of input hash + encoder digest + config + schema"),
)

HAND_EMBEDDING = GroupSpec(
    kind="somo.embed.hand",
    version=1,
    arrays=(
        ArraySpec("link_latent", "float32", ("L", "C"), "one latent token per token link"),
        ArraySpec("link_center", "float64", ("L", 3), "unit-ball centre, link frame, m"),
        ArraySpec("link_scale", "float64", ("L",), "unit-ball radius, m"),
    ),
    attrs=(
        AttrSpec("hand", str, doc="hand name"),
        AttrSpec("link_names", list, "L", "token links, in the hands store's order"),
        AttrSpec("hand_content_hash", str, doc="content hash of the hand folder"),
        *_COMMON_ATTRS,
    ),
)

OBJECT_EMBEDDING = GroupSpec(
    kind="somo.embed.object",
    version=2,
    arrays=(
        ArraySpec("tokens", "float32", ("P", "C"), "patch latent tokens of the whole cloud"),
        ArraySpec("token_xyz", "float32", ("P", 3), "patch query positions, unit-ball frame"),
        ArraySpec("center", "float64", (3,), "c_O: unit-ball centre, object frame, m"),
        ArraySpec("scale", "float64", (1,), "s_O: unit-ball radius, m"),
        ArraySpec("partial_tokens", "float32", ("V", "P", "C"),
                  "patch tokens of V one-side partial views (V may be 0)"),
        ArraySpec("partial_xyz", "float32", ("V", "P", 3), "their query positions, unit-ball "
                                                           "frame of each view"),
        ArraySpec("partial_direction", "float64", ("V", 3),
                  "unit direction; points beyond the plane through the keep-quantile removed"),
        ArraySpec("partial_center", "float64", ("V", 3), "each view's own c_O, object frame, m"),
        ArraySpec("partial_scale", "float64", ("V",), "each view's own s_O, m"),
        ArraySpec("subset_tokens", "float32", ("S", "P", "C"),
                  "patch tokens of S more seeded point subsets of the whole surface (training "
                  "augmentation: SOMO draws a new point set per iteration; S may be 0)"),
        ArraySpec("subset_center", "float64", ("S", 3), "each subset's own c_O, object frame, m"),
        ArraySpec("subset_scale", "float64", ("S",), "each subset's own s_O, m"),
    ),
    attrs=(
        AttrSpec("object_id", str, doc="object id (dataset+name)"),
        AttrSpec("mesh_hash", str, doc="objects store mesh hash"),
        *_COMMON_ATTRS,
    ),
)
