"""The hands store: schema round trip, canonical vectors, closing directions, joint-order maps,
and the committed default hands."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import zarr

from pipeline.core.errors import InputError, SchemaError
from pipeline.hands.generator import preset, write_hand
from pipeline.hands.joint_order import reorder
from pipeline.hands.kinematics import HandKinematics
from pipeline.hands.model import load_hand, palm_link
from pipeline.hands.record import compute_hand_record
from pipeline.hands.store import open_hands_store, read_hand, write_hands
from schemas.core import validate_group
from schemas.hands import HAND_GROUP

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_HANDS = sorted(p for p in (ROOT / "data" / "hands").iterdir() if p.is_dir())


@pytest.fixture(scope="module")
def gen_hands(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("hands")
    return {n: write_hand(preset(n), d / n).parent
            for n in ("parallel_jaw", "three_finger", "four_finger", "five_finger")}


def test_default_hands_are_committed_and_load():
    names = [p.name for p in DEFAULT_HANDS]
    assert len(names) >= 4
    counts = {p.name: (load_hand(p).n_dof, load_hand(p).n_joints) for p in DEFAULT_HANDS}
    assert counts["gen_parallel_jaw"] == (1, 2)       # one jaw mimics the other
    assert counts["gen_four_finger"] == (16, 16)
    assert counts["gen_five_finger"] == (17, 21)      # four distal mimics


@pytest.mark.parametrize("name", ["parallel_jaw", "three_finger", "four_finger", "five_finger"])
def test_flexion_joints_close_positive(gen_hands, name):
    """The generator curls every finger towards the palm normal for positive flexion and closes
    the jaws for positive slide: the geometric closing rule must find exactly that."""
    hand = load_hand(gen_hands[name])
    rec = compute_hand_record(hand, n_points=64, seed=0)
    sign = dict(zip(hand.joint_names, rec.closing_sign.tolist()))
    closing = {n: s for n, s in sign.items() if "flex" in n or "slide" in n}
    assert closing and all(s == 1 for s in closing.values()), closing
    # canonical vectors: within limits, closed at the closing limit, mimic-consistent
    lo, hi = hand.finite_limits()
    for q in (rec.q_open, rec.q_closed):
        assert np.all(q >= lo - 1e-6) and np.all(q <= hi + 1e-6)
    for n in closing:
        i = hand.joint_names.index(n)
        assert rec.q_closed[i] == pytest.approx(hi[i], abs=1e-6)
        assert rec.q_open[i] == pytest.approx(0.0, abs=1e-6)
    kin = HandKinematics(hand.kinematic_spec())
    qc = torch.tensor(rec.q_closed)[None]
    assert torch.allclose(kin.apply_mimic(qc), qc, atol=1e-6)


def test_palm_is_the_branching_link(gen_hands):
    assert palm_link(load_hand(gen_hands["five_finger"])) == "palm"


def test_store_round_trip(tmp_path, gen_hands):
    recs = [compute_hand_record(load_hand(gen_hands[n]), n_points=32, seed=3)
            for n in ("parallel_jaw", "four_finger")]
    store, man = tmp_path / "hands.zarr", tmp_path / "hands.parquet"
    write_hands(recs, store, man, project_root=tmp_path)
    assert open_hands_store(store) == ["parallel_jaw", "four_finger"]
    sh = read_hand(store, "four_finger")
    assert sh.dims == {"L": 17, "K": 32, "J": 16, "D": 16}
    np.testing.assert_array_equal(sh.arrays["link_points"], recs[1].link_points)
    assert sh.attrs["joint_names"] == list(recs[1].hand.joint_names)
    # FK from the store alone equals FK from the URDF folder
    q = torch.tensor(recs[1].q_closed)[None]
    a = HandKinematics(sh.kinematic_spec()).link_poses(q)
    b = HandKinematics(recs[1].hand.kinematic_spec()).link_poses(q)
    torch.testing.assert_close(a, b)
    import pyarrow.parquet as pq
    t = pq.read_table(man).to_pylist()
    assert [r["hand"] for r in t] == ["parallel_jaw", "four_finger"]
    assert [r["n_dof"] for r in t] == [1, 16]


def test_reader_rejects_a_tampered_store(tmp_path, gen_hands):
    rec = compute_hand_record(load_hand(gen_hands["parallel_jaw"]), n_points=16)
    store = tmp_path / "hands.zarr"
    write_hands([rec], store, tmp_path / "m.parquet", project_root=tmp_path)
    g = zarr.open_group(str(store / "parallel_jaw"), mode="r+")
    g.attrs["joint_names"] = ["only_one"]          # J no longer matches the arrays
    with pytest.raises(SchemaError, match="joint_names"):
        read_hand(store, "parallel_jaw")
    with pytest.raises(SchemaError, match="not in the hands store"):
        read_hand(store, "no_such_hand")
    with pytest.raises(SchemaError, match="does not exist"):
        open_hands_store(tmp_path / "missing.zarr")


def test_schema_checks_dtype_and_shape():
    arrays = {"link_points": np.zeros((2, 4, 6), np.float64)}
    with pytest.raises(SchemaError, match="float64, expected float32"):
        validate_group(arrays, {"schema": "somo.hand", "schema_version": 1}, HAND_GROUP)
    with pytest.raises(SchemaError, match="expected 'somo.hand'"):
        validate_group({}, {"schema": "somo.prior", "schema_version": 1}, HAND_GROUP)


def test_reorder_by_name():
    src = ["a", "b", "c"]
    q = np.array([[1.0, 2.0, 3.0]])
    np.testing.assert_array_equal(reorder(q, src, ["c", "a", "b"]), [[3.0, 1.0, 2.0]])
    t = reorder(torch.tensor(q), src, ["b"])
    assert t.tolist() == [[2.0]]
    back = reorder(reorder(q, src, ["b", "c", "a"]), ["b", "c", "a"], src)
    np.testing.assert_array_equal(back, q)
    with pytest.raises(InputError, match="'d'"):
        reorder(q, src, ["a", "d"])
    with pytest.raises(InputError, match="3 joint names"):
        reorder(np.zeros((1, 2)), src, src)
