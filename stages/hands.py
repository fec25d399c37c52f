"""``somo-data hands …``: list, check, build (the ``hands`` DVC stage), generate hands and make
design variants of any hand."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Optional

import typer

from pipeline.core.errors import HandFolderError, SomoError
from pipeline.core.params import option_or_param, resolve_path
from stages.common import context, echo, reports_errors, stderr_is_tty, user_path, warn

if TYPE_CHECKING:
    from pipeline.hands.record import HandRecord

app = typer.Typer(no_args_is_help=True, help="Robot hands: list, check, build the hands store, "
                                             "generate procedural hands, make design variants.")

DirOpt = Annotated[Optional[Path], typer.Option("--dir", help="hands folder [params: hands.dir]")]


@app.command("list")
@reports_errors
def list_hands(hands_dir: DirOpt = None) -> None:
    """List the hand folders in the hands folder, with DOF / stored joints and token links."""
    from pipeline.hands.folder import discover
    from pipeline.hands.model import load_hand

    root, params = context()
    d = resolve_path(hands_dir, params, "hands.dir", root)
    folders = discover(d)
    if not folders:
        echo(f"no hands in {d}")
        return
    echo(f"{'hand':24s} {'dof/joints':>10s} {'links':>5s}  urdf")
    for f in folders:
        try:
            h = load_hand(f)
        except SomoError as e:
            echo(f"{f.name:24s} {'-':>10s} {'-':>5s}  error: {e.message()}")
            continue
        rel = h.source.urdf_path.relative_to(f)
        echo(f"{h.name:24s} {f'{h.n_dof}/{h.n_joints}':>10s} {len(h.token_links):5d}  {rel}")


def _report(rec: HandRecord) -> list[str]:
    import numpy as np

    from pipeline.geometry.simplify import DISPLAY_FACES

    h = rec.hand
    lines = [f"hand {h.name}: {h.source.urdf_path}",
             f"  DOF {h.n_dof} independent / {h.n_joints} stored joints, {len(h.mimic)} mimic",
             *([f"  variant of {h.source.options.parent.get('name', '?')} "
                f"({h.source.options.parent.get('folder', '?')}): "
                + "; ".join(", ".join(f"{k} {v}" for k, v in e.items())
                            for e in h.source.options.edits)]
               if h.source.options.parent else []),
             f"  root link {h.root_link}"
             + (f" (6 virtual root joints removed: {', '.join(h.virtual_root.joint_names)})"
                if h.virtual_root else ""),
             "  joints (canonical order):"]
    for i, n in enumerate(h.joint_names):
        lo, hi = h.lower[i], h.upper[i]
        unit = "m" if h.joint_types[i] == "prismatic" else "rad"
        lim = "continuous" if not np.isfinite(lo) else f"[{lo:+.4f}, {hi:+.4f}] {unit}"
        extra = ""
        if n in h.mimic:
            l, k, o = h.mimic[n]
            extra = f"  mimic = {k:g}·{l}" + (f" {o:+g}" if o else "")
        s = int(rec.closing_sign[i])
        extra += "  closes " + {1: "+", -1: "−", 0: "?"}[s]
        lines.append(f"    {i:2d} {n:32s} {h.joint_types[i]:10s} {lim}{extra}")
    lines.append(f"  token links ({len(h.token_links)}), {rec.n_points} points each:")
    for i, n in enumerate(h.token_links):
        lines.append(f"    {i:2d} {n:32s} radius {rec.link_radius[i] * 100:6.2f} cm  parent "
                     f"{h.link_parents[i] or '-'}")
    if rec.mesh_sizes:
        nv, nf = sum(r[1] for r in rec.mesh_sizes), sum(r[2] for r in rec.mesh_sizes)
        lines.append(f"  meshes ({len(rec.mesh_sizes)} files): {nv:,} vertices, {nf:,} faces; "
                     f"largest {rec.mesh_sizes[0][0]} ({rec.mesh_sizes[0][1]:,} vertices)")
        dense = [r for r in rec.mesh_sizes if r[2] > DISPLAY_FACES]
        if dense:
            lines.append(f"    {len(dense)} over {DISPLAY_FACES:,} faces (e.g. "
                         f"{dense[0][0]}): renders use a simplified copy, the simulators each "
                         "link's capped convex hull; the link samples use the full mesh")
    kin_only = [l.name for l in h.robot.links if l.name not in set(h.token_links)]
    if kin_only:
        lines.append(f"  kinematic-only links ({len(kin_only)}): {', '.join(kin_only)}")
    lines.append(f"  warnings ({len(rec.warnings)}):" if rec.warnings else "  warnings: none")
    lines += [f"    - {w}" for w in rec.warnings]
    return lines


@app.command("check")
@reports_errors
def check(path: Annotated[Path, typer.Argument(help="hand folder or .urdf file")],
          n_points: Annotated[Optional[int], typer.Option(help="points per link "
                                                          "[params: hands.n_points]")] = None,
          seed: Annotated[Optional[int], typer.Option(help="sampling seed [params: seed]")] = None
          ) -> None:
    """Load one hand (meshes included) and print DOF, mimic, limits, token links and warnings."""
    from pipeline.hands.model import load_hand
    from pipeline.hands.record import compute_hand_record

    root, params = context()
    rec = compute_hand_record(
        load_hand(user_path(path, root)),
        n_points=option_or_param(n_points, params, "hands.n_points", int, root=root),
        seed=option_or_param(seed, params, "seed", int, root=root))
    for line in _report(rec):
        echo(line)


def build_records(folders: list[Path], *, n_points: int, seed: int) -> list[HandRecord]:
    from tqdm import tqdm

    from pipeline.hands.model import load_hand
    from pipeline.hands.record import compute_hand_record

    records = []
    for f in tqdm(folders, desc="hands", unit="hand", leave=False, disable=not stderr_is_tty()):
        records.append(compute_hand_record(load_hand(f), n_points=n_points, seed=seed))
    return records


@app.command("build")
@reports_errors
def build(hands_dir: DirOpt = None,
          out: Annotated[Optional[Path], typer.Option(help="hands store [params: hands.store]")]
          = None,
          manifest: Annotated[Optional[Path], typer.Option(
              help="manifest Parquet [params: hands.manifest]")] = None,
          n_points: Annotated[Optional[int], typer.Option(
              help="points per token link [params: hands.n_points]")] = None,
          seed: Annotated[Optional[int], typer.Option(help="sampling seed [params: seed]")] = None,
          ) -> None:
    """The hands stage (DVC): every hand folder → one Zarr store + a Parquet manifest."""
    from pipeline.hands.folder import discover
    from pipeline.hands.store import write_hands

    root, params = context()
    d = resolve_path(hands_dir, params, "hands.dir", root)
    store = resolve_path(out, params, "hands.store", root)
    man = resolve_path(manifest, params, "hands.manifest", root)
    k = option_or_param(n_points, params, "hands.n_points", int, root=root)
    s = option_or_param(seed, params, "seed", int, root=root)
    if k < 1:
        raise HandFolderError(f"n_points must be >= 1, got {k}", fix="pass a positive count")
    folders = discover(d)
    if not folders:
        raise HandFolderError("no hand folder (a sub-folder with a .urdf) here", path=d,
                              fix="drop a hand folder into it or run `somo-data hands generate`")
    records = build_records(folders, n_points=k, seed=s)
    write_hands(records, store, man, project_root=root)
    for r in records:
        for w in r.warnings:
            warn(f"{r.hand.name}: {w}")
    echo(f"hands: {len(records)} hands → {store.relative_to(root) if store.is_relative_to(root) else store}")
    for r in records:
        echo(f"  {r.hand.name:24s} dof {r.hand.n_dof:3d} / joints {r.hand.n_joints:3d}  "
             f"links {len(r.hand.token_links):3d}  warnings {len(r.warnings)}")


@app.command("generate")
@reports_errors
def generate(preset: Annotated[str, typer.Argument(
                 help="parallel_jaw | three_finger | four_finger | five_finger")],
             out: Annotated[Path, typer.Option(help="output hand folder (created)")],
             name: Annotated[Optional[str], typer.Option(help="hand/robot name "
                                                         "(default: the folder name)")] = None,
             remove_finger: Annotated[Optional[list[int]], typer.Option(
                 help="remove finger with this index (repeatable)")] = None,
             phalanges: Annotated[int, typer.Option(
                 help="add (+n) or remove (−n) phalanges on every finger")] = 0,
             overwrite: Annotated[bool, typer.Option(help="replace an existing folder")] = False,
             ) -> None:
    """Write a procedural hand (URDF + STL meshes) — for default data and hand-design studies."""
    from pipeline.hands import generator as hg
    root, _ = context()
    try:
        spec = hg.preset(preset)
    except (KeyError, ValueError):
        raise HandFolderError(f"unknown preset {preset!r}",
                              fix="use parallel_jaw, three_finger, four_finger or five_finger") \
            from None
    target = user_path(out, root)
    try:
        for i in sorted(remove_finger or [], reverse=True):
            spec = hg.remove_finger(spec, i)
        if phalanges:
            spec = hg.change_phalanges(spec, phalanges)
        spec = dataclasses.replace(spec, name=name or target.name)
        urdf = hg.write_hand(spec, target, overwrite=overwrite)
    except (ValueError, IndexError) as e:
        raise HandFolderError(str(e), path=target, fix="change the generator options") from None
    echo(f"wrote {urdf}")


@app.command("variant")
@reports_errors
def variant(urdf_folder: Annotated[Path, typer.Argument(
                help="the hand folder (or .urdf file) the variant is made from")],
            out: Annotated[Path, typer.Option(help="the variant's hand folder (created)")],
            remove_finger: Annotated[Optional[list[str]], typer.Option(
                help="drop the chain from this link down (repeatable; a finger's base link "
                     "removes the finger)")] = None,
            shorten_fingers: Annotated[bool, typer.Option(
                help="one link less on every (chosen) finger")] = False,
            lengthen_fingers: Annotated[bool, typer.Option(
                help="one link more on every (chosen) finger")] = False,
            keep_thumb: Annotated[bool, typer.Option(
                help="leave the thumb out of --shorten/--lengthen-fingers and --scale-links")]
            = False,
            scale_links: Annotated[Optional[float], typer.Option(
                help="scale the (chosen) fingers' links: geometry, lengths, inertia")] = None,
            finger: Annotated[Optional[list[str]], typer.Option(
                help="choose the fingers through this link (repeatable) [default: every "
                     "finger]")] = None,
            name: Annotated[Optional[str], typer.Option(
                help="robot name (default: the folder name)")] = None,
            overwrite: Annotated[bool, typer.Option(help="replace an existing folder")] = False,
            ) -> None:
    """Write a design variant of any hand, by structure (no names looked up).

    A finger is a chain from the palm (the first link where the hand branches into two or more
    moving sub-trees) to a leaf with at least one moving joint. The thumb is the finger
    farthest from the others: the mean position of its moving joints (all joints at 0) has the
    largest mean distance to the other fingers'. Shortening removes the link between a
    finger's last two moving joints with the last joint (the rest of the finger hangs from the
    previous link by the removed link's joint, the rotations of the joint origins composed,
    the removed link's length dropped); lengthening repeats that link (same mesh, joint limits
    and mimic) as a straight continuation. Edits apply as removals, then shorten / lengthen,
    then scale. The output folder copies the hand's files, holds the edited URDF and a
    hand.yaml naming the parent and the edits.
    """
    from pipeline.hands.model import load_hand
    from pipeline.hands.urdf import parse_urdf
    from pipeline.hands.variant_folder import write_variant
    from pipeline.hands.variants import VariantEdits, make_variant

    root, _ = context()
    src = user_path(urdf_folder, root)
    hand = load_hand(src)
    edits = VariantEdits(tuple(remove_finger or ()), shorten_fingers, lengthen_fingers,
                         keep_thumb, scale_links, tuple(finger or ()))
    v = make_variant(hand, parse_urdf(hand.source.urdf_path), edits)
    target = user_path(out, root)
    urdf = write_variant(hand, v, target, name=name, overwrite=overwrite,
                         parent_label=str(urdf_folder))
    new = load_hand(target)
    echo(f"wrote {urdf}")
    echo(f"  {hand.name} → {new.name}: DOF {hand.n_dof} → {new.n_dof}, joints {hand.n_joints} "
         f"→ {new.n_joints}, token links {len(hand.token_links)} → {len(new.token_links)}")
    for e in v.log:
        echo("  " + ", ".join(f"{k}: {val}" for k, val in e.items()))
