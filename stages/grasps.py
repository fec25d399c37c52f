"""``somo-data import`` / ``export`` / ``grasps validate|stats``: CMap-era torch files in and out.

The engines are :mod:`pipeline.grasps.cmap_import` and :mod:`pipeline.grasps.cmap_export`; this
module reads the options and params, calls them and prints their reports.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from pipeline.core.errors import ParamsError
from pipeline.core.params import option_or_param, param, resolve_path
from pipeline.core.paths import relative_to_root
from stages.common import context, echo, reports_errors, user_path, warn

if TYPE_CHECKING:
    from pipeline.grasps.cmap_import import ImportReport

app = typer.Typer(no_args_is_help=True, help="Imported grasp files: validate, stats.")


def parse_pairs(entries: list[str] | None, what: str) -> dict[str, str]:
    """``["A=B", ...]`` → ``{A: B}``."""
    out: dict[str, str] = {}
    for e in entries or []:
        a, sep, b = e.partition("=")
        if not sep or not a.strip() or not b.strip():
            raise ParamsError(f"--hand-map {e!r} is not {what}",
                              fix=f"write --hand-map {what}, e.g. allegro=cmap_allegro")
        out[a.strip()] = b.strip()
    return out



def print_import_report(rep: ImportReport, root: Path) -> None:
    from pipeline.grasps.cmap_import import MIMIC_TOL
    from schemas.grasps import REJECT_REASONS, SPLITS

    L = rep.layout
    rot = {"rot6d": "rot6d root", "euler_xyz": "Euler XYZ root"}[L.rotation]
    echo(f"import {rep.source}: {rep.rows} rows, format {L.name} ({L.arity}-tuples, {rot}"
         f"{', post-simulation poses' if L.is_post_sim else ''}"
         f"{', contact maps' if L.has_contact_map else ''})")
    for r, (h, n, k) in rep.robots.items():
        echo(f"  robot {r or '<unreadable>'!r:24s} → {h or 'no hand':24s} {n:8d} rows, "
             f"{k:8d} imported")
    echo(f"  imported {rep.imported} → {relative_to_root(rep.out, root)}"
         + (f" (+ {rep.contact_maps} contact maps in {relative_to_root(rep.cmap_path, root)})"
            if rep.cmap_path is not None else ""))
    total = sum(rep.rejected.values())
    parts = ", ".join(f"{r} {rep.rejected[r]}" for r in REJECT_REASONS if rep.rejected[r])
    echo(f"  rejected {total} → {relative_to_root(rep.rejects, root)}" + (f": {parts}" if parts else ""))
    echo("  split: " + ", ".join(f"{s} {rep.splits.get(s, 0)}" for s in SPLITS)
         + (f" ({len(rep.unassigned_objects)} object(s) not in the split file, e.g. "
            f"{rep.unassigned_objects[:3]})" if rep.unassigned_objects else ""))
    for h, st in rep.hands.items():
        if st.near_limit_values:
            echo(f"  {h}: {st.near_limit_values} joint values in {st.near_limit_rows} rows "
                 f"outside the limits within tolerance (max {st.near_limit_max:.3g}); kept as "
                 "stored")
        for m, (mx, total, seen, cnt) in st.mimic.items():
            echo(f"  {h}: mimic {m}: |q − (k·q_leader + b)| max {mx:.3g}, mean "
                 f"{total / max(seen, 1):.3g}, {cnt} rows > {MIMIC_TOL:g} (kept as stored)")
    n_off, nerr, dot = rep.rot6d_off
    if n_off:
        echo(f"  rot6d: {n_off} rows are not two orthonormal columns (max |‖c‖−1| {nerr:.3g}, "
             f"max |cos| {dot:.3g}); decoded by the symmetric Gram–Schmidt")
    if rep.cast_rows:
        warn(f"{rep.cast_rows} rows store q in another float type than float32: cast to "
             "float32 (export will not reproduce them bit for bit)")
    unknown = {r: n for r, (h, n, _) in rep.robots.items() if h is None and r}
    if unknown:
        warn(f"robot(s) {sorted(unknown)} have no hand: their rows are in the rejects file; "
             "pass --hand-map ROBOT=HAND to import them")
    echo(f"  {rep.seconds:.2f} s" + ("" if rep.fast_reader else " (read with torch.load)"))




FORMAT_HELP = "cmap | cmap-filtered | multidex"


@reports_errors
def import_grasps(
        source: Annotated[Path, typer.Option(help="CMap-style torch file (.pt)")],
        split: Annotated[Path | None, typer.Option(
            help='split JSON {"train": [...], "validate": [...]} by object name '
                 "[params: grasps.split; '' = none]")] = None,
        hand_map: Annotated[list[str] | None, typer.Option(
            help="ROBOT=HAND: the store hand of a robot name in the file (repeatable) "
                 "[params: grasps.hand_map; default: the same name]")] = None,
        format: Annotated[str | None, typer.Option(
            help=f"force a layout: {FORMAT_HELP} [params: grasps.format; auto = detect]")]
        = None,
        out: Annotated[Path | None, typer.Option(
            help="grasps Parquet [default: <grasps.dir>/<source stem>.parquet]")] = None,
        rejects: Annotated[Path | None, typer.Option(
            help="rejects Parquet [default: <out stem>.rejects.parquet]")] = None,
        store: Annotated[Path | None, typer.Option(
            help="hands store [params: hands.store]")] = None,
        tolerance: Annotated[float | None, typer.Option(
            help="joint-limit tolerance, rad or m; beyond it a row is rejected "
                 "[params: grasps.tolerance]")] = None,
) -> None:
    """CMapDataset / CMapDataset_filtered / MultiDex torch file → grasps Parquet + rejects."""
    from pipeline.grasps.cmap_formats import VARIANTS
    from pipeline.grasps.cmap_import import import_file
    from pipeline.grasps.splits import read_split

    root, params = context()
    src = user_path(source, root)
    store_p = resolve_path(store, params, "hands.store", root)
    tol = option_or_param(tolerance, params, "grasps.tolerance", float, root=root)
    if not (tol >= 0):
        raise ParamsError(f"tolerance must be >= 0, got {tol}", fix="pass --tolerance 1e-3")
    fmt = option_or_param(format, params, "grasps.format", str, root=root)
    if fmt not in ("auto",) + VARIANTS:
        raise ParamsError(f"unknown format {fmt!r}", fix=f"use auto, {FORMAT_HELP}")
    mapping = dict(param(params, "grasps.hand_map", dict, root=root))
    if not all(isinstance(k, str) and isinstance(v, str) for k, v in mapping.items()):
        raise ParamsError("grasps.hand_map must map robot names to hand names (strings)",
                          path=root / "params.yaml", fix="write grasps.hand_map: {ROBOT: HAND}")
    mapping.update(parse_pairs(hand_map, "ROBOT=HAND"))
    split_p: Path | None
    if split is not None:
        split_p = user_path(split, root) if str(split) else None
    else:
        s = param(params, "grasps.split", str, root=root)
        split_p = root / s if s else None
    out_p = (user_path(out, root) if out is not None
             else param(params, "grasps.dir", Path, root=root) / f"{src.stem}.parquet")
    rej_p = (user_path(rejects, root) if rejects is not None
             else out_p.parent / f"{out_p.name.removesuffix('.parquet')}.rejects.parquet")
    if rej_p.resolve() == out_p.resolve():
        raise ParamsError("--rejects and --out are the same file", fix="pass another --rejects")
    rep = import_file(src, hands_store=store_p, hand_map=mapping,
                      forced=None if fmt == "auto" else fmt, tolerance=tol,
                      split=read_split(split_p) if split_p else None, out=out_p,
                      rejects=rej_p, project_root=root)
    print_import_report(rep, root)


@reports_errors
def export_grasps(
        grasps: Annotated[Path, typer.Option(help="grasps Parquet written by `import`")],
        out: Annotated[Path, typer.Option(help="torch file to write (.pt)")],
        format: Annotated[str | None, typer.Option(
            help=f"{FORMAT_HELP} [default: the format the rows came from]")] = None,
        hand_map: Annotated[list[str] | None, typer.Option(
            help="HAND=ROBOT: robot name to write for a hand (repeatable) "
                 "[default: the robot name of the source]")] = None,
) -> None:
    """Grasps Parquet → CMap-style torch file ({'info', 'metadata'}), bit-exact round trip."""
    from pipeline.grasps.cmap_export import export_file

    root, _ = context()
    rep = export_file(user_path(grasps, root), target=format, out=user_path(out, root),
                      hand_map=parse_pairs(hand_map, "HAND=ROBOT"))
    echo(f"export: {rep.rows} grasps → {relative_to_root(rep.out, root)} as {rep.layout.name} "
         f"({rep.layout.arity}-tuples); root rotation as stored for {rep.reused_root} rows, "
         f"converted for {rep.converted_root}")
    for r, n in rep.robots.items():
        echo(f"  robot {r!r}: {n}")


@app.command("validate")
@reports_errors
def validate(file: Annotated[Path, typer.Argument(help="grasps Parquet")],
             store: Annotated[Path | None, typer.Option(
                 help="hands store [params: hands.store]")] = None) -> None:
    """Re-derive every invariant of a grasps file against the hands store (exit 2 if broken)."""
    from pipeline.grasps.store import validate_grasps

    root, params = context()
    store_p = resolve_path(store, params, "hands.store", root)
    p = user_path(file, root)
    s = validate_grasps(p, store_p)
    echo(f"ok: {relative_to_root(p, root)}: {s['rows']} grasps, "
         + ", ".join(f"{h} {n}" for h, n in s["hands"].items())
         + (f"; {s['contact_maps']} contact maps" if s["contact_maps"] else "")
         + (f"; {s['duplicate_ids']} duplicate grasp ids (identical grasps)"
            if s["duplicate_ids"] else ""))


@app.command("stats")
@reports_errors
def stats(file: Annotated[Path, typer.Argument(help="grasps Parquet")]) -> None:
    """Counts per hand × object × split."""
    from pipeline.grasps.store import read_grasps

    root, _ = context()
    p = user_path(file, root)
    table, _meta = read_grasps(p)
    g = table.group_by(["hand", "object", "split"]).aggregate([("grasp_id", "count")])
    g = g.sort_by([("hand", "ascending"), ("object", "ascending"), ("split", "ascending")])
    echo(f"{relative_to_root(p, root)}: {table.num_rows} grasps")
    echo(f"{'hand':24s} {'object':32s} {'split':10s} {'grasps':>8s}")
    for h, o, s, c in zip(*(g.column(k).to_pylist() for k in
                            ("hand", "object", "split", "grasp_id_count"))):
        echo(f"{h:24s} {o:32s} {s:10s} {c:8d}")
    for key in ("hand", "split"):
        t = table.group_by([key]).aggregate([("grasp_id", "count")]).sort_by(key)
        echo(f"per {key}: " + ", ".join(f"{a} {b}" for a, b in zip(
            t.column(key).to_pylist(), t.column("grasp_id_count").to_pylist())))
