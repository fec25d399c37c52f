"""``somo-data grow``: the ``grow`` DVC stage — the dataset grown from its own stable grasps.

MultiDex-style growth: every stable grasp of the filter output (``grow.seeds``) perturbed
``grow.copies`` times (root, joints) and re-optimised on a shorter, cooler schedule
(``augment.synthesis.seed_*``) by the augment library — the same code as ``somo-data augment
--from`` — into ``grow.out``. The ``filter-grow`` stage tests those grasps with the filter's
protocol; ``train`` reads the union of both filter outputs (each grasp once). Seeds near a
stable grasp land near one far more often than from-scratch starts do: the stage that turns
CPU time into stable grasps most cheaply once the first stable grasps exist.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from pipeline.core.executors import ADDRESS_HELP, EXECUTORS, INSTALL_FIX
from pipeline.core.params import option_or_param, param
from stages.common import context, reports_errors, user_path


@reports_errors
def grow(seeds: Annotated[Path | None, typer.Option(
             help="a filter output whose stable rows are the seeds [params: grow.seeds]")] = None,
         copies: Annotated[int | None, typer.Option(
             help="perturbed, re-optimised copies per seed [params: grow.copies]")] = None,
         out: Annotated[Path | None, typer.Option(
             help="output grasps Parquet [params: grow.out]")] = None,
         workers: Annotated[int | None, typer.Option(
             help="processes, one (hand, object) pair each at a time "
                  "[params: augment.workers; 0 = every core]")] = None,
         executor: Annotated[str | None, typer.Option(
             help=f"where the pairs run: {' | '.join(EXECUTORS)} (Ray tasks: {INSTALL_FIX}) "
                  "[params: augment.executor]")] = None,
         address: Annotated[str | None, typer.Option(help=ADDRESS_HELP)] = None,
         ) -> None:
    """The grow stage (DVC): perturbed, re-optimised copies of every stable grasp."""
    from stages.augment import augment

    root, params = context()
    src = user_path(seeds, root) if seeds is not None else param(params, "grow.seeds", Path,
                                                                 root=root)
    dst = user_path(out, root) if out is not None else param(params, "grow.out", Path, root=root)
    m = option_or_param(copies, params, "grow.copies", int, root=root)
    augment(hand=None, object_id=None, per_object=None, from_file=src, copies=m, out=dst,
            seed=None, workers=workers, device=None, executor=executor, address=address)
