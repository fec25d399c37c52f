"""Leave-one-out gathering (``somo-data loo``) from the JSON ``dvc exp show --json`` writes
(DVC 3's layout: a list of baseline revisions, each with ``data`` holding ``params`` and
``metrics`` per file, and ``experiments`` → ``revs`` of the same shape)."""

from __future__ import annotations

import json
import shutil

from cli import assert_ok, assert_one_error, run
from stage_project import REPO

from pipeline.evaluation.loo import leave_one_out


def _run(name: str, free: list[str], success: dict[str, float]) -> dict:
    return {"rev": name if name == "workspace" else "a1b2c3d", "name": None if name ==
            "workspace" else name,
            "data": {"rev": name, "timestamp": None,
                     "params": {"params.yaml": {"data": {"train": {"annotation_free": free}}}},
                     "metrics": {"artifacts/evaluate/metrics.json": {"data": {"main": {
                         h: {"success_rate": s, "annotation_free": h in free}
                         for h, s in success.items()}}}}}}


def exp_show() -> list:
    workspace = _run("workspace", ["d"], {"a": 60.0, "b": 40.0, "c": 50.0, "d": 20.0})
    base = {**_run("main", ["d"], {"a": 60.0, "b": 40.0, "c": 50.0, "d": 20.0}),
            "experiments": [{"revs": [_run("loo-a", ["a"], {"a": 30.0, "b": 45.0, "c": 50.0,
                                                            "d": 25.0})]},
                            {"revs": [_run("loo-b", ["b"], {"a": 55.0, "b": 10.0, "c": 48.0,
                                                            "d": 22.0})]}]}
    return [workspace, base]


def test_each_hand_free_vs_supervised():
    rows = {r["hand"]: r for r in leave_one_out(exp_show())}
    assert rows["a"]["free"] == 30.0 and rows["a"]["free_runs"] == ["loo-a"]
    assert rows["b"]["free"] == 10.0
    # supervised: the workspace's run (the full model), not a mean with other hands' loo runs
    # (a's figure there is 55 %, with b withheld) nor with the baseline revision
    assert rows["a"]["supervised"] == 60.0 and rows["a"]["supervised_run"] == "workspace"
    assert rows["b"]["supervised"] == 40.0
    assert rows["c"]["free"] is None and rows["c"]["supervised"] == 50.0
    # d is annotation-free in the workspace's run: no supervised figure, though the loo
    # experiments supervised it (each withholding another hand)
    assert rows["d"]["free"] == 20.0 and rows["d"]["supervised"] is None
    assert rows["d"]["supervised_run"] is None


def test_cli_writes_loo_json_and_refuses_a_file_without_experiments(tmp_path, monkeypatch):
    shutil.copy(REPO / "params.yaml", tmp_path / "params.yaml")
    monkeypatch.delenv("SOMO_ROOT", raising=False)
    monkeypatch.chdir(tmp_path)
    src = tmp_path / "exps.json"
    src.write_text(json.dumps(exp_show()))
    assert_ok(run("loo", src))
    out = json.loads((tmp_path / "artifacts" / "evaluate" / "loo.json").read_text())
    assert [r["hand"] for r in out] == ["a", "b", "c", "d"]
    empty = tmp_path / "empty.json"
    empty.write_text("[]")
    assert_one_error(run("loo", empty), "empty.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    assert_one_error(run("loo", bad), "bad.json")
    assert_one_error(run("loo", tmp_path / "none.json"), "none.json")
