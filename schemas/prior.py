"""Schema of the ``prior`` stage output: ``<prior.dir>/<hand>.zarr``, one store per hand.

``poses[n, l] = [t (3) m, axis-angle r (3) rad]`` of token link ``link_names[l]`` in the frame of
a root placed at the origin with a random orientation; ``q[n]`` the joint vector (canonical order,
``joint_names``, mimic included and consistent). Chunked along N.
"""

from __future__ import annotations

from schemas.core import ArraySpec, AttrSpec, GroupSpec

PRIOR_STORE = GroupSpec(
    kind="somo.prior",
    version=1,
    arrays=(
        ArraySpec("poses", "float32", ("N", "L", 6), "token-link poses [t m, axis-angle rad]"),
        ArraySpec("q", "float32", ("N", "J"), "joint vectors, canonical order"),
    ),
    attrs=(
        AttrSpec("hand", str, doc="hand name"),
        AttrSpec("link_names", list, "L", "token links"),
        AttrSpec("joint_names", list, "J", "joint order of q"),
        AttrSpec("hand_content_hash", str, doc="content hash of the hand folder used"),
        AttrSpec("config", dict, doc="alpha_low, alpha_high, sigma, root_rotation, n, seed"),
        AttrSpec("config_hash", str, doc="sha256 of config + hand hash; a rerun with the same "
                                          "hash is skipped"),
    ),
)
