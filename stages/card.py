"""``somo-data card``: the ``card`` DVC stage — the dataset card of the filtered dataset.

Reads the filter outputs of the dataset (``card.inputs``: the synthesised grasps' and, when the
pipeline grows the dataset, the grown grasps'; each grasp counted once) and the hands store,
and writes ``card.out`` (``artifacts/filter/card.json``, :mod:`pipeline.grasps.card`): grasps,
stable grasps, yield and diversity per hand and per (hand, object), the growth's yield, the
penetration and displacement distributions, the simulator and protocol, and the CPU time the
files' stages recorded. The report shows it; users read it before they train.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from pipeline.core.atomic import atomic_path
from pipeline.core.clock import read_cost
from pipeline.core.errors import InputError
from pipeline.core.params import grasp_files, param
from stages.common import context, echo, reports_errors, user_path

ROLES = ("synthesised", "grown")


@reports_errors
def card(inputs: Annotated[list[Path] | None, typer.Option(
             "--input", help="filter outputs of the dataset, in order (repeatable) "
                             "[params: card.inputs]")] = None,
         out: Annotated[Path | None, typer.Option(help="[params: card.out]")] = None) -> None:
    """The card stage (DVC): the dataset card of the filter outputs → card.json."""
    import numpy as np

    from pipeline.grasps.card import dataset_card
    from pipeline.grasps.store import read_grasp_union, read_grasps
    from pipeline.hands.store import read_hand

    root, params = context()
    files = [user_path(p, root) for p in inputs] if inputs else grasp_files(params,
                                                                          "card.inputs", root)
    dst = user_path(out, root) if out is not None else param(params, "card.out", Path,
                                                             root=root)
    hands_store = param(params, "hands.store", Path, root=root)
    metas = []
    for f in files:
        t, meta = read_grasps(f, hands_store)
        if "stable" not in t.column_names:
            raise InputError("not a filter output (no `stable` column)", path=f,
                             fix="list the filter outputs in card.inputs")
        metas.append(meta)
    table, union = read_grasp_union(files, hands_store)
    origin = np.concatenate([np.full(s["kept"], i) for i, s in enumerate(union["sources"])])
    hands = {}
    for h in union["hands"]:
        a = read_hand(hands_store, h).attrs
        hands[h] = {k: list(a[k]) for k in ("joint_names", "joint_types", "dof_names")}
    described = []
    for i, (f, s, m) in enumerate(zip(files, union["sources"], metas)):
        cost = read_cost(f)                    # the sidecar: augment's and filter's CPU time
        flt, aug = cost.get("filter", {}), cost.get("augment", {})
        cpu = [x for x in (aug.get("cpu_seconds"), flt.get("cpu_seconds")) if x is not None]
        described.append({"file": f.relative_to(root).as_posix() if f.is_relative_to(root)
                          else str(f), "role": ROLES[min(i, len(ROLES) - 1)],
                          "rows": s["rows"], "kept": s["kept"],
                          "augment_cpu_seconds": aug.get("cpu_seconds"),
                          "filter_cpu_seconds": flt.get("cpu_seconds"),
                          "cpu_seconds": sum(cpu) if cpu else None})
    c = dataset_card(table, origin, hands, files=described, filter_meta=metas[0].get("filter", {}))
    with atomic_path(dst) as tmp:
        tmp.write_text(json.dumps(c, indent=2, sort_keys=True) + "\n")
    echo(f"card: {c['grasps']} grasps, {c['stable']} stable ({c['yield_pct']} %) → {dst}")
    for h, v in c["hands"].items():
        g = v["grown"]
        grown = (f"; grown {g['stable']} / {g['grasps']} ({g['yield_pct']} %)"
                 if g["grasps"] else "")
        div = " / ".join(f"{v[k]} {u}" for k, u in (("diversity_rad", "rad"), ("diversity_m", "m"))
                         if v[k] is not None) or "–"
        echo(f"  {h:<24} stable {v['stable']:>6} / {v['grasps']:<6} ({v['yield_pct']} %), "
             f"Div. {div}{grown}")
    if c["stable_per_cpu_minute"] is not None:
        echo(f"  {c['cpu_seconds']} CPU-s recorded by the stages: "
             f"{c['stable_per_cpu_minute']} stable grasps per CPU-minute")
