"""Local pretraining of the shape encoder: its loss falls and it reconstructs held-out shapes far
better than the untrained model; the link-neighbour figures have known answers.

A short run of the real trainer on a small real corpus (pybullet_data meshes, generated hands and
objects; ``pipeline/shape/corpus.py``). What is asserted holds on any machine: a short CPU run's
exact figures differ between machines (multi-threaded float kernels), and its margin over the
fair baseline — the same decoder trained with the same budget on a frozen random encoder — is
too small to assert (measured on two machines: IoU 0.39 vs 0.30 and 0.30 vs 0.33). That
comparison, over several seeds, is ``python bench/encoder.py``; the default run's figures are in
artifacts/encoder/encoder.json. So is the fingertip-neighbour figure on the hands of ../shared:
it was asserted here against chance (83 % vs 23 %), but a *random* frozen encoder reaches 79 %,
so the test could not fail for an encoder that learned nothing; ``bench/encoder.py`` reports
pretrained against random side by side.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.shape.corpus import CorpusConfig, build_corpus, split_holdout
from pipeline.shape.encoder import ShapeVAE, preset
from pipeline.shape.evaluation import tip_palm_separation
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


def test_tip_palm_separation_known_answers():
    """The link-neighbour figures of ``bench/encoder.py`` on latents built by hand. Three hands;
    tokens 0 = palm, the others fingertips. In ``clustered`` every fingertip points along e1
    (± a little) and every palm along e2: each fingertip's nearest foreign link is a fingertip,
    and a foreign fingertip is closer than the foreign palm. In ``swapped`` the fingertips point
    along the palms' direction of the other hands and vice versa: never."""
    e1, e2 = np.eye(4)[0], np.eye(4)[1]
    roles = {"a": ([1, 2], 0), "b": ([1, 2, 3], 0), "c": ([1], 0)}
    clustered = {h: np.stack([e2] + [e1 + 0.01 * (i + 1) * np.eye(4)[2] for i in range(len(t))])
                 for h, (t, _) in roles.items()}
    r = tip_palm_separation(clustered, roles)
    assert (r.n_hands, r.n_tips) == (3, 6)
    assert r.nn_tip == 1.0 and r.tip_closer == 1.0
    # chance: fingertips / links of the other hands, per fingertip: a (b, c: 4 of 6), b (a, c:
    # 3 of 5), c (a, b: 5 of 7) → mean over the 6 fingertips
    want = (2 * 4 / 6 + 3 * 3 / 5 + 1 * 5 / 7) / 6
    assert r.chance_nn_tip == pytest.approx(want)
    assert r.mean_tip_tip == pytest.approx(0.0, abs=1e-3) and r.mean_tip_palm == pytest.approx(1.0)
    # rotated: hand a's fingertips along e1 and palm e2, b's along e2 / e3, c's along e3 / e1:
    # every fingertip lies on another hand's palm direction and is orthogonal to the rest
    e3 = np.eye(4)[2]
    rotated = {"a": np.stack([e2, e1, e1]), "b": np.stack([e3, e2, e2, e2]),
               "c": np.stack([e1, e3])}
    r = tip_palm_separation(rotated, roles)
    assert r.tip_closer == 0.0 and r.nn_tip == 0.0
