"""Running an evaluation: grasps of every hand × evaluation object under each condition, through
the stability test (evaluation mode), into the figures of :mod:`pipeline.evaluation.metrics`.

Conditions (SOMO Tables 2–5): the model on full object clouds at each guidance scale of the
sweep, on one-side partial clouds at the main scale, the no-prior ablation model (for the
annotation-free hands), and the project's own grasp synthesis (the DFC-family optimiser,
``augment``) as the non-learned baseline. Every condition draws from its own seeded generator,
so a rerun with the same checkpoints and seed gives the same grasps and the same verdicts.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import torch

from pipeline.core.errors import InputError
from pipeline.core.seeding import digest_seed
from pipeline.evaluation.metrics import GroupMetrics, group_metrics
from pipeline.grasps.table import grasp_table
from pipeline.hands.ik import IKConfig
from pipeline.hands.kinematics import HandKinematics
from pipeline.hands.store import StoredHand
from pipeline.physics.filter import filter_table, finish
from pipeline.physics.pair_assets import PhysicsAssets
from pipeline.physics.stability import Protocol
from pipeline.somo.config import SampleConfig
from pipeline.somo.dataset import HandTokens, ObjectTokenSets
from pipeline.somo.denoiser import SomoDenoiser
from pipeline.somo.sampler import object_conditions, sample_grasps, samples_table
from pipeline.somo.schedule import DDPMSchedule
from pipeline.synthesis.optimize import SynthesisConfig
from pipeline.synthesis.pairs import PairTask, pair_seed, run_pairs
from pipeline.synthesis.refinement import refine_table

SYNTHESIS, MODEL, REFINE = "synthesis", "model", "refine"


@dataclass(frozen=True)
class Condition:
    """One evaluation condition. ``name``: its label in the tables (``full``, ``partial``,
    ``guidance``, ``no-prior``, ``synthesis``); ``model``: which checkpoint (``main`` |
    ``noprior``; empty for synthesis); ``guidance``: s; ``partial_view``: −1 = full clouds;
    ``hands``: only these hands (None: every evaluated hand)."""

    name: str
    model: str
    guidance: float
    partial_view: int = -1
    hands: tuple[str, ...] | None = None
    steps: int = 0

    @property
    def key(self) -> str:
        """A unique, file-name-safe id: ``full-s1.25`` (the main model on full clouds at
        s = 1.25), ``partial0-s1.25``, ``noprior-s1.25``, ``refine25-s1.25`` (the main
        condition's grasps refined by 25 steps), ``synthesis`` (augment's configuration),
        ``synthesis-50`` (at 50 optimiser steps)."""
        if self.model == "":
            return self.name if not self.steps else f"{self.name}-{self.steps}"
        view = "full" if self.partial_view < 0 else f"partial{self.partial_view}"
        if self.model != "main":
            view = self.model
        if self.name == REFINE:
            view = f"refine{self.steps}"
        return f"{view}-s{self.guidance:g}"


def conditions(*, main_guidance: float, sweep: list[float], partial_view: int | None,
               noprior_hands: list[str] | None, synthesis: bool,
               refine_steps: list[int] = (), synthesis_steps: list[int] = ()
               ) -> list[Condition]:
    """The conditions of one evaluation, main first: the guidance sweep, the partial view, the
    no-prior ablation, the main condition's grasps refined by each of ``refine_steps``, the
    synthesis baseline (augment's configuration) and at each of ``synthesis_steps``."""
    out = [Condition("full", "main", main_guidance)]
    out += [Condition("guidance", "main", s) for s in sweep if s != main_guidance]
    if partial_view is not None and partial_view >= 0:
        out.append(Condition("partial", "main", main_guidance, partial_view))
    if noprior_hands:
        out.append(Condition("no-prior", "noprior", main_guidance, -1, tuple(noprior_hands)))
    out += [Condition(REFINE, "main", main_guidance, steps=k) for k in refine_steps if k > 0]
    if synthesis:
        out.append(Condition(SYNTHESIS, "", 0.0))
        out += [Condition(SYNTHESIS, "", 0.0, steps=k) for k in synthesis_steps if k > 0]
    return out


@dataclass
class EvalHand:
    """One evaluated hand: its store entry, tokens, kinematics, and whether it is
    annotation-free for the main model."""

    name: str
    stored: StoredHand
    tokens: HandTokens
    kin: HandKinematics
    annotation_free: bool


@dataclass(frozen=True)
class GrasperTime:
    """Eff., one definition for every generator: ``wall`` (n,) seconds of wall clock per grasp
    — the generator's whole run on the evaluation's cores, split among its grasps so that the
    grasps of a run sum to its wall time — and ``cpu`` (n,) CPU-seconds per grasp (every
    thread and worker process of the run), split the same way. Simulation is not included."""

    wall: np.ndarray
    cpu: np.ndarray


def model_grasps(model: SomoDenoiser, schedule: DDPMSchedule, hands: list[EvalHand],
                 sets: list[ObjectTokenSets], cond: Condition, n: int, cfg: SampleConfig,
                 ik: IKConfig, seed: int) -> tuple[pa.Table, GrasperTime]:
    """``n`` sampled grasps per hand × object under ``cond`` (a grasps table with the sampling
    columns) and their :class:`GrasperTime`: the sampler's wall time per grasp
    (``sample_seconds + ik_seconds``: the run's wall time split by thread time) and the
    process's CPU time over the run, split in the same proportions."""
    cfg = replace(cfg, guidance=cond.guidance)
    objs = object_conditions(sets, cond.partial_view)
    pairs = [(i, j) for i in range(len(hands)) for j in range(len(objs))]
    gen = torch.Generator().manual_seed(digest_seed(seed, cond.key) & (2 ** 63 - 1))
    c0 = time.process_time()
    res = sample_grasps(model, schedule, [h.tokens for h in hands], [h.kin for h in hands],
                        objs, pairs, n, cfg, ik, gen)
    cpu = time.process_time() - c0
    table = samples_table(res, cfg, cond.partial_view, source=f"evaluate:{cond.key}")
    wall = (table.column("sample_seconds").to_numpy().astype(np.float64)
            + table.column("ik_seconds").to_numpy().astype(np.float64))
    return table, GrasperTime(wall, wall * (cpu / max(wall.sum(), 1e-12)))


def synthesis_grasps(hands: list[EvalHand], objects: list[str], n: int, *, hands_store: Path,
                     objects_store: Path, config: SynthesisConfig, seed: int, workers: int
                     ) -> tuple[pa.Table, GrasperTime]:
    """The optimisation baseline: ``n`` synthesised grasps per hand × object and their
    :class:`GrasperTime`: the wall time of all the pairs (run ``workers`` at a time) split
    among the pairs by their own worker time and within a pair equally; each pair's CPU time
    shared by its grasps."""
    tasks = [PairTask(str(hands_store), str(objects_store), h.name, o, n, config,
                      pair_seed(seed, h.name, o), "cpu") for h in hands for o in objects]
    t0 = time.perf_counter()
    results = run_pairs(tasks, min(workers, len(tasks)))
    wall = time.perf_counter() - t0
    busy = sum(r.seconds for r in results)
    tables, walls, cpus = [], [], []
    for r in results:
        k = max(1, len(r.result.q))
        tables.append(grasp_table(r.hand, r.object_id, r.result.root_pose, r.result.q,
                                  source="evaluate:synthesis", source_format="synth",
                                  version="evaluate", split="validate"))
        walls.append(np.full(len(r.result.q), wall * r.seconds / max(busy, 1e-12) / k))
        cpus.append(np.full(len(r.result.q), r.cpu_seconds / k))
    return pa.concat_tables(tables), GrasperTime(np.concatenate(walls), np.concatenate(cpus))


def simulate_grasps(table: pa.Table, assets: PhysicsAssets, protocol: Protocol, *, out_path: Path,
                workers: int, chunk: int = 32, simulator: str = "pybullet") -> pa.Table:
    """The stability test of every row in evaluation mode (no drift rule) in the engine
    ``simulator``: ``table`` + the filter columns. Resumable through the parts beside
    ``out_path``."""
    run = filter_table(table, assets, protocol, out_path=out_path,
                       selection={"evaluate": out_path.name}, chunk=chunk, workers=workers,
                       dataset_mode=False, simulator=simulator)
    finish(out_path)
    return run.result


@dataclass(frozen=True)
class Row:
    """One line of the evaluation tables: a (hand, object | ``all``, condition) and its
    figures."""

    hand: str
    object_id: str
    condition: str
    key: str
    guidance: float
    partial_view: int
    annotation_free: bool
    metrics: GroupMetrics


def rows_of(filtered: pa.Table, hands: list[EvalHand], cond: Condition,
            times: GrasperTime | None = None) -> list[Row]:
    """Per (hand, object) and per hand (``object_id`` = ``all``) figures of one condition;
    ``times``: each row's :class:`GrasperTime` (filter output rows are in input order)."""
    out = []
    hand_col = np.asarray(filtered.column("hand").to_pylist())
    obj_col = np.asarray(filtered.column("object").to_pylist())
    for h in hands:
        dof = [h.stored.attrs["joint_names"].index(n) for n in h.kin.spec.dof_names]
        types = list(h.stored.attrs["joint_types"])
        m = hand_col == h.name
        if not m.any():
            continue
        for o in [*sorted(set(obj_col[m].tolist())), "all"]:
            sel = m if o == "all" else m & (obj_col == o)
            idx = np.flatnonzero(sel)
            sub = filtered.take(pa.array(idx))
            out.append(Row(h.name, o, cond.name, cond.key, cond.guidance, cond.partial_view,
                           h.annotation_free,
                           group_metrics(sub, types, dof,
                                         None if times is None else times.wall[idx],
                                         None if times is None else times.cpu[idx])))
    return out


def rows_table(rows: list[Row]) -> pa.Table:
    """The rows as one table: identity columns + every :class:`GroupMetrics` field."""
    cols: dict[str, list] = {"hand": [], "object": [], "condition": [], "key": [],
                             "guidance": [], "partial_view": [], "annotation_free": []}
    fields = list(rows[0].metrics.to_dict()) if rows else []
    for f in fields:
        cols[f] = []
    for r in rows:
        cols["hand"].append(r.hand)
        cols["object"].append(r.object_id)
        cols["condition"].append(r.condition)
        cols["key"].append(r.key)
        cols["guidance"].append(r.guidance)
        cols["partial_view"].append(r.partial_view)
        cols["annotation_free"].append(r.annotation_free)
        for f, v in r.metrics.to_dict().items():
            cols[f].append(v)
    return pa.table(cols)


def evaluate(models: dict[str, SomoDenoiser], schedules: dict[str, DDPMSchedule],
             hands: list[EvalHand], sets: list[ObjectTokenSets], conds: list[Condition], *,
             n: int, sample: SampleConfig, ik: IKConfig, seed: int, assets: PhysicsAssets,
             protocol: Protocol, workers: int, work_dir: Path, synthesis: SynthesisConfig,
             on_condition: Callable[[Condition, float], None] | None = None,
             simulator: str = "pybullet"
             ) -> tuple[list[Row], dict[str, pa.Table], dict[str, float]]:
    """Every condition: grasps → stability test (in the engine ``simulator``) → rows. Returns
    (rows, filtered grasps per condition key, wall seconds per condition key)."""
    rows: list[Row] = []
    grasps: dict[str, pa.Table] = {}
    seconds: dict[str, float] = {}
    objects = [s.object_id for s in sets]
    proposals: tuple[pa.Table, GrasperTime] | None = None     # the main condition's, unfiltered
    for cond in conds:
        t0 = time.perf_counter()
        chosen = [h for h in hands if cond.hands is None or h.name in cond.hands]
        if not chosen:
            continue
        if cond.model == "":
            cfg = synthesis if not cond.steps else replace(synthesis, n_steps=cond.steps)
            table, times = synthesis_grasps(chosen, objects, n,
                                            hands_store=assets.hands_store,
                                            objects_store=assets.objects_store,
                                            config=cfg, seed=seed, workers=workers)
        elif cond.name == REFINE:
            if proposals is None:
                raise InputError("a refine condition needs the main condition first",
                                 fix="list the main condition before the refine conditions")
            base, base_t = proposals
            table, wall, cpu = refine_table(base, cond.steps, hands_store=assets.hands_store,
                                            objects_store=assets.objects_store,
                                            config=synthesis, seed=seed, workers=workers)
            times = GrasperTime(base_t.wall + wall, base_t.cpu + cpu)
        else:
            table, times = model_grasps(models[cond.model], schedules[cond.model], chosen, sets,
                                        cond, n, sample, ik, seed)
            if cond is conds[0]:
                proposals = (table, times)
        filtered = simulate_grasps(table, assets, protocol,
                                   out_path=work_dir / f"{cond.key}.parquet", workers=workers,
                                   simulator=simulator)
        grasps[cond.key] = filtered
        if cond.model == "":                  # synthesis has no IK: every grasp is its own q
            filtered = filtered.append_column("ik_converged",
                                              pa.array(np.ones(filtered.num_rows, bool)))
        elif cond.name == REFINE:              # the refinement moved the IK'd grasp: it is
            i = filtered.column_names.index("ik_converged")   # judged by the test alone
            filtered = filtered.set_column(i, filtered.schema.field(i),
                                           pa.array(np.ones(filtered.num_rows, bool)))
        rows += rows_of(filtered, chosen, cond, times)
        seconds[cond.key] = time.perf_counter() - t0
        if on_condition is not None:
            on_condition(cond, seconds[cond.key])
    return rows, grasps, seconds


def success_time_points(rows: list[Row], conds: list[Condition], synthesis_steps: int
                        ) -> list[dict]:
    """The success–time curve of every generator on the same held-out pairs: per condition of
    the model on full clouds at the main guidance (refined by k steps or not) and of the
    synthesis baseline (at k optimiser steps), the mean over hands of Suc. % and of Eff.
    (wall-clock seconds per grasp) and of CPU-s per grasp. ``synthesis_steps``: the steps of
    the ``synthesis`` condition (augment's configuration)."""
    main = conds[0]
    out = []
    for c in conds:
        if c.model == "":
            generator, steps = SYNTHESIS, c.steps or synthesis_steps
        elif c is main:
            generator, steps = MODEL, 0
        elif c.name == REFINE:
            generator, steps = "model+refine", c.steps
        else:
            continue
        per = [r.metrics for r in rows if r.key == c.key and r.object_id == "all"]
        if not per:
            continue
        out.append({"generator": generator, "steps": int(steps), "key": c.key,
                    "success_rate": float(np.mean([m.success_rate for m in per])),
                    "seconds_per_grasp": float(np.mean([m.seconds_per_grasp for m in per])),
                    "cpu_seconds_per_grasp": float(np.mean([m.cpu_seconds_per_grasp
                                                            for m in per])),
                    "hands": len(per)})
    return out
