"""Leave-one-out (SOMO Fig. 4) from DVC experiments: each hand withheld in turn.

Each experiment is the pipeline run with ``train.annotation_free = [H]`` (``dvc exp run -S``);
``dvc exp show --json`` lists every run's params and metrics. For each hand: its success rate in
the runs where it was annotation-free (its own experiment) next to its success rate in a run
where it was supervised (the workspace's, by default). Nothing here runs DVC: it reads what
``dvc exp show --json`` wrote.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

METRICS_FILE = "artifacts/evaluate/metrics.json"


def runs(tree: Any) -> Iterator[tuple[str, dict, dict]]:
    """Every run in ``dvc exp show --json`` output: (name, params.yaml data, evaluate metrics)."""
    if isinstance(tree, dict):
        data = tree.get("data")
        if isinstance(data, dict) and "params" in data and "metrics" in data:
            params = (data["params"] or {}).get("params.yaml", {}).get("data") or {}
            metrics = (data["metrics"] or {}).get(METRICS_FILE, {}).get("data") or {}
            name = tree.get("name") or data.get("name") or tree.get("rev") or data.get("rev")
            if params and metrics:
                yield str(name), params, metrics
        for v in tree.values():
            yield from runs(v)
    elif isinstance(tree, list):
        for v in tree:
            yield from runs(v)


def leave_one_out(tree: Any) -> list[dict]:
    """Per hand: ``free`` (success % with the hand annotation-free, mean over such runs),
    ``supervised`` (success % in runs where it had GT, mean), and the run names used."""
    free: dict[str, list[float]] = {}
    sup: dict[str, list[float]] = {}
    names: dict[str, list[str]] = {}
    seen = set()
    for name, params, metrics in runs(tree):
        key = (name, str(params.get("train", {}).get("annotation_free")))
        if key in seen:
            continue
        seen.add(key)
        withheld = set(params.get("train", {}).get("annotation_free") or [])
        for hand, m in (metrics.get("main") or {}).items():
            rate = m.get("success_rate")
            if rate is None:
                continue
            (free if hand in withheld else sup).setdefault(hand, []).append(float(rate))
            if hand in withheld:
                names.setdefault(hand, []).append(name)
    out = []
    for hand in sorted(set(free) | set(sup)):
        f, s = free.get(hand), sup.get(hand)
        out.append({"hand": hand, "free": sum(f) / len(f) if f else None,
                    "supervised": sum(s) / len(s) if s else None,
                    "free_runs": names.get(hand, [])})
    return out
