"""Benchmark: morphology-prior samples/s (sample + FK + axis-angle + Zarr write) against raw
pytorch-kinematics FK on the same hand and batch size.

    python bench/prior.py [HAND_DIR] [--n 131072] [--batch 8192] [--repeats 3]

HAND_DIR defaults to ../shared/assets/hands/allegro. Prints figures; asserts nothing (targets:
prior ≥ 75 % of raw FK, ≥ 100k samples/s on 2 cores).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline.hands.kinematics import HandKinematics  # noqa: E402
from pipeline.hands.model import load_hand  # noqa: E402
from pipeline.hands.prior import PriorConfig, sample_joints  # noqa: E402
from pipeline.hands.record import compute_hand_record  # noqa: E402
from pipeline.hands.store import read_hand, write_hands  # noqa: E402
from pipeline.hands.prior_store import write_prior  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("hand", nargs="?", default=str(ROOT.parent / "shared/assets/hands/allegro"))
    ap.add_argument("--n", type=int, default=131072)
    ap.add_argument("--batch", type=int, default=8192)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    torch.manual_seed(0)
    hand = load_hand(a.hand)
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        write_hands([compute_hand_record(hand)], d / "hands.zarr", d / "hands.parquet",
                    project_root=d)
        stored = read_hand(d / "hands.zarr", hand.name)
        kin = HandKinematics(stored.kinematic_spec())
        cfg = PriorConfig()
        gen = torch.Generator().manual_seed(0)
        qs = [sample_joints(kin, a.batch, cfg, gen) for _ in range(a.n // a.batch)]

        def raw() -> float:
            t = time.perf_counter()
            with torch.no_grad():
                for q in qs:
                    kin.chain.forward_kinematics_tensor(q)
            return len(qs) * a.batch / (time.perf_counter() - t)

        def prior() -> float:
            secs = write_prior(stored, d / "prior.zarr", n=len(qs) * a.batch, chunk=a.batch,
                               cfg=cfg, seed=0, device=torch.device("cpu"), progress=False)
            return len(qs) * a.batch / secs

        raw(), prior()  # warm-up
        r_raw, r_prior = [], []
        for _ in range(a.repeats):  # interleaved, so machine noise hits both alike
            r_raw.append(raw())
            r_prior.append(prior())
    best_raw, best_prior = max(r_raw), max(r_prior)
    print(f"hand {hand.name}: {len(hand.token_links)} token links, {hand.n_joints} joints, "
          f"batch {a.batch}, {len(qs) * a.batch} samples, torch threads {torch.get_num_threads()}")
    print(f"raw pytorch-kinematics FK : {best_raw:12,.0f} samples/s (best of {a.repeats})")
    print(f"prior stage (+ write)     : {best_prior:12,.0f} samples/s (best of {a.repeats})")
    print(f"ratio prior / raw FK      : {best_prior / best_raw:12.1%}")


if __name__ == "__main__":
    main()
