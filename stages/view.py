"""``somo-data view``: an interactive 3D viewer (viser, the optional ``view`` extra) of any grasps
file of the pipeline — import, augment, filter, sample, evaluate — on its objects, or, with
``--hand`` alone, of a hand's prior samples. Prints the URL and serves until Ctrl-C.

The scene (:mod:`pipeline.view.scene`): the object mesh, the hand's link meshes at the stored
grasp coloured by its verdict, for sampled grasps the model's predicted link poses (translucent)
beside the IK'd hand, the hand's surface samples touching or inside the object (the object's
signed distance), and after the filter the settled hand. viser is imported here, inside the
command, so the rest of the command line never loads it.
"""

from __future__ import annotations

import signal
import time
from pathlib import Path
from typing import Annotated

import typer

from pipeline.core.errors import InputError, SchemaError
from pipeline.core.params import param
from stages.common import context, echo, reports_errors, user_path


def _server_module():
    try:
        from pipeline.view import server
    except ImportError as e:
        if "viser" not in str(e):
            raise
        raise InputError("the viewer needs viser, which is not installed",
                         fix='pip install -e ".[view]"') from None
    return server


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def _stop_on_signals() -> None:
    """Ctrl-C (SIGINT) and SIGTERM raise KeyboardInterrupt from here on. Both are (re)installed
    and unblocked: a process started with SIGINT ignored or blocked (a background job of a
    non-interactive shell, a child of a process that blocks it) would otherwise serve forever."""
    signal.signal(signal.SIGINT, _interrupt)
    signal.signal(signal.SIGTERM, _interrupt)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})


@reports_errors
def view(grasps: Annotated[Path | None, typer.Argument(
             help="a grasps Parquet of any stage (import, augment, filter, sample, evaluate)",
             show_default=False)] = None,
         hand: Annotated[str | None, typer.Option(
             help="with a file: start on this hand's grasps; alone: this hand's prior samples")]
         = None,
         object_id: Annotated[str | None, typer.Option(
             "--object", help="start on this object's grasps")] = None,
         index: Annotated[int, typer.Option(
             help="the grasp (or prior sample) to start at, among those chosen")] = 0,
         host: Annotated[str, typer.Option(
             help="address to serve on (0.0.0.0: every interface)")] = "127.0.0.1",
         port: Annotated[int, typer.Option(help="port (the next free one when taken)")] = 8080,
         penetration_mm: Annotated[float, typer.Option(
             help="an unstable grasp whose input penetrates deeper is coloured a penetration "
                  "failure, else a displacement failure")] = 5.0,
         contact_mm: Annotated[float, typer.Option(
             help="hand surface samples this close outside the object are drawn as contacts")]
         = 2.0,
         ) -> None:
    """Interactive 3D view of a grasps file (or of a hand's prior samples) in the browser."""
    from pipeline.grasps.store import read_grasps
    from pipeline.hands.store import read_hand
    from pipeline.view.assets import Assets, prior_samples
    from pipeline.view.records import grasp_records
    from pipeline.view.scene import SceneOptions

    root, params = context()
    hands_store = param(params, "hands.store", Path, root=root)
    assets = Assets(hands_store=hands_store,
                    objects_store=param(params, "objects.store", Path, root=root),
                    hands_dir=param(params, "hands.dir", Path, root=root), project_root=root)
    if grasps is None and hand is None:
        raise InputError("nothing to show", fix="give a grasps file (e.g. somo-data view "
                                                "artifacts/filter/grasps.parquet) or --hand H "
                                                "for a hand's prior samples")
    if grasps is None:
        sh = read_hand(hands_store, hand)
        ha = assets.hand(hand)
        prior_path = param(params, "prior.dir", Path, root=root) / f"{hand}.zarr"
        samples = prior_samples(prior_path, ha, sh.attrs["content_hash"])
        if not len(samples.poses):
            raise SchemaError("holds no prior samples", path=prior_path,
                              fix=f"run `somo-data prior --hand {hand} --force`")
        server = _server_module()
        viewer = server.PriorViewer(samples, ha, title=f"prior of {hand}", host=host,
                                    port=port, start=index)
        what = f"{len(samples.poses)} prior samples of {hand} ({prior_path})"
    else:
        path = user_path(grasps, root)
        table, _ = read_grasps(path, hands_store)
        records = grasp_records(table)
        if not records:
            raise SchemaError("holds no grasps", path=path,
                              fix="point the viewer at a file with rows (somo-data grasps stats)")
        hands = sorted({r.hand for r in records})
        objects = sorted({r.object_id for r in records})
        if hand is not None and hand not in hands:
            raise InputError(f"no grasps of hand {hand!r} (the file has {hands})", path=path,
                             fix="choose one of those hands or leave out --hand")
        if object_id is not None and object_id not in objects:
            raise InputError(f"no grasps of object {object_id!r} (the file has "
                             f"{objects[:8]}{' …' if len(objects) > 8 else ''})", path=path,
                             fix="choose one of those objects or leave out --object")
        assets.require_objects(objects, path)
        for h in hands:                       # hand folders changed since the store: fail now
            assets.hand(h)
        server = _server_module()
        viewer = server.GraspViewer(
            records, assets, title=path.name,
            options=SceneOptions(contact_tolerance=contact_mm * 1e-3,
                                 penetration_tolerance=penetration_mm * 1e-3),
            host=host, port=port, hand=hand, object_id=object_id, start=index)
        what = f"{len(records)} grasps of {path}"
    try:
        _stop_on_signals()
        echo(f"view: {what} → {viewer.url}  (Ctrl-C to stop)")
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        viewer.stop()
    echo("view: stopped")
