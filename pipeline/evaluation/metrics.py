"""The paper's evaluation figures (SOMO §4.2–4.3, Tables 2–5) from filtered grasps.

Input: a grasps table that went through the stability test in evaluation mode (not dataset
mode: success = the object's COM within ``max_displacement`` = 2 cm of where the grasp phase
left it, after the six pushes — D(R,O)'s and the paper's rule). Per (hand, object) and per hand:

- **Suc.** success rate (%): stable *and* IK converged — every IK failure counts as a failure;
- **PF / DF** (Table 4): PF = IK did not converge within its budget; DF = IK converged but the
  grasp failed the test; ``PF / (PF + DF)``;
- **Div.** (rad): for each independent joint, the standard deviation of its value over the
  successful grasps (population std), averaged over the hand's independent revolute joints
  (prismatic joints, in metres, are reported apart as ``diversity_m`` when the hand has them);
  per hand the successful grasps of all its evaluation objects are pooled (the paper's numbers,
  0.3–0.6, are of this kind). NaN with fewer than 2 successes;
- **Eff.** seconds of wall clock per grasp, one definition for every generator (the model,
  the synthesis baseline, any refinement): the generator's whole run on the evaluation's cores
  (``evaluate.workers`` processes for synthesis, the sampler's threads for the model), split
  among its grasps so that they sum to the run's wall time — a throughput, not one worker's
  time; beside it **CPU-s** per grasp (every thread and worker of the run). Simulation is not
  part of either. The core count is in ``timings.json``;
- penetration of the input grasp (mean / max, mm, the filter's ``penetration``), and the IK
  residual (mean link error, mm and degrees).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import pyarrow as pa

from pipeline.core.errors import SchemaError
from pipeline.grasps.diversity import diversity
from pipeline.grasps.table import q_matrix


@dataclass(frozen=True)
class GroupMetrics:
    """The figures of one group of grasps (one (hand, object) pair or one hand)."""

    n: int
    success: int
    success_rate: float          # %
    pf: int
    df: int
    pf_share: float              # PF / (PF + DF), % (NaN when both are 0)
    diversity: float             # rad, mean per-joint std over successful grasps (revolute)
    diversity_m: float           # m, the same over prismatic joints (NaN when none)
    seconds_per_grasp: float     # wall clock of the generator's run per grasp (Eff.)
    cpu_seconds_per_grasp: float  # CPU-seconds of the run per grasp
    penetration_mean_mm: float
    penetration_max_mm: float
    ik_error_mm: float
    ik_error_deg: float

    def to_dict(self) -> dict:
        return asdict(self)


def _mean(v: np.ndarray) -> float:
    """nanmean that is NaN, silently, for an empty or all-NaN array."""
    v = np.asarray(v, np.float64)
    return float(v[np.isfinite(v)].mean()) if np.isfinite(v).any() else float("nan")


def _col(table: pa.Table, name: str, default: float = np.nan) -> np.ndarray:
    if name in table.column_names:
        return np.asarray(table.column(name).to_numpy(zero_copy_only=False))
    return np.full(table.num_rows, default)


def _required(table: pa.Table, name: str) -> np.ndarray:
    """A column the figures cannot do without (SchemaError when absent: a missing verdict
    must not read as a success)."""
    if name not in table.column_names:
        raise SchemaError(f"the grasps table has no {name!r} column",
                          fix="evaluate grasps that went through IK and the stability test")
    return np.asarray(table.column(name).to_numpy(zero_copy_only=False))


def group_metrics(table: pa.Table, joint_types: list[str], dof: list[int],
                  seconds: np.ndarray | None = None, cpu_seconds: np.ndarray | None = None
                  ) -> GroupMetrics:
    """The figures of the grasps in ``table`` (one hand), see the module docstring.
    ``seconds`` (n,) wall seconds per grasp; default: the sampler's ``sample_seconds +
    ik_seconds``. ``cpu_seconds`` (n,) CPU-seconds per grasp (default: unknown, NaN)."""
    n = table.num_rows
    stable = _required(table, "stable").astype(bool)
    converged = _required(table, "ik_converged").astype(bool)
    ok = stable & converged
    pf = int((~converged).sum())
    df = int((converged & ~stable).sum())
    q = q_matrix(table.filter(pa.array(ok))) if ok.any() else np.zeros((0, len(joint_types)))
    div_r, div_m = diversity(q, joint_types, dof)
    secs = (_col(table, "sample_seconds", 0.0) + _col(table, "ik_seconds", 0.0)
            if seconds is None else np.asarray(seconds, np.float64))
    pen = _col(table, "penetration") * 1e3
    return GroupMetrics(
        n=n, success=int(ok.sum()), success_rate=100.0 * ok.mean() if n else float("nan"),
        pf=pf, df=df, pf_share=100.0 * pf / (pf + df) if pf + df else float("nan"),
        diversity=div_r, diversity_m=div_m,
        seconds_per_grasp=_mean(secs),
        cpu_seconds_per_grasp=_mean(np.full(n, np.nan) if cpu_seconds is None
                                    else np.asarray(cpu_seconds, np.float64)),
        penetration_mean_mm=_mean(pen),
        penetration_max_mm=float(np.nanmax(pen)) if np.isfinite(pen).any() else float("nan"),
        ik_error_mm=_mean(_col(table, "ik_position_error_mean")),
        ik_error_deg=_mean(_col(table, "ik_rotation_error_mean")))
