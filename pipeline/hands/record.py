"""Everything the ``hands`` stage stores about one hand, computed from its folder.

Pure computation (no writing): :func:`compute_hand_record` loads the link meshes, samples K points
per token link, derives closing directions and the canonical open/closed vectors, and adds the
checks a user wants to see (:attr:`HandRecord.warnings`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from pipeline.hands.closing import closing_directions
from pipeline.hands.kinematics import HandKinematics
from pipeline.hands.links import MeshCache, link_mesh, link_seed, sample_link_surface
from pipeline.hands.mesh_paths import MeshResolver
from pipeline.hands.model import HandModel, palm_link

# A token link this many times larger than the median link is probably not part of the grasping
# hand (a stand, a mount, a long forearm): say so, and how to exclude it.
OVERSIZE_RATIO = 5.0


@dataclass(frozen=True)
class HandRecord:
    """Per-hand arrays (see ``schemas/hands.py`` for shapes, frames and units)."""

    hand: HandModel
    link_points: np.ndarray      # (L, K, 6) float32
    link_centroid: np.ndarray    # (L, 3)
    link_radius: np.ndarray      # (L,)
    link_extent: np.ndarray      # (L, 3)
    closing_sign: np.ndarray     # (J,) int8
    q_open: np.ndarray           # (J,) float32
    q_closed: np.ndarray         # (J,) float32
    n_points: int
    seed: int
    warnings: tuple[str, ...]
    mesh_sizes: tuple[tuple[str, int, int], ...] = ()   # (mesh file, vertices, faces) as loaded


def compute_hand_record(hand: HandModel, *, n_points: int = 512, seed: int = 0) -> HandRecord:
    """Sample the token links of ``hand`` and derive its canonical configurations."""
    cache = MeshCache(MeshResolver(hand.source.hand_dir, hand.source.urdf_path))
    link_map = hand.robot.link_map
    surfaces = []
    for name in hand.token_links:
        mesh = link_mesh(link_map[name], cache)
        assert mesh is not None  # token links have geometry by construction
        surfaces.append(sample_link_surface(mesh, n_points, link_seed(seed, name)))
    points = np.stack([np.concatenate([s.points, s.normals], axis=1) for s in surfaces])
    radius = np.array([s.radius for s in surfaces])
    warnings = list(hand.warnings)
    if cache.not_urdf_relative:
        fn, found = next(iter(cache.not_urdf_relative.items()))
        warnings.append(f"{len(cache.not_urdf_relative)} mesh path(s) are not relative to the "
                        f"URDF's folder and were found in a parent folder (e.g. {fn!r} → "
                        f"{found}); other tools may not find them")
    med = float(np.median(radius))
    for name, r in zip(hand.token_links, radius):
        if len(radius) > 2 and r > OVERSIZE_RATIO * med:
            warnings.append(f"link {name!r} is {r / med:.1f}× the median link size "
                            f"({2 * r:.3f} m across); if it is a stand, mount or forearm, exclude "
                            "it in hand.yaml (exclude_links: [...])")
    kin = HandKinematics(hand.kinematic_spec(), dtype=torch.float64)
    sub = points[:, :: max(1, n_points // 64), :3]
    palm = palm_link(hand)
    sign, q_open, q_closed = closing_directions(
        kin, sub, hand.token_links.index(palm) if palm in hand.token_links else None)
    for n, s in zip(hand.dof_names, sign[kin.dof_index.numpy()]):
        if s == 0:
            warnings.append(f"joint {n!r}: no closing direction found (its motion does not change "
                            "the hand's spread)")
    return HandRecord(hand, points, np.stack([s.centroid for s in surfaces]), radius,
                      np.stack([s.extent for s in surfaces]), sign, q_open, q_closed, n_points,
                      seed, tuple(warnings), cache.sizes(hand.source.hand_dir))
