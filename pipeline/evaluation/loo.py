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


def leave_one_out(tree: Any, reference: str = "workspace") -> list[dict]:
    """Per hand: ``free`` (success % in the runs where the hand was annotation-free, mean over
    them), ``supervised`` (its success % in the ``reference`` run — the workspace's: the full
    model, every hand but the default annotation-free ones supervised — or None where the hand
    is annotation-free there, or the reference is missing) and the run names used. Other runs
    where the hand happened to be supervised (another hand's leave-one-out experiments) are not
    mixed into ``supervised``: each withholds another hand, so none is the full model."""
    free: dict[str, list[float]] = {}
    names: dict[str, list[str]] = {}
    sup: dict[str, float] = {}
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
            if hand in withheld:
                free.setdefault(hand, []).append(float(rate))
                names.setdefault(hand, []).append(name)
            elif name == reference:
                sup[hand] = float(rate)
    hands = set(free) | set(sup)
    for _, _, metrics in runs(tree):
        hands |= set(metrics.get("main") or {})
    out = []
    for hand in sorted(hands):
        f = free.get(hand)
        out.append({"hand": hand, "free": sum(f) / len(f) if f else None,
                    "supervised": sup.get(hand), "supervised_run": reference if hand in sup
                    else None, "free_runs": names.get(hand, [])})
    return out
