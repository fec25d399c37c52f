"""Shape encoder: throughput, pretrained vs untrained reconstruction, link-neighbour plausibility.

    python bench/encoder.py [--checkpoint artifacts/encoder/encoder.safetensors] [--no-baseline]
                            [--small-seeds N]

1. Throughput on this machine (torch threads as set, 2 cores here) at the checkpoint's preset:
   link clouds (512 points, ``embed.link_tokens`` queries, one hand's links per batch) and object
   clouds (``embed.object_points`` points, ``embed.object_tokens`` tokens, one per call), plus the
   released TripoSG configuration (random weights, 20,480 points, 2048 tokens) for scale.
2. Held-out reconstruction (the corpus split of ``encoder pretrain``): the pretrained VAE, the
   same VAE at initialisation, and the fair baseline — a decoder trained with the same budget on
   a frozen *random* encoder (``freeze_encoder``) — IoU and SDF L1.
3. Link-embedding neighbours on the hands of ../shared/assets/hands (never in the corpus):
   fingertips vs palms across hands (``pipeline/shape/evaluation.py``), pretrained vs random.
4. ``--small-seeds N``: the short run of ``tests/test_encoder_pretraining.py`` (300 steps on a
   small corpus) against the fair baseline with the same budget, for N training seeds — the
   margin a test cannot assert (it is a few hundredths of IoU and changes sign between
   machines), as mean ± std over seeds.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np
import torch
import yaml

from pipeline.hands.model import load_hand
from pipeline.hands.record import compute_hand_record
from pipeline.shape.checkpoint import load_encoder, load_vae
from pipeline.shape.embedding import link_tokens, object_tokens
from pipeline.shape.encoder import PRESETS, ShapeVAE
from pipeline.shape.evaluation import link_roles, tip_palm_separation
from pipeline.shape.pretraining import PretrainConfig, pretrain, reconstruction_metrics

SHARED_HANDS = ROOT.parent / "shared" / "assets" / "hands"


def throughput(model: ShapeVAE, params: dict) -> None:
    e = params["embed"]
    rng = np.random.default_rng(0)

    def cloud(n: int) -> np.ndarray:
        v = rng.normal(size=(n, 3))
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        return np.concatenate([0.02 * v, v], axis=1).astype(np.float32)

    links = np.stack([cloud(512) for _ in range(20)])
    link_tokens(model, links[:2], num_tokens=e["link_tokens"])        # warm-up
    t = time.perf_counter()
    for _ in range(5):
        link_tokens(model, links, num_tokens=e["link_tokens"])
    dt = time.perf_counter() - t
    print(f"  links (512 points, {e['link_tokens']} queries, batch 20): {100 / dt:.1f} links/s")
    obj = cloud(65536)
    object_tokens(model, obj, n_points=e["object_points"], num_tokens=e["object_tokens"])
    t = time.perf_counter()
    for i in range(10):
        object_tokens(model, obj, n_points=e["object_points"], num_tokens=e["object_tokens"],
                      seed=i)
    dt = time.perf_counter() - t
    print(f"  objects ({e['object_points']} points, {e['object_tokens']} tokens): "
          f"{10 / dt:.1f} clouds/s")
    torch.manual_seed(0)
    big = ShapeVAE(PRESETS["triposg"], decoder=False).eval()
    x = torch.from_numpy(cloud(20480))[None]
    with torch.no_grad():
        t = time.perf_counter()
        big.encode(x, num_tokens=2048)
        dt = time.perf_counter() - t
    print(f"  released config (random weights, 20,480 points, 2048 tokens): {dt:.1f} s/shape")


def reconstruction(ckpt: Path, report: dict, holdout: float, baseline: bool) -> None:
    from pipeline.shape.corpus import CorpusConfig, build_corpus, split_holdout

    pc = PretrainConfig.from_dict(report["pretrain"])
    corpus_cfg = {k: v for k, v in report["corpus"].items()
                  if k in CorpusConfig.__dataclass_fields__}
    records = build_corpus(CorpusConfig(**corpus_cfg), ROOT / ".cache" / "encoder_corpus")
    train, held = split_holdout(records, fraction=holdout, seed=pc.seed)
    model, _ = load_vae(ckpt)
    cfg = model.config
    ev = {"n_points": cfg.num_points, "num_tokens": cfg.num_tokens, "truncation": pc.truncation,
          "seed": pc.seed}
    rows = {"pretrained": reconstruction_metrics(model, held, **ev)}
    torch.manual_seed(pc.seed)
    rows["untrained (initialisation)"] = reconstruction_metrics(ShapeVAE(cfg).eval(), held, **ev)
    if baseline:
        t = time.perf_counter()
        frozen, _ = pretrain(train, cfg, PretrainConfig.from_dict(
            {**pc.to_dict(), "freeze_encoder": True}))
        rows[f"random frozen encoder + decoder trained {pc.steps} steps"] = \
            reconstruction_metrics(frozen, held, **ev)
        print(f"  (baseline trained in {time.perf_counter() - t:.0f} s)")
    print(f"  held-out shapes: {len(held)} of {len(records)}")
    print("  | encoder | IoU uniform | IoU near-surface | SDF L1 (band) |")
    print("  |---|---|---|---|")
    for k, m in rows.items():
        print(f"  | {k} | {m['iou_uniform']:.3f} | {m['iou_near']:.3f} | {m['sdf_l1']:.4f} |")


def neighbours(model: ShapeVAE, params: dict) -> None:
    if not SHARED_HANDS.is_dir():
        print("  ../shared/assets/hands absent: skipped")
        return
    torch.manual_seed(0)
    rand = ShapeVAE(model.config, decoder=False).eval()
    lat = {"pretrained": {}, "random": {}}
    roles = {}
    for d in sorted(SHARED_HANDS.iterdir()):
        hand = load_hand(d)
        rec = compute_hand_record(hand, n_points=params["hands"]["n_points"], seed=0)
        roles[d.name] = link_roles(hand)
        for k, m in (("pretrained", model), ("random", rand)):
            lat[k][d.name] = link_tokens(m, rec.link_points,
                                         num_tokens=params["embed"]["link_tokens"]).latent
    for k, v in lat.items():
        r = tip_palm_separation(v, roles)
        print(f"  {k}: {r.n_hands} hands, {r.n_tips} fingertips; nearest of the other hand's "
              f"tips closer than its palm {r.tip_closer:.1%}; nearest link a fingertip "
              f"{r.nn_tip:.1%} (chance {r.chance_nn_tip:.1%}); cosine tip–tip "
              f"{r.mean_tip_tip:.3f}, tip–palm {r.mean_tip_palm:.3f}")


def small_runs(n_seeds: int) -> None:
    """Pretrained vs frozen-random-encoder baseline, the test's small budget, ``n_seeds`` seeds."""
    import tempfile

    from pipeline.shape.corpus import CorpusConfig, build_corpus, split_holdout
    from pipeline.shape.encoder import preset

    cfg = preset("tiny")
    with tempfile.TemporaryDirectory() as d:
        records = build_corpus(CorpusConfig(n_random_objects=60, n_generated_hands=3,
                                            n_object_variants=1, n_surface=2048, n_queries=4096,
                                            seed=0), Path(d))
    train, held = split_holdout(records, fraction=0.15, seed=0)
    rows: dict[str, list[dict]] = {"pretrained": [], "random frozen encoder": []}
    for seed in range(n_seeds):
        base = PretrainConfig(steps=300, batch=8, queries=512, point_counts=(512, 1024),
                              token_counts=(64, 128), warmup=20, seed=seed)
        ev = {"n_points": 1024, "num_tokens": 128, "truncation": base.truncation, "seed": 0}
        for name, frozen in (("pretrained", False), ("random frozen encoder", True)):
            pc = PretrainConfig.from_dict({**base.to_dict(), "freeze_encoder": frozen})
            model, _ = pretrain(train, cfg, pc)
            rows[name].append(reconstruction_metrics(model, held, **ev))
        print(f"  seed {seed}: pretrained IoU {rows['pretrained'][-1]['iou_uniform']:.3f}, "
              f"frozen random {rows['random frozen encoder'][-1]['iou_uniform']:.3f}", flush=True)
    print(f"  {len(held)} held-out shapes, 300 steps, {n_seeds} seeds (mean ± std)")
    print("  | encoder | IoU uniform | IoU near-surface | SDF L1 (band) |")
    print("  |---|---|---|---|")
    for name, ms in rows.items():
        cells = []
        for k in ("iou_uniform", "iou_near", "sdf_l1"):
            v = np.array([m[k] for m in ms])
            cells.append(f"{v.mean():.3f} ± {v.std():.3f}" if k != "sdf_l1"
                         else f"{v.mean():.4f} ± {v.std():.4f}")
        print(f"  | {name} | " + " | ".join(cells) + " |")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", type=Path, default=ROOT / "artifacts/encoder/encoder.safetensors")
    ap.add_argument("--no-baseline", action="store_true")
    ap.add_argument("--small-seeds", type=int, default=0,
                    help="also run the test-sized comparison for this many seeds")
    a = ap.parse_args()
    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    report = json.loads(a.checkpoint.with_suffix(".json").read_text())
    model, digest = load_encoder(a.checkpoint)
    print(f"encoder {a.checkpoint.name} ({digest[:12]}), torch threads {torch.get_num_threads()}")
    print("1. throughput")
    throughput(model, params)
    print("2. reconstruction")
    reconstruction(a.checkpoint, report, params["encoder"]["holdout"], not a.no_baseline)
    print("3. link neighbours (../shared hands)")
    neighbours(model, params)
    if a.small_seeds:
        print("4. test-sized run vs the fair baseline")
        small_runs(a.small_seeds)


if __name__ == "__main__":
    main()
