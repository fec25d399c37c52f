"""Is a link-embedding space plausible? Fingertips of different hands should be neighbours.

Roles come from the kinematic tree only (no link names): the **palm** is
``pipeline/hand_model.palm_link``; **fingertips** are the token links with no token link below
them (leaves of the token tree), other than the palm. Distances are cosine distances between
link tokens (C,) of *different* hands.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.hands.model import HandModel, palm_link


def link_roles(hand: HandModel) -> tuple[list[int], int]:
    """(fingertip token indices, palm token index) of ``hand``."""
    parents = {int(p) for p in hand.token_parent if p >= 0}
    palm = hand.token_links.index(palm_link(hand))
    tips = [i for i in range(len(hand.token_links)) if i not in parents and i != palm]
    return tips, palm


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


@dataclass(frozen=True)
class SeparationReport:
    """tip_closer: fraction of (fingertip of hand A, hand B ≠ A) pairs where the nearest of B's
    fingertips is closer than B's palm; nn_tip: fraction of fingertips whose nearest link among
    all other hands' links is a fingertip; chance_nn_tip: that fraction for a random pick
    (fingertips / all links of the other hands); mean_tip_tip, mean_tip_palm: mean cosine
    distances across hands."""

    tip_closer: float
    nn_tip: float
    chance_nn_tip: float
    mean_tip_tip: float
    mean_tip_palm: float
    n_hands: int
    n_tips: int


def tip_palm_separation(latents: dict[str, np.ndarray], roles: dict[str, tuple[list[int], int]]
                        ) -> SeparationReport:
    """latents: hand → (L, C) link tokens; roles: hand → ``link_roles(hand)``."""
    hands = sorted(latents)
    z = {h: _unit(np.asarray(latents[h], dtype=np.float64)) for h in hands}
    closer, nn_tip, chance, tt, tp = [], [], [], [], []
    for a in hands:
        tips_a, _ = roles[a]
        others = [h for h in hands if h != a]
        pool = np.concatenate([z[h] for h in others])
        is_tip = np.concatenate([np.isin(np.arange(len(z[h])), roles[h][0]) for h in others])
        for t in tips_a:
            v = z[a][t]
            d_all = 1.0 - pool @ v
            nn_tip.append(bool(is_tip[int(np.argmin(d_all))]))
            chance.append(float(is_tip.mean()))
            for b in others:
                tips_b, palm_b = roles[b]
                if not tips_b:
                    continue
                d_tips = 1.0 - z[b][tips_b] @ v
                d_palm = 1.0 - float(z[b][palm_b] @ v)
                closer.append(bool(d_tips.min() < d_palm))
                tt.append(float(d_tips.mean()))
                tp.append(d_palm)
    return SeparationReport(float(np.mean(closer)), float(np.mean(nn_tip)), float(np.mean(chance)),
                            float(np.mean(tt)), float(np.mean(tp)), len(hands),
                            sum(len(roles[h][0]) for h in hands))
