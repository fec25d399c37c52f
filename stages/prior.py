"""``somo-data prior``: the ``prior`` DVC stage — morphology-prior samples per hand.

Reads the hands store, writes ``<prior.dir>/<hand>.zarr`` (schema ``schemas/prior.py``). A hand
whose store already holds the same configuration hash (hand content + parameters + seed) is
skipped, so adding one hand to ``data/hands/`` computes only that hand's prior.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Annotated, Optional

import typer

from pipeline.core.devices import pick_device
from pipeline.core.errors import ParamsError
from pipeline.core.params import (
    config_from_params,
    option_or_param,
    param,
    resolve_path,
)
from stages.common import context, echo, reports_errors, stderr_is_tty


@reports_errors
def prior(hand: Annotated[Optional[list[str]], typer.Option(
              help="only these hands (repeatable) [default: every hand in the store]")] = None,
          n: Annotated[Optional[int], typer.Option(help="samples per hand [params: prior.n]")]
          = None,
          seed: Annotated[Optional[int], typer.Option(help="[params: seed]")] = None,
          store: Annotated[Optional[Path], typer.Option(
              help="hands store [params: hands.store]")] = None,
          out: Annotated[Optional[Path], typer.Option(
              help="output folder, <hand>.zarr each [params: prior.dir]")] = None,
          device: Annotated[Optional[str], typer.Option(
              help="auto | cpu | cuda [params: prior.device]")] = None,
          force: Annotated[bool, typer.Option(help="recompute even if up to date")] = False,
          ) -> None:
    """The prior stage (DVC): FK samples of each hand's configuration space (no grasp labels)."""
    from pipeline.hands.prior import PriorConfig
    from pipeline.hands.prior_store import config_dict, config_hash, existing_hash, write_prior
    from pipeline.hands.store import read_hand, require_hands

    root, params = context()
    store_p = resolve_path(store, params, "hands.store", root)
    out_d = resolve_path(out, params, "prior.dir", root)
    n_ = option_or_param(n, params, "prior.n", int, root=root)
    seed_ = option_or_param(seed, params, "seed", int, root=root)
    if n_ < 1:
        raise ParamsError(f"n must be >= 1, got {n_}", fix="pass a positive --n")
    cfg = config_from_params(PriorConfig, params, "prior", root=root,
                             ignore=("dir", "n", "chunk", "device"))
    chunk = param(params, "prior.chunk", int, root=root)
    dev = pick_device(device or param(params, "prior.device", str, root=root))
    names = require_hands(hand, store_p)
    chosen = hand or names
    out_d.mkdir(parents=True, exist_ok=True)
    if not hand:  # full run: remove priors of hands that are gone
        for p in out_d.glob("*.zarr"):
            if p.stem not in names:
                shutil.rmtree(p)
    for h in chosen:
        sh = read_hand(store_p, h)
        conf = config_dict(cfg, n_, seed_)
        path = out_d / f"{h}.zarr"
        if not force and existing_hash(path) == config_hash(sh, conf):
            echo(f"prior {h}: up to date")
            continue
        secs = write_prior(sh, path, n=n_, chunk=chunk, cfg=cfg, seed=seed_, device=dev,
                           progress=stderr_is_tty())
        echo(f"prior {h}: {n_} samples in {secs:.2f} s ({n_ / secs:,.0f} samples/s, {dev})")
