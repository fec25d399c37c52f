"""The study's evaluation: the fine-tuned model's grasps of the base hand and every variant on
the checkpoint's held-out objects (full clouds, the main guidance scale), through the stability
test in evaluation mode — the ``evaluate`` stage's main condition (:mod:`pipeline.evaluation.run`),
nothing else (no sweep, partial views, ablation or synthesis baseline)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import torch

from pipeline.evaluation.run import Condition, EvalHand, Row, evaluate
from pipeline.hands.ik import IKConfig
from pipeline.hands.kinematics import HandKinematics
from pipeline.physics.pair_assets import PhysicsAssets
from pipeline.physics.stability import Protocol
from pipeline.somo.config import SampleConfig
from pipeline.somo.inputs import load_sampling_inputs
from pipeline.somo.schedule import DDPMSchedule
from pipeline.synthesis.optimize import SynthesisConfig


@dataclass(frozen=True)
class Assessment:
    """Per-hand and per-(hand, object) rows of the main condition, its tested grasps, the
    held-out objects and the wall seconds."""

    rows: list[Row]
    grasps: pa.Table
    objects: list[str]
    key: str
    seconds: float


def assess(checkpoint: Path, hands: list[str], *, hands_store: Path, objects_store: Path,
           embed_dir: Path, hands_dir: Path, project_root: Path, cache_dir: Path,
           hull_vertices: int, n: int, sample: SampleConfig, ik: IKConfig, protocol: Protocol,
           simulator: str, seed: int, workers: int, work_dir: Path) -> Assessment:
    """``n`` grasps per hand × held-out object of ``checkpoint`` for ``hands``, tested."""
    inp = load_sampling_inputs(checkpoint, hands_store=hands_store, objects_store=objects_store,
                               embed_dir=embed_dir, hands=hands)
    evals = [EvalHand(h, inp.stored[h], t,
                      HandKinematics(inp.stored[h].kinematic_spec(), dtype=torch.float64),
                      inp.annotation_free(h)) for h, t in zip(inp.hands, inp.tokens)]
    cond = Condition("full", "main", sample.guidance)
    assets = PhysicsAssets(hands_store, objects_store, hands_dir, project_root, cache_dir,
                           hull_vertices)
    rows, grasps, seconds = evaluate({"main": inp.model}, {"main": DDPMSchedule(inp.info.diffusion)},
                                     evals, inp.sets, [cond], n=n, sample=sample, ik=ik,
                                     seed=seed, assets=assets, protocol=protocol,
                                     workers=workers, work_dir=work_dir,
                                     synthesis=SynthesisConfig(), simulator=simulator)
    return Assessment(rows, grasps[cond.key], list(inp.objects), cond.key, seconds[cond.key])
