"""Schema of the ``design`` study's table (``artifacts/design/table.csv``, one row per hand:
the base hand first, then each variant).

Units: ``success_rate`` and ``success_vs_base`` in % / percentage points; ``diversity`` and
``diversity_vs_base`` in rad (mean per-joint standard deviation over the successful grasps,
:mod:`pipeline.evaluation.metrics`); NaN where a hand had fewer than two successes.
"""

from __future__ import annotations

import pyarrow as pa

DESIGN_TABLE = pa.schema([
    pa.field("variant", pa.string()),          # the hand's name (base, or <base>__<name>)
    pa.field("edit", pa.string()),             # "base", or the edits (hands variant options)
    pa.field("dof", pa.int64()),               # independent joints
    pa.field("joints", pa.int64()),            # stored joints (mimic included)
    pa.field("links", pa.int64()),             # token links
    pa.field("n", pa.int64()),                 # grasps evaluated (held-out objects × design.n)
    pa.field("success", pa.int64()),           # stable and IK converged
    pa.field("success_rate", pa.float64()),    # %
    pa.field("diversity", pa.float64()),       # rad
    pa.field("pf", pa.int64()),                # IK not converged
    pa.field("df", pa.int64()),                # IK converged, stability test failed
    pa.field("success_vs_base", pa.float64()), # percentage points, this hand − the base hand
    pa.field("diversity_vs_base", pa.float64()),  # rad
])
