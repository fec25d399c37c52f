"""The evaluation figures (pipeline/evaluation/metrics.py) on a hand-built table whose answers
are worked out by hand below: Suc., PF, DF, PF share, Div. (rad and m), Eff., penetration and IK
error; a table without a verdict column is an error, not a success."""

from __future__ import annotations

import math

import numpy as np
import pyarrow as pa
import pytest

from pipeline.core.errors import SchemaError
from pipeline.evaluation.metrics import group_metrics
from pipeline.grasps.diversity import diversity
from pipeline.grasps.table import grasp_table

# three joints: two revolute (the second a mimic of the first, not independent), one prismatic
TYPES = ["revolute", "revolute", "prismatic"]
DOF = [0, 2]
#             0      1      2      3      4      5
STABLE = [True, True, False, True, False, True]
CONVERGED = [True, True, True, False, False, True]
Q = np.array([[0.1, 9.0, 0.01], [0.3, 9.0, 0.02], [0.7, 9.0, 0.05], [0.9, 9.0, 0.06],
              [1.1, 9.0, 0.07], [0.5, 9.0, 0.03]])
PENETRATION = [0.001, 0.002, 0.0, 0.004, 0.0, 0.003]      # m
IK_ERROR = [0.010, 0.020, 0.030, 0.040, 0.050, 0.060]     # m


def _table(drop: str | None = None) -> pa.Table:
    t = grasp_table("hand", "obj", np.tile(np.eye(4), (6, 1, 1)), Q, source="test",
                    source_format="synth", version="test")
    cols = {"stable": STABLE, "ik_converged": CONVERGED, "penetration": PENETRATION,
            "sample_seconds": [0.5] * 6, "ik_seconds": [0.25] * 6,
            "ik_position_error_mean": IK_ERROR}
    for k, v in cols.items():
        if k != drop:
            t = t.append_column(k, pa.array(v))
    return t


def test_figures_worked_out_by_hand():
    m = group_metrics(_table(), TYPES, DOF)
    # successes: stable and converged = rows 0, 1, 5
    assert (m.n, m.success) == (6, 3) and m.success_rate == pytest.approx(50.0)
    # PF: not converged = rows 3, 4; DF: converged but unstable = row 2
    assert (m.pf, m.df) == (2, 1)
    assert m.pf_share == pytest.approx(100 * 2 / 3)
    assert m.success == m.n - m.pf - m.df
    # Div.: population std over rows 0, 1, 5 of the independent revolute joint 0 (0.1, 0.3,
    # 0.5: deviations ±0.2, 0 → sqrt(0.08 / 3)); joint 1 is a mimic, not in DOF; prismatic
    # joint 2 apart (0.01, 0.02, 0.03 → sqrt(0.0002 / 3))
    assert m.diversity == pytest.approx(math.sqrt(0.08 / 3))
    assert m.diversity_m == pytest.approx(math.sqrt(0.0002 / 3))
    assert m.seconds_per_grasp == pytest.approx(0.75)
    assert m.penetration_mean_mm == pytest.approx(10 / 6)
    assert m.penetration_max_mm == pytest.approx(4.0)
    assert m.ik_error_mm == pytest.approx(np.mean(IK_ERROR))


def test_explicit_seconds_replace_the_sampler_columns():
    m = group_metrics(_table(), TYPES, DOF, seconds=np.arange(6.0))
    assert m.seconds_per_grasp == pytest.approx(2.5)


@pytest.mark.parametrize("column", ["ik_converged", "stable"])
def test_a_missing_verdict_column_is_an_error_not_a_success(column):
    with pytest.raises(SchemaError, match=column):
        group_metrics(_table(drop=column), TYPES, DOF)


def test_diversity_needs_two_successes_and_splits_joint_kinds():
    assert all(math.isnan(v) for v in diversity(Q[:1], TYPES, DOF))
    rev, pri = diversity(Q[[0, 3]], TYPES, DOF)          # 0.1, 0.9 → std 0.4; 0.01, 0.06 → 0.025
    assert rev == pytest.approx(0.4) and pri == pytest.approx(0.025)
    rev, pri = diversity(Q[[0, 3]], ["revolute"] * 3, [0, 1])
    assert rev == pytest.approx(0.2) and math.isnan(pri)   # (0.4 + 0) / 2
