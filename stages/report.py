"""``somo-data report``: the ``report`` DVC stage — one self-contained HTML page of the evaluation.

Reads the evaluation (``evaluate.dir``: ``pairs.parquet``, ``grasps/``, ``metrics.json``,
``timings.json``), the training runs' losses and checkpoints, the hands and objects stores
(meshes for the renders) and writes ``report.out`` (``artifacts/report/index.html``): the
paper-style tables, the plots and, per hand, renders of a successful and a failed grasp on a few
held-out objects (annotation-free hands tinted green), each pair also as an interactive 3D scene
in the page; and the render pairs as one picture beside it (``renders.png``, the README's).
When a design study has run (``design.dir/table.csv``, written by ``somo-data design`` outside
DVC), its table is shown too — the stage does not depend on it: run ``somo-data report`` again
after a study.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from pipeline.core.atomic import atomic_path
from pipeline.core.errors import InputError
from pipeline.core.params import param
from stages.common import context, echo, reports_errors, user_path

if TYPE_CHECKING:
    import numpy as np
    import pyarrow as pa

    from pipeline.report.page import Render

GRID_NAME = "renders.png"      # the render pairs as one picture, beside the page


def _losses(path: Path) -> dict[str, np.ndarray]:
    import numpy as np

    if not path.is_file():
        return {}
    lines = path.read_text().splitlines()
    cols = lines[0].split("\t")
    vals = np.array([[float(v) if v else np.nan for v in ln.split("\t")] for ln in lines[1:]])
    return {c: vals[:, i] for i, c in enumerate(cols)} if len(vals) else {}


def _renders(grasps: pa.Table, rows: list[dict], *, root: Path, params: dict, per_hand: int,
             size: int) -> list[Render]:
    import numpy as np
    import pyarrow as pa
    import torch
    import trimesh

    from pipeline.grasps.table import pose_matrices, q_matrix
    from pipeline.hands.kinematics import HandKinematics
    from pipeline.hands.model import load_hand
    from pipeline.hands.store import hand_source_folder, read_hand
    from pipeline.objects.store import read_object
    from pipeline.report.figures import image_png
    from pipeline.report.page import Render
    from pipeline.report.renders import (
        GREEN,
        GREY,
        OBJECT,
        display_mesh,
        grasp_link_poses,
        hand_meshes,
        render_scene,
    )
    from pipeline.report.scene3d import pair_glb

    hands_store = param(params, "hands.store", Path, root=root)
    objects_store = param(params, "objects.store", Path, root=root)
    hands_dir = param(params, "hands.dir", Path, root=root)
    free = {r["hand"]: r["annotation_free"] for r in rows}
    hand_col = np.asarray(grasps.column("hand").to_pylist())
    obj_col = np.asarray(grasps.column("object").to_pylist())
    ok = np.asarray(grasps.column("stable").to_pylist()) & \
        np.asarray(grasps.column("ik_converged").to_pylist())
    out = []
    meshes: dict[str, trimesh.Trimesh] = {}
    for h in dict.fromkeys(hand_col.tolist()):
        sh = read_hand(hands_store, h)
        hm = hand_meshes(load_hand(hand_source_folder(sh, hands_dir, root, hands_store), h))
        kin = HandKinematics(sh.kinematic_spec(), dtype=torch.float64)
        objs = sorted(set(obj_col[hand_col == h].tolist()),
                      key=lambda o: -int((ok & (hand_col == h) & (obj_col == o)).any()))
        for o in objs[:per_hand]:
            if o not in meshes:
                so = read_object(objects_store, o)
                meshes[o] = display_mesh(trimesh.Trimesh(so.arrays["mesh_vertices"],
                                                         so.arrays["mesh_faces"], process=False))
            color = GREEN if free.get(h) else GREY
            imgs, poses = [], []
            for want in (True, False):
                idx = np.flatnonzero((hand_col == h) & (obj_col == o) & (ok == want))
                if not len(idx):
                    imgs.append(None)
                    poses.append(None)
                    continue
                row = grasps.take(pa.array(idx[:1]))
                T = grasp_link_poses(kin, q_matrix(row)[0], pose_matrices(row)[0])
                links = [m.copy().apply_transform(Tl) for m, Tl in zip(hm.meshes, T)
                         if m is not None]
                imgs.append(image_png(render_scene([(meshes[o], OBJECT)] +
                                                   [(m, color) for m in links], size=size)))
                poses.append(T)
            scene = pair_glb(meshes[o], hm.meshes, poses, hand_color=color, object_color=OBJECT) \
                if any(p is not None for p in poses) else None
            out.append(Render(h, o, bool(free.get(h)), imgs[0], imgs[1], scene))
    return out


@reports_errors
def report(out: Annotated[Path | None, typer.Option(help="[params: report.out]")] = None,
           renders: Annotated[int | None, typer.Option(
               help="held-out objects rendered per hand [params: report.renders_per_hand]")]
           = None) -> None:
    """The report stage (DVC): the evaluation as one HTML page (tables, plots, renders)."""
    import numpy as np
    import pyarrow.parquet as pq

    from pipeline.report.figures import (
        card_histograms,
        guidance_curve,
        loss_curves,
        render_grid,
        scaling_curve,
        success_per_hand,
        success_time_curve,
    )
    from pipeline.report.page import ReportInputs, build_page
    from pipeline.somo.checkpoint import read_model_info
    from pipeline.store.csv_tables import read_csv_table
    from schemas.design import DESIGN_TABLE

    root, params = context()
    ev = param(params, "evaluate.dir", Path, root=root)
    dst = user_path(out, root) if out is not None else param(params, "report.out", Path,
                                                             root=root)
    per_hand = renders if renders is not None else param(params, "report.renders_per_hand", int,
                                                         root=root)
    if not (ev / "pairs.parquet").is_file():
        raise InputError("no evaluation here", path=ev / "pairs.parquet",
                         fix="run `somo-data evaluate` first")
    rows_t = pq.read_table(ev / "pairs.parquet")
    metrics = json.loads((ev / "metrics.json").read_text())
    timings = json.loads((ev / "timings.json").read_text()) if (ev / "timings.json").is_file() \
        else {}
    rows = rows_t.to_pylist()
    main = metrics["main_key"]
    info = read_model_info(root / metrics["checkpoint"])
    mains = [r for r in rows if r["key"] == main and r["object"] == "all"]
    hands = [r["hand"] for r in mains]
    free = [r["annotation_free"] for r in mains]
    by = {(r["key"], r["hand"]): r for r in rows if r["object"] == "all"}
    plots = {"success per hand": success_per_hand(
        hands, [r["success_rate"] for r in mains], free,
        [by.get(("synthesis", h), {}).get("success_rate", np.nan) for h in hands],
        [next((r["success_rate"] for r in rows if r["condition"] == "no-prior"
               and r["hand"] == h and r["object"] == "all"), np.nan) for h in hands])}
    sweep = sorted({r["guidance"] for r in rows if r["object"] == "all"
                    and r["condition"] in ("full", "guidance")})
    if len(sweep) > 1:
        curves = {h: [next((r["success_rate"] for r in rows if r["hand"] == h
                            and r["object"] == "all" and r["guidance"] == s
                            and r["condition"] in ("full", "guidance")), np.nan)
                      for s in sweep] for h in hands}
        plots["guidance sweep"] = guidance_curve(sweep, curves, dict(zip(hands, free)))
    scaling = root / "artifacts" / "scaling" / "scaling.json"   # bench/somo.py scaling, if run
    if scaling.is_file():
        plots["learning curve"] = scaling_curve(json.loads(scaling.read_text()))
    card_path = param(params, "card.out", Path, root=root)
    card = json.loads(card_path.read_text()) if card_path.is_file() else None
    if card:
        plots["dataset: penetration and displacement"] = card_histograms(card)
    if len(metrics.get("success_time", [])) > 1:
        plots["success against time"] = success_time_curve(metrics["success_time"])
    train_dir = param(params, "train.dir", Path, root=root)
    curves = {}
    for label, d in (("SOMO", train_dir), ("no prior", root / "artifacts" / "train_noprior")):
        ls = _losses(d / "losses.tsv")
        for col, name in (("loss_gt", "GT path"), ("loss_prior", "prior path")):
            if col in ls:
                curves[f"{label}: {name}"] = (ls["step"], ls[col])
    if curves:
        plots["training loss"] = loss_curves(curves)
    grasps_path = ev / "grasps" / f"{main}.parquet"
    rend = _renders(pq.read_table(grasps_path), mains, root=root, params=params,
                    per_hand=per_hand, size=param(params, "report.render_size", int, root=root)) \
        if per_hand > 0 and grasps_path.is_file() else []
    tr = info.meta.get("train", {})
    scale = {"hands": f"{len(hands)} ({sum(free)} annotation-free)",
             "held-out objects": str(len(metrics["objects"])),
             "grasps per hand × object × condition": str(metrics["n"]),
             "training": f"{tr.get('steps', '?')} steps of batch {tr.get('batch_size', '?')} on "
                         f"{sum(h['gt'] for h in info.hands.values())} GT grasps",
             "model": f"{info.denoiser.layers} layers, d = {info.denoiser.width}",
             "device": f"{timings.get('device', 'cpu')} "
                       f"({timings.get('torch_threads', '?')} torch threads)",
             "seed": str(metrics["seed"])}
    loo_path = ev / "loo.json"
    design_dir = param(params, "design.dir", Path, root=root)
    design_rows, design_note = None, ""
    if (design_dir / "table.csv").is_file():
        design_rows = read_csv_table(design_dir / "table.csv", DESIGN_TABLE).to_pylist()
        summary = design_dir / "design.json"
        if summary.is_file():
            d = json.loads(summary.read_text())
            design_note = (f"Base hand {d['base_hand']} ({d['base']}); fine-tuned {d['steps']} "
                           f"steps from {d['init_from']}; {d['n']} grasps per hand × "
                           f"{len(d['objects'])} held-out objects; "
                           f"{d['seconds']['total']:.0f} s on {d['device']} (somo-data design).")
    page = build_page(ReportInputs(
        title="SOMO on held-out objects", rows=rows_t, main=main, scale=scale, plots=plots,
        renders=rend, loo=json.loads(loo_path.read_text()) if loo_path.is_file() else None,
        loo_note="Not run here: train one model per withheld hand — dvc exp run --queue -S "
                 "'train.annotation_free=[HAND]' for each hand, dvc queue start, then "
                 "dvc exp show --json > FILE; somo-data loo FILE (README: Leave-one-out).",
        design=design_rows, design_note=design_note, card=card))
    with atomic_path(dst) as tmp:
        tmp.write_text(page, encoding="utf-8")
    grid = dst.with_name(GRID_NAME)
    if rend:
        with atomic_path(grid) as tmp:
            tmp.write_bytes(render_grid([(f"{r.hand} on {r.object_id}", r.success, r.failure,
                                          r.annotation_free) for r in rend]))
    elif grid.exists():
        grid.unlink()                  # no renders this time: no stale grid beside the page
    scenes = sum(r.scene is not None for r in rend)
    echo(f"report: {len(rows)} table rows, {len(plots)} plots, {len(rend)} render pairs "
         f"({scenes} 3D scenes), {len(page.encode()) / 1e6:.1f} MB → {dst}"
         + (f"; render grid → {grid}" if rend else ""))
