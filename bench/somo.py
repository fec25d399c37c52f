"""What SOMO learns on this machine: the two learning checks of the model, with their figures.

    python bench/somo.py prior   [--hand H] [--steps N] [--n 200] [--lr-gamma G]
    python bench/somo.py overfit [--hand H] [--object ID] [--steps N] [--n 32]
                                 [--grasps F | --synthesize N]
    python bench/somo.py speed   [--set FIELD=VALUE,… …] [--repeats 3] [--threads T]
    python bench/somo.py scaling [--gt FILE …] [--fractions 0.0625,0.25,1]
                                 [--steps-list 3000,10000,30000] [--n 8] [--out DIR]

Every command takes ``--preset NAME`` (default ``cpu``) and ``--set FIELD=VALUE,…`` (DenoiserConfig
fields replacing the preset's; ``speed`` takes several, one configuration each).

Run in a project whose stores are built (the default pipeline's ``dvc repro`` up to ``embed``).

- ``prior``: train on one hand's morphology-prior samples only (no object, no GT), then sample
  unconditionally (η = 1, the default sampler, and η = 0): after IK, the mean link residual (mm)
  and the PF rate (IK not converged) — the model learned the hand's morphology, not noise, when
  the residual is a few mm. The untrained model's figures are printed beside them.
- ``overfit``: one hand × one object × its stable grasps of a filter output (up to 16), trained
  until it fits them; samples after IK: distance of each sampled grasp's links to the nearest
  training grasp's (mm), and the stability test's success rate on the samples. The default data
  has at most 4 stable grasps per pair: ``--synthesize N`` makes N grasps of the pair with the
  augment library (seed 7) and filters them (dataset mode, default protocol) first, kept in
  ``.cache/bench/overfit/``.

- ``speed``: the sample stage's guided DDIM (S = ``--ddim-steps``, CFG on; its batching and
  threads, ``--threads`` = ``sample.config.threads``) of an untrained denoiser of each
  configuration on the default data's shapes (4 hands of 21 / 17 / 13 / 5 token links × 5
  objects × 16 grasps), ms per grasp; configurations interleaved, ``--repeats`` rounds, min and
  median (a shared VM's speed drifts, so compare within one run). IK is not included
  (``bench/ik.py``; the stage's ``ik_seconds``).

- ``scaling``: the learning curve — the project's stable grasps (``--gt``: the filter outputs)
  subsampled to each fraction of every (hand, object) pair's (at least one), a model trained for
  each of ``--steps-list`` (``somo-data train --grasps --steps``, the project's other
  parameters), each evaluated on the held-out objects (``somo-data evaluate --main-only
  --n``): mean success % over hands, per-hand success, IK link error; ``scaling.json`` and
  ``scaling.png`` in ``--out``. Run it after ``dvc repro`` (the stores, embeddings and
  datasets it reads). The training recipe is the project's ``train.*`` parameters. Cells
  already in ``--out``'s ``scaling.json`` are kept, not retrained (the table is written after
  each cell), so a killed run resumes and a grid can be extended; the report stage shows
  ``artifacts/scaling/scaling.json`` as its learning-curve plot.

Prints figures; asserts nothing. Timings depend on the machine (2 cores here).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline.core.errors import InputError  # noqa: E402
from pipeline.geometry.rotations import vec_to_pose  # noqa: E402
from pipeline.grasps.splits import ObjectSplit  # noqa: E402
from pipeline.hands.ik import IKConfig, solve_ik  # noqa: E402
from pipeline.hands.kinematics import HandKinematics  # noqa: E402
from pipeline.hands.store import read_hand  # noqa: E402
from pipeline.somo.config import DiffusionConfig, SampleConfig, TrainConfig, preset  # noqa: E402
from pipeline.somo.dataset import (  # noqa: E402
    build_training_set,
    condition_tokens,
    denormalise_poses,
)
from pipeline.somo.guidance import sample_ddim  # noqa: E402
from pipeline.somo.sampler import ObjectCondition, sample_grasps  # noqa: E402
from pipeline.somo.schedule import DDPMSchedule  # noqa: E402
from pipeline.somo.train import train  # noqa: E402

A = ROOT / "artifacts"


def _config(a, spec: str | None = None):
    """The denoiser configuration of ``--preset`` with ``spec`` ("FIELD=VALUE,…"; default: the
    first ``--set``) applied."""
    from dataclasses import fields

    from pipeline.somo.config import DenoiserConfig

    kinds = {f.name: f.type for f in fields(DenoiserConfig)}
    over = {}
    if spec is None:
        spec = a.set[0] if a.set else ""
    for item in filter(None, spec.split(",")):
        k, _, v = item.partition("=")
        try:
            if k not in kinds or not v:
                raise ValueError(f"FIELD one of {', '.join(kinds)}")
            kind = kinds.get(k)
            over[k] = (float(v) if kind in ("float", float) else v if kind in ("str", str)
                       else int(v))
        except ValueError as e:
            print(f"error: --set {item!r}: expected FIELD=VALUE ({e})", file=sys.stderr)
            raise SystemExit(2) from None
    try:
        return preset(a.preset, **over)
    except InputError as e:
        print(f"error: --preset {a.preset} --set {spec!r}: {e}", file=sys.stderr)
        raise SystemExit(2) from None


def _train(data, config, steps: int, batch: int, lr: float, gamma: float = 0.8, seed: int = 0):
    cfg = TrainConfig(steps=steps, batch_size=batch, lr=lr, lr_step_size=max(1, steps // 3),
                      lr_gamma=gamma, checkpoint_every=steps, seed=seed, prior_fraction=0.5)
    with tempfile.TemporaryDirectory() as d:
        t = time.perf_counter()
        res = train(data, config, DiffusionConfig(), cfg, checkpoint=Path(d) / "s",
                    run_key="bench", device=torch.device("cpu"))
        print(f"  trained {steps} steps of batch {batch} in {time.perf_counter() - t:.0f} s; "
              f"last-100 loss {np.nanmean(res.history[-100:, 1]):.3f}")
    return res.model


def _ik_figures(kin: HandKinematics, link_vec: torch.Tensor) -> tuple[float, float, float, float]:
    """link_vec (n, L, 6) metric → (mean link residual mm, mean rotation residual deg, PF %,
    ms per grasp)."""
    t = time.perf_counter()
    r = solve_ik(kin, vec_to_pose(link_vec.double()), config=IKConfig())
    ms = (time.perf_counter() - t) / len(link_vec) * 1e3
    return (float(r.position_error.mean() * 1e3), float(np.degrees(r.rotation_error.mean())),
            float(100 * (~r.converged).float().mean()), ms)


def prior(a) -> None:
    split = ObjectSplit((), ())
    data = build_training_set(grasps=None, hands_store=A / "hands.zarr", embed_dir=A / "embed",
                              prior_dir=A / "prior", split=split, annotation_free=[a.hand],
                              prior_hands=[a.hand])
    sh = read_hand(A / "hands.zarr", a.hand)
    kin = HandKinematics(sh.kinematic_spec(), dtype=torch.float64)
    L = len(data.hands[0].link_names)
    lat = torch.from_numpy(data.hands[0].latent)[None].expand(a.n, L, -1).contiguous()
    mask = torch.ones(a.n, L, dtype=torch.bool)
    sched = DDPMSchedule()
    print(f"prior path only: {a.hand} ({L} links), s_ref {data.s_ref:.3f} m")
    for name, model in (("untrained", None), ("trained", "train")):
        if model is None:
            torch.manual_seed(0)
            from pipeline.somo.denoiser import SomoDenoiser
            m = SomoDenoiser(_config(a)).eval()
        else:
            m = _train(data, _config(a), a.steps, a.batch, a.lr, a.lr_gamma).eval()
        for eta in (1.0, 0.0):                 # the ancestral sampler (the default), DDIM
            x0 = sample_ddim(m, sched, lat, mask, None, steps=a.ddim_steps, eta=eta,
                             generator=torch.Generator().manual_seed(1))
            vec = denormalise_poses(x0.double(), torch.zeros(a.n, 3, dtype=torch.float64),
                                    torch.full((a.n,), data.s_ref, dtype=torch.float64))
            res, rot, pf, ms = _ik_figures(kin, vec)
            print(f"  {name:10s} eta {eta:.0f}: unconditional samples after IK: mean link "
                  f"residual {res:.2f} mm, {rot:.1f} deg, PF {pf:.1f} %, IK {ms:.2f} ms/grasp",
                  flush=True)


def synthesised_pair(hand: str, object_id: str, n: int) -> Path:
    """n grasps of (hand, object) synthesised by the augment library and filtered (dataset
    mode, default protocol, pybullet): the filter output, made once and kept."""
    from pipeline.grasps.store import write_grasps
    from pipeline.grasps.table import grasp_table, hand_meta
    from pipeline.hands.store import read_hand
    from pipeline.objects.store import read_object
    from pipeline.physics.filter import filter_table, finish
    from pipeline.physics.pair_assets import PhysicsAssets
    from pipeline.physics.stability import Protocol
    from pipeline.synthesis.optimize import SynthesisConfig, synthesize

    folder = ROOT / ".cache" / "bench" / "overfit"
    out = folder / f"{hand}_{object_id}_{n}.parquet"
    if out.is_file():
        return out
    folder.mkdir(parents=True, exist_ok=True)
    sh = read_hand(A / "hands.zarr", hand)
    r = synthesize(HandKinematics(sh.kinematic_spec()), sh, read_object(A / "objects.zarr",
                                                                         object_id),
                   n, SynthesisConfig(), seed=7)
    table = grasp_table(hand, object_id, r.root_pose, r.q, source="bench", source_format="synth",
                        version="bench")
    assets = PhysicsAssets(A / "hands.zarr", A / "objects.zarr", ROOT / "data" / "hands", ROOT,
                           ROOT / ".cache" / "physics")
    run = filter_table(table, assets, Protocol(), out_path=out, selection={"bench": out.name},
                       chunk=32, workers=2, dataset_mode=True)
    write_grasps(run.result, out, {hand: hand_meta(sh)})
    finish(out)
    return out


def overfit(a) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    grasps = synthesised_pair(a.hand, a.object, a.synthesize) if a.synthesize else a.grasps
    t = pq.read_table(grasps)
    m = np.array(t.column("stable").to_pylist()) & \
        (np.array(t.column("hand").to_pylist()) == a.hand) & \
        (np.array(t.column("object").to_pylist()) == a.object)
    if m.sum() == 0:
        raise SystemExit(f"no stable grasp of {a.hand} on {a.object} in the filter output")
    with tempfile.TemporaryDirectory() as d:
        sub = Path(d) / "g.parquet"
        keep = np.flatnonzero(m)[:16]
        pq.write_table(t.take(pa.array(keep)), sub)
        data = build_training_set(grasps=sub, hands_store=A / "hands.zarr",
                                  embed_dir=A / "embed", prior_dir=A / "prior",
                                  split=ObjectSplit((a.object,), ()), annotation_free=[],
                                  prior_hands=[a.hand])
    print(f"overfit: {a.hand} × {a.object}, {len(data.gt_hand)} stable grasps")
    model = _train(data, _config(a), a.steps, a.batch, a.lr, a.lr_gamma).eval()
    o = data.objects[0]
    cond = ObjectCondition(a.object, condition_tokens(o.tokens[0], o.scale[0]), o.center[0],
                           float(o.scale[0]))
    sh = read_hand(A / "hands.zarr", a.hand)
    kin = HandKinematics(sh.kinematic_spec(), dtype=torch.float64)
    res = sample_grasps(model, DDPMSchedule(), data.hands, [kin], [cond], [(0, 0)], a.n,
                        SampleConfig(steps=a.ddim_steps), IKConfig(),
                        torch.Generator().manual_seed(1))[0]
    fk = kin.link_poses(torch.from_numpy(res.q), torch.from_numpy(res.root_pose))[..., :3, 3]
    L = fk.shape[1]
    train_t = torch.from_numpy(data.gt_t[:, :L]).double()                    # (N, L, 3)
    dist = (fk[:, None] - train_t[None]).norm(dim=-1).mean(-1)               # (n, N)
    near = dist.min(1).values * 1e3
    print(f"  {a.n} samples after IK: link distance to the nearest training grasp "
          f"median {near.median():.1f} mm, mean {near.mean():.1f} mm; IK converged "
          f"{100 * res.converged.mean():.0f} %, IK residual {res.position_error.mean() * 1e3:.2f}"
          f" mm", flush=True)
    # the stability test of the samples, as `evaluate` runs it (evaluation mode, pybullet)
    from pipeline.evaluation.run import simulate_grasps
    from pipeline.physics.pair_assets import PhysicsAssets
    from pipeline.physics.stability import Protocol
    from pipeline.somo.sampler import samples_table

    table = samples_table([res], SampleConfig(steps=a.ddim_steps), -1, source="bench")
    assets = PhysicsAssets(A / "hands.zarr", A / "objects.zarr", ROOT / "data" / "hands", ROOT,
                           ROOT / ".cache" / "physics")
    with tempfile.TemporaryDirectory() as d:
        out = simulate_grasps(table, assets, Protocol(), out_path=Path(d) / "f.parquet",
                              workers=2)
    stable = np.array(out.column("stable").to_pylist())
    ok = stable & res.converged
    print(f"  stability test (evaluation mode): {int(stable.sum())} / {a.n} stable, success "
          f"(stable and IK converged) {100 * ok.mean():.0f} %; the training grasps: all stable")


SPEED_LINKS = (21, 17, 13, 5)       # the default hands' token links
SPEED_OBJECTS = 5                   # the default evaluation objects
SPEED_N = 16                        # grasps per (hand, object): sample.n


def speed(a) -> None:
    """The sample stage's sampling (pipeline.somo.sampler.sample_link_poses: its batching, its
    threads) on the default data's shapes — 4 hands of SPEED_LINKS token links × 5 objects ×
    16 grasps, 64 object tokens — with untrained weights (the time does not depend on them)."""
    from pipeline.somo.dataset import HandTokens
    from pipeline.somo.denoiser import SomoDenoiser, count_parameters
    from pipeline.somo.sampler import sample_link_poses

    specs = [""] + [s for s in a.set if s]
    sched = DDPMSchedule()
    models = {}
    for spec in specs:
        torch.manual_seed(0)
        m = SomoDenoiser(_config(a, spec)).eval()
        with torch.no_grad():       # untrained AdaLN-Zero gates are 0: give every branch work
            for p in m.parameters():
                p.normal_(0.0, 0.05)
        models[spec] = m
    g = np.random.default_rng(0)
    cfg = models[""].cfg                    # link_latent / object_latent: the preset's
    hands = [HandTokens(f"hand{L}", tuple(f"link{i}" for i in range(L)),
                        g.standard_normal((L, cfg.link_latent)).astype(np.float32))
             for L in SPEED_LINKS]
    objects = [ObjectCondition(f"object{i}", g.standard_normal((64, cfg.object_latent))
                               .astype(np.float32), np.zeros(3), 0.05)
               for i in range(SPEED_OBJECTS)]
    pairs = [(h, o) for h in range(len(hands)) for o in range(len(objects))]
    sample = SampleConfig(steps=a.ddim_steps, threads=a.threads)
    times = {spec: [] for spec in specs}
    for _ in range(a.repeats):
        for spec, m in models.items():
            t = time.perf_counter()
            sample_link_poses(m, sched, hands, objects, pairs, SPEED_N, sample,
                              torch.Generator().manual_seed(1))
            times[spec].append((time.perf_counter() - t) / (len(pairs) * SPEED_N) * 1e3)
    print(f"guided DDIM as the sample stage runs it: S = {a.ddim_steps}, {len(hands)} hands of "
          f"{SPEED_LINKS} links × {SPEED_OBJECTS} objects × {SPEED_N} grasps, "
          f"{torch.get_num_threads()} torch threads, sample threads "
          f"{a.threads or torch.get_num_threads()}; preset {a.preset}")
    for spec in specs:
        ms = np.array(times[spec])
        print(f"  {spec or '(preset)':40s} {count_parameters(models[spec]):>9,d} parameters  "
              f"{ms.min():6.1f} ms/grasp min, {np.median(ms):6.1f} median", flush=True)


def _gt_subset(files: list[Path], fraction: float, dst: Path, seed: int = 0) -> int:
    """The stable rows of ``files`` (each grasp once), ``fraction`` of each (hand, object)
    pair's (at least one) kept at random (seeded), written as one filter output; its stable
    count."""
    import pyarrow as pa

    from pipeline.grasps.store import read_grasp_union, write_grasps
    t, meta = read_grasp_union(files)
    t = t.filter(t.column("stable"))
    hand = np.asarray(t.column("hand").to_pylist())
    obj = np.asarray(t.column("object").to_pylist())
    rng = np.random.default_rng(seed)
    keep = []
    for h, o in sorted(set(zip(hand.tolist(), obj.tolist()))):
        idx = np.flatnonzero((hand == h) & (obj == o))
        keep += sorted(rng.permutation(idx)[:max(1, int(round(fraction * len(idx))))].tolist())
    sub = t.take(pa.array(sorted(keep)))
    write_grasps(sub, dst, meta["hands"])
    return sub.num_rows


def scaling(a) -> None:
    """The learning curve: success and IK error against GT grasps and training steps."""
    import json
    import subprocess

    root = Path.cwd()
    out = root / a.out
    out.mkdir(parents=True, exist_ok=True)
    files = [root / f for f in a.gt]
    table = out / "scaling.json"
    # rows of an earlier run in --out are kept (a cell already measured is not retrained), so
    # the grid can be extended — e.g. --fractions 1 --steps-list 30000 after the 3k/10k grid
    rows = json.loads(table.read_text()) if table.is_file() else []
    done = {(r["fraction"], r["steps"]) for r in rows}

    def cli(*args: str) -> str:
        r = subprocess.run([sys.executable, "-c", "from stages.cli import app; app()", *args],
                           cwd=root, capture_output=True, text=True)
        if r.returncode:
            sys.exit(f"somo-data {' '.join(args)}: {r.stderr[-1500:]}")
        return r.stdout

    for f in [float(x) for x in a.fractions.split(",")]:
        sub = out / f"gt_{f:g}.parquet"
        n_gt = _gt_subset(files, f, sub)
        print(f"fraction {f:g}: {n_gt} stable grasps (each pair's share, at least one)",
              flush=True)
        for steps in [int(x) for x in a.steps_list.split(",")]:
            if (f, steps) in done:
                print(f"kept from {table.name}: fraction {f:g}, {steps} steps", flush=True)
                continue
            run = out / f"gt{f:g}_steps{steps}"
            t0 = time.perf_counter()
            cli("train", "--steps", str(steps), "--grasps", str(sub), "--out-dir", str(run))
            t_train = time.perf_counter() - t0
            cli("evaluate", "--checkpoint", str(run / "model.safetensors"), "--main-only",
                "--n", str(a.n), "--out-dir", str(run / "evaluate"))
            m = json.loads((run / "evaluate" / "metrics.json").read_text())["main"]
            rows.append({"fraction": f, "gt_grasps": n_gt, "steps": steps,
                         "success_rate": float(np.mean([v["success_rate"] for v in m.values()])),
                         "ik_error_mm": float(np.mean([v["ik_error_mm"] for v in m.values()])),
                         "per_hand": {h: v["success_rate"] for h, v in m.items()},
                         "annotation_free": [h for h, v in m.items() if v["annotation_free"]],
                         "n_per_hand": next(iter(m.values()))["n"],
                         "train_seconds": round(t_train, 1)})
            print(json.dumps(rows[-1]), flush=True)
            rows.sort(key=lambda r: (r["fraction"], r["steps"]))
            table.write_text(json.dumps(rows, indent=2) + "\n")   # after each cell: resumable
    print(f"\n{'GT':>6} {'steps':>6} {'Suc. %':>7} {'IK mm':>7} {'train s':>8}  per hand")
    for r in rows:
        print(f"{r['gt_grasps']:>6} {r['steps']:>6} {r['success_rate']:>7.1f} "
              f"{r['ik_error_mm']:>7.1f} {r['train_seconds']:>8.0f}  "
              + ", ".join(f"{h} {v:.1f}" for h, v in r["per_hand"].items()))
    from pipeline.report.figures import scaling_curve
    (out / "scaling.png").write_bytes(scaling_curve(rows))   # the report's plot
    print(f"→ {out / 'scaling.json'}, {out / 'scaling.png'}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("what", choices=["prior", "overfit", "speed", "scaling"])
    ap.add_argument("--preset", default="cpu", help="denoiser preset (pipeline/somo/config.py)")
    ap.add_argument("--set", nargs="*", default=[],
                    help="FIELD=VALUE,… DenoiserConfig overrides (speed: one configuration each)")
    ap.add_argument("--repeats", type=int, default=3, help="speed: rounds")
    ap.add_argument("--threads", type=int, default=0,
                    help="speed: sample.config.threads (0 = torch's thread count, the stage's "
                         "default; 1 = one batch after another on torch's threads)")
    ap.add_argument("--hand", default="gen_three_finger")
    ap.add_argument("--object", default="somo+box_4cm")
    ap.add_argument("--grasps", type=Path, default=A / "filter" / "grasps.parquet",
                    help="overfit: a filter output holding the pair's stable grasps")
    ap.add_argument("--synthesize", type=int, default=0,
                    help="overfit: synthesise and filter this many grasps of the pair first")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--lr-gamma", type=float, default=0.8,
                    help="StepLR factor, applied at 1/3 and 2/3 of the steps")
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--ddim-steps", type=int, default=100)
    ap.add_argument("--gt", nargs="*", default=["artifacts/filter/grasps.parquet",
                                                 "artifacts/filter_grow/grasps.parquet"],
                    help="scaling: the filter outputs whose stable rows are subsampled")
    ap.add_argument("--fractions", default="0.0625,0.25,1",
                    help="scaling: shares of each pair's stable grasps (×1/16, ×1/4, ×1)")
    ap.add_argument("--steps-list", default="3000,10000,30000", help="scaling: training steps")
    ap.add_argument("--out", default="artifacts/scaling", help="scaling: output folder")
    a = ap.parse_args()
    print(f"torch threads {torch.get_num_threads()}")
    {"prior": prior, "overfit": overfit, "speed": speed, "scaling": scaling}[a.what](a)


if __name__ == "__main__":
    main()
