"""Local pretraining of the shape encoder: its loss falls, it reconstructs held-out shapes far
better than the untrained model, and its link-embedding space puts fingertips of different real
hands together.

A short run of the real trainer on a small real corpus (pybullet_data meshes, generated hands and
objects; ``pipeline/shape/corpus.py``). What is asserted holds on any machine: a short CPU run's
exact figures differ between machines (multi-threaded float kernels), and its margin over the
fair baseline — the same decoder trained with the same budget on a frozen random encoder — is
too small to assert (measured on two machines: IoU 0.39 vs 0.30 and 0.30 vs 0.33). That
comparison, over several seeds, is ``python bench/encoder.py``; the default run's figures are in
artifacts/encoder/encoder.json.
"""

from __future__ import annotations

import pytest
import torch

from pipeline.hands.model import load_hand
from pipeline.hands.record import compute_hand_record
from pipeline.shape.corpus import CorpusConfig, build_corpus, split_holdout
from pipeline.shape.embedding import link_tokens
from pipeline.shape.encoder import ShapeVAE, preset
from pipeline.shape.evaluation import link_roles, tip_palm_separation
from pipeline.shape.pretraining import PretrainConfig, pretrain, reconstruction_metrics

HANDS = ["allegro", "barrett", "shadow", "cmap_allegro", "cmap_barrett", "cmap_ezgripper",
         "cmap_robotiq_3finger", "cmap_shadowhand"]
CFG = preset("tiny")
TRAIN = PretrainConfig(steps=300, batch=8, queries=512, point_counts=(512, 1024),
                       token_counts=(64, 128), warmup=20, seed=0)
EVAL = {"n_points": 1024, "num_tokens": 128, "truncation": TRAIN.truncation, "seed": 0}


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    cfg = CorpusConfig(n_random_objects=60, n_generated_hands=3, n_object_variants=1,
                       n_surface=2048, n_queries=4096, seed=0)
    records = build_corpus(cfg, tmp_path_factory.mktemp("corpus"))
    return split_holdout(records, fraction=0.15, seed=0)


@pytest.fixture(scope="module")
def trained(corpus):
    torch.set_num_threads(2)
    train, _ = corpus
    model, hist = pretrain(train, CFG, TRAIN)
    return model, hist


def test_pretraining_learns_held_out_shapes(corpus, trained):
    _, held = corpus
    assert len(held) >= 8 and {r.kind for r in held} == {"link", "object"}
    model, hist = trained
    torch.manual_seed(TRAIN.seed)
    untrained = ShapeVAE(CFG).eval()
    ours = reconstruction_metrics(model, held, **EVAL)
    init = reconstruction_metrics(untrained, held, **EVAL)
    print(f"held-out {len(held)}: pretrained {ours}, untrained {init}")
    assert sum(hist.sdf[-20:]) < 0.7 * sum(hist.sdf[:20])
    # the untrained decoder answers ~0 everywhere: a held-out shape's SDF error is its whole
    # truncated SDF; 300 steps cut it by far more than a third on every machine tried
    assert ours["sdf_l1"] < 0.75 * init["sdf_l1"]
    assert ours["iou_uniform"] > init["iou_uniform"] + 0.1


def _hand_latents(model: ShapeVAE, shared_hand) -> tuple[dict, dict]:
    latents, roles = {}, {}
    for name in HANDS:
        hand = load_hand(shared_hand(name))
        rec = compute_hand_record(hand, n_points=512, seed=0)
        latents[name] = link_tokens(model, rec.link_points, num_tokens=64).latent
        roles[name] = link_roles(hand)
    return latents, roles


@pytest.mark.shared
def test_fingertips_of_different_hands_are_neighbours(trained, shared_hand):
    model, _ = trained
    latents, roles = _hand_latents(model, shared_hand)
    r = tip_palm_separation(latents, roles)
    print(r)
    assert r.n_hands == len(HANDS) and r.n_tips >= 20
    # the nearest link among all other hands' links is a fingertip far more often than by chance
    # (measured 83 % vs 23 % chance; tip_closer, the stricter per-hand-pair test against the
    # palm, was 53 %: fingertips of different hands differ more than palms do — reported)
    assert r.nn_tip > r.chance_nn_tip + 0.3
