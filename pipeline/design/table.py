"""The study's table (``schemas/design.py``): per hand its structure (DOF, joints, token
links) from the hands store and its figures from the evaluation rows, against the base hand."""

from __future__ import annotations

import math

import pyarrow as pa

from pipeline.evaluation.run import Row
from pipeline.hands.store import StoredHand
from schemas.design import DESIGN_TABLE


def design_table(rows: list[Row], hands: list[StoredHand], edits: dict[str, str], base: str
                 ) -> pa.Table:
    """One row per hand of ``hands`` (in order; ``edits``: hand → its edits text, the base
    hand "base"). ``rows``: the evaluation's rows (the per-hand ``all`` rows are used)."""
    per_hand = {r.hand: r.metrics for r in rows if r.object_id == "all"}
    if base not in per_hand:
        raise ValueError(f"the evaluation has no row of the base hand {base!r}")
    b = per_hand[base]
    out = {f.name: [] for f in DESIGN_TABLE}
    for sh in hands:
        m = per_hand[sh.name]
        a = sh.attrs
        vals = {"variant": sh.name, "edit": edits[sh.name], "dof": len(a["dof_names"]),
                "joints": len(a["joint_names"]), "links": len(a["link_names"]), "n": m.n,
                "success": m.success, "success_rate": m.success_rate,
                "diversity": m.diversity, "pf": m.pf, "df": m.df,
                "success_vs_base": m.success_rate - b.success_rate,
                "diversity_vs_base": (m.diversity - b.diversity
                                      if math.isfinite(m.diversity) and math.isfinite(b.diversity)
                                      else math.nan)}
        for k, v in vals.items():
            out[k].append(v)
    return pa.table(out, schema=DESIGN_TABLE)
