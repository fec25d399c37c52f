"""Grasp synthesis library (pipeline/synthesis/contact_candidates.py, grasp_energy.py, grasp_synthesis.py)
on real inputs: hands built by the hands stage's code from the default and a generated
(never seen) hand folder, objects built by the objects stage's code from the procedural box.

Energy terms on cases with a known answer (opposing vs same-face contacts on a cube, a link
inside / outside the object, self-penetration open vs fist, joint-limit hinge); the automatic
point sets on the generator's known geometry; synthesis lowers contact distance and
penetration, is deterministic for a seed, works for an unseen hand and the shared Allegro;
from-seeds augmentation; bad input. Seeded, no timing assertions.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.core.errors import InputError
from pipeline.hands import generator as hg
from pipeline.hands.kinematics import HandKinematics
from pipeline.hands.model import load_hand
from pipeline.hands.record import compute_hand_record
from pipeline.hands.store import read_hand, write_hands
from pipeline.objects.folder import read_object as read_object_folder
from pipeline.objects.generator import default_objects, write_object
from pipeline.objects.record import compute_object_record
from pipeline.objects.store import read_object, write_objects
from pipeline.synthesis.contact_candidates import hand_geometry
from pipeline.synthesis.energy import (
    alignment,
    coarse_sdf,
    force_closure,
    grasp_terms,
    joint_limits,
    link_points,
    penetration,
    row_penetration,
    sdf_normals,
    self_penetration,
)
from pipeline.synthesis.optimize import (
    SynthesisConfig,
    augment_from_seeds,
    refine,
    stored_object_target,
    synthesize,
)

ROOT = Path(__file__).resolve().parents[1]
BOX = "somo+box_8cm"               # 8 cm cube standing on z = 0: centre (0, 0, 0.04)
FAST = SynthesisConfig(n_steps=100, batch_size=8, seed_steps=60)   # short runs, small batches


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """Batches this small run fastest on one thread (more threads only add synchronisation;
    on a busy 2-core machine 5–10× slower)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def stores(tmp_path_factory) -> Path:
    """hands.zarr (gen_four_finger, gen_parallel_jaw, a generated three-finger hand with four
    phalanges per finger that no code has seen) and objects.zarr (the 8 cm box)."""
    d = tmp_path_factory.mktemp("synthesis")
    unseen = hg.change_phalanges(hg.remove_finger(hg.preset("four_finger"), 1), 1,
                                 name="unseen_hand")
    hg.write_hand(unseen, d / "hands" / "unseen_hand")
    folders = [ROOT / "data" / "hands" / "gen_four_finger",
               ROOT / "data" / "hands" / "gen_parallel_jaw", d / "hands" / "unseen_hand"]
    records = [compute_hand_record(load_hand(f), n_points=256, seed=0) for f in folders]
    write_hands(records, d / "hands.zarr", d / "hands.parquet", project_root=d)
    f = d / "objects" / "somo" / "box_8cm"
    write_object(default_objects()["box_8cm"](), f)
    rec = compute_object_record(read_object_folder(f), n_points=8192, cache_dir=d / "cache")
    write_objects([rec], d / "objects.zarr", d / "objects.parquet", project_root=d)
    return d


def _hand(stores: Path, name: str):
    sh = read_hand(stores / "hands.zarr", name)
    return sh, HandKinematics(sh.kinematic_spec())


def _box(stores: Path):
    return read_object(stores / "objects.zarr", BOX)


# --------------------------------------------------------------------------- energy terms


def test_force_closure_opposing_contacts_beat_same_face(stores):
    sdf = _box(stores).sdf()
    h = sdf.spacing
    c = torch.tensor([0.0, 0.0, 0.04])
    opposing = torch.tensor([[[0.04, 0.0, 0.04], [-0.04, 0.0, 0.04]]])
    same = torch.tensor([[[0.04, 0.02, 0.04], [0.04, -0.02, 0.04]]])
    four = torch.tensor([[[0.04, 0.01, 0.03], [-0.04, 0.01, 0.03],
                          [0.0, 0.04, 0.05], [0.0, -0.04, 0.05]]])
    n_opp, n_same, n_four = (sdf_normals(sdf, x, h) for x in (opposing, same, four))
    assert torch.allclose(n_opp[0], torch.tensor([[1.0, 0, 0], [-1.0, 0, 0]]), atol=0.02)
    fc_opp = force_closure(opposing, n_opp, c).item()
    fc_same = force_closure(same, n_same, c).item()
    assert fc_opp < 1e-3                       # the two normals cancel, no torque about c
    assert fc_same == pytest.approx(4.0, abs=0.05)   # ‖n + n‖² = 4 (torques cancel)
    assert force_closure(four, n_four, c).item() < 1e-3
    # the hand's pad facing the face scores 0, facing away the maximum 2 per contact
    assert alignment(-n_opp, n_opp).item() == pytest.approx(0.0, abs=1e-6)
    assert alignment(n_opp, n_opp).item() == pytest.approx(4.0, abs=1e-6)


def test_penetration_of_a_link_inside_the_object_and_outside(stores):
    sh, kin = _hand(stores, "gen_four_finger")
    obj = _box(stores)
    sdf = obj.sdf()
    geom = hand_geometry(kin, sh.arrays)
    tip = list(kin.spec.token_links).index("finger1_tip")
    q = geom.q_open[None]
    T0 = kin.link_poses(q)[0, tip]
    root = torch.eye(4).repeat(3, 1, 1)
    root[0, :3, 3] = torch.tensor([0.0, 0.0, 0.04]) - T0[:3, 3]    # fingertip at the centre
    root[1, :3, 3] = root[0, :3, 3] + torch.tensor([0.0, 0.0, 0.5])   # 50 cm above
    root[2, :3, 3] = torch.tensor([0.0, 0.0, 0.04]) - T0[:3, 3] + torch.tensor([0.0, 0.03, 0])
    poses = kin.link_poses(q.expand(3, -1), root)
    brute = penetration(sdf(link_points(poses, geom.pen_link, geom.pen_points)))
    culled = row_penetration(poses, geom, sdf, margin=2 * sdf.spacing)
    assert brute[0] > 0.05 and brute[1] == 0.0
    torch.testing.assert_close(culled, brute, atol=1e-6, rtol=1e-5)
    # the fingertip (radius ~1 cm) 3 cm from the centre of a 4 cm half-width cube: still inside
    assert culled[2] > 0
    # coarse lookups (contact proposals, culling) stay within one grid spacing of the field
    gen = torch.Generator().manual_seed(0)
    p = torch.tensor(obj.attrs["centroid"]) + 0.05 * torch.randn(2000, 3, generator=gen)
    assert (coarse_sdf(sdf, p) - sdf(p)).abs().max() < sdf.spacing


def test_self_penetration_zero_open_positive_in_a_fist(stores):
    sh, kin = _hand(stores, "gen_four_finger")
    geom = hand_geometry(kin, sh.arrays)
    q = torch.stack([geom.q_open, geom.q_closed])       # the fist folds the thumb over fingers
    centres = link_points(kin.link_poses(q), geom.sphere_link, geom.sphere_centres)
    spen = self_penetration(centres, geom.sphere_radii, geom.sphere_pairs)
    assert spen[0] == 0.0 and spen[1] > 0.01
    # no pair is on one link or on a parent–child pair of links
    parent = sh.arrays["token_parent"]
    a, b = geom.sphere_link[geom.sphere_pairs].T.numpy()
    assert np.all(a != b) and not np.any(parent[a] == b) and not np.any(parent[b] == a)


def test_joint_limit_hinge():
    lo, hi = torch.tensor([-1.0, 0.0]), torch.tensor([1.0, 0.04])
    q = torch.tensor([[0.5, 0.02], [1.1, 0.02], [-1.2, 0.05]])
    torch.testing.assert_close(joint_limits(q, lo, hi), torch.tensor([0.0, 0.1, 0.21]))


# --------------------------------------------------------------------------- point sets


def test_point_sets_follow_the_generators_geometry(stores):
    """gen_four_finger: palm frame +z along the fingers, +y the palm normal; flexion curls the
    three fingers towards +y. The jaw gripper's jaws close along ±x."""
    sh, kin = _hand(stores, "gen_four_finger")
    g = hand_geometry(kin, sh.arrays)
    names = kin.spec.token_links
    assert names[g.palm] == "palm"
    assert sorted(names[i] for i in g.fingertips) == ["finger0_tip", "finger1_tip",
                                                      "finger2_tip", "thumb_tip"]
    assert g.n_fingers == 4
    pn = g.palm_normal.numpy()
    assert pn[1] > 0.5 and pn[2] > 0.2         # between the palm normal and the fingers
    # finger (not thumb) candidates face the palm side at the open pose (straight fingers)
    T = kin.link_poses(g.q_open[None])[0]
    link = g.contact_link.numpy()
    fingers = np.array([names[l].startswith("finger") for l in link])
    n_world = torch.einsum("cij,cj->ci", T[g.contact_link, :3, :3], g.contact_normals).numpy()
    assert n_world[fingers, 1].mean() > 0.5
    # more candidates on distal links, none on links that do not close
    count = {names[l]: int((link == l).sum()) for l in range(len(names))}
    assert count["finger1_link1"] < count["finger1_link3"] <= count["finger1_tip"]
    assert all(g.contact_finger[link == g.palm] == -1)
    # penetration rows hold exactly the penetration points
    assert int(g.pen_row_valid.sum()) == len(g.pen_link)

    sh, kin = _hand(stores, "gen_parallel_jaw")
    g = hand_geometry(kin, sh.arrays)
    T = kin.link_poses(g.q_open[None])[0]
    names = kin.spec.token_links
    for jaw, side in (("finger0_link1", 1.0), ("finger1_link1", -1.0)):   # jaw 0 sits at −x
        m = g.contact_link == names.index(jaw)
        n = (T[g.contact_link[m], :3, :3] @ g.contact_normals[m, :, None])[..., 0]
        assert (n[:, 0] * side).mean() > 0.8   # the inner pad faces the other jaw


def test_hand_geometry_rejects_arrays_of_another_hand(stores):
    sh, _ = _hand(stores, "gen_parallel_jaw")
    _, kin = _hand(stores, "gen_four_finger")
    with pytest.raises(InputError, match="token links"):
        hand_geometry(kin, sh.arrays)


# --------------------------------------------------------------------------- synthesis


def _check_result(r, kin: HandKinematics, n: int) -> None:
    assert r.root_pose.shape == (n, 4, 4) and r.root_pose.dtype == np.float64
    assert r.q.shape == (n, kin.spec.n_joints) and r.q.dtype == np.float32
    R = r.root_pose[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.tile(np.eye(3), (n, 1, 1)),
                               atol=1e-5)
    assert np.all(np.linalg.det(R) > 0)
    lo, hi = kin.lower.numpy(), kin.upper.numpy()
    assert np.all(r.q >= lo - 1e-5) and np.all(r.q <= hi + 1e-5)
    # mimic joints follow their leaders
    np.testing.assert_allclose(kin.apply_mimic(torch.as_tensor(r.q)).numpy(), r.q, atol=1e-6)
    for e in (r.energy, r.init_energy):
        assert set(e) >= {"fc", "dis", "pen", "spen", "joints", "total"}
        assert all(v.shape == (n,) and np.isfinite(v).all() for v in e.values())


def test_synthesis_brings_the_fingers_onto_the_surface(stores):
    sh, kin = _hand(stores, "gen_four_finger")
    done: list[int] = []
    r = synthesize(kin, sh, _box(stores), 16, FAST, seed=0, progress=done.append)
    _check_result(r, kin, 16)
    assert done == [8, 16] and np.all(r.seed_index == -1)
    e, e0 = r.energy, r.init_energy
    assert np.median(e["dis"]) < 0.25 * np.median(e0["dis"])
    assert np.median(e["dis"]) < 0.03                       # m, summed over the 4 contacts
    assert np.median(e["pen"]) < 1e-3                       # m, summed over the hand
    assert np.median(e["fc"]) < np.median(e0["fc"])
    assert np.median(e["total"]) < 0.25 * np.median(e0["total"])
    assert r.contact_index.shape == (16, 4)                 # one contact per finger


def test_synthesis_is_deterministic_for_a_seed(stores):
    sh, kin = _hand(stores, "gen_parallel_jaw")
    cfg = dataclasses.replace(FAST, n_steps=10, batch_size=2)     # 2 batches, short
    a = synthesize(kin, sh, _box(stores), 4, cfg, seed=3)
    b = synthesize(kin, sh, _box(stores), 4, cfg, seed=3)
    c = synthesize(kin, sh, _box(stores), 4, cfg, seed=4)
    np.testing.assert_array_equal(a.root_pose, b.root_pose)
    np.testing.assert_array_equal(a.q, b.q)
    for k in a.energy:
        np.testing.assert_array_equal(a.energy[k], b.energy[k])
    assert not np.allclose(a.root_pose, c.root_pose)


def test_starts_per_grasp_keeps_the_lowest_energy_of_the_same_starts(stores):
    """k starts per grasp = the same n·k starts as a plain run of n·k grasps (one generator,
    same batches), of which the n lowest-energy ones are returned, in their order."""
    sh, kin = _hand(stores, "gen_parallel_jaw")
    cfg = dataclasses.replace(FAST, n_steps=10, batch_size=4)
    plain = synthesize(kin, sh, _box(stores), 12, cfg, seed=5)
    done: list[int] = []
    best = synthesize(kin, sh, _box(stores), 4, dataclasses.replace(cfg, starts_per_grasp=3),
                      seed=5, progress=done.append)
    _check_result(best, kin, 4)
    assert done == [1, 2, 4]                       # kept-grasp equivalents after each batch
    keep = np.sort(np.argsort(plain.energy["total"], kind="stable")[:4])
    np.testing.assert_array_equal(best.root_pose, plain.root_pose[keep])
    np.testing.assert_array_equal(best.q, plain.q[keep])
    np.testing.assert_array_equal(best.contact_index, plain.contact_index[keep])
    for k in plain.energy:
        np.testing.assert_array_equal(best.energy[k], plain.energy[k][keep])
        np.testing.assert_array_equal(best.init_energy[k], plain.init_energy[k][keep])
    assert best.energy["total"].max() <= np.sort(plain.energy["total"])[3]
    one = synthesize(kin, sh, _box(stores), 12, dataclasses.replace(cfg, starts_per_grasp=1),
                     seed=5)
    np.testing.assert_array_equal(one.root_pose, plain.root_pose)   # 1 = the plain run
    with pytest.raises(InputError, match="starts_per_grasp"):
        synthesize(kin, sh, _box(stores), 4, dataclasses.replace(cfg, starts_per_grasp=0))


def test_synthesis_on_a_hand_never_seen(stores):
    sh, kin = _hand(stores, "unseen_hand")
    assert kin.spec.n_joints == 15          # 2 fingers × (abduction + 4 flexion), thumb 1 + 4
    r = synthesize(kin, sh, _box(stores), 8, FAST, seed=1)
    _check_result(r, kin, 8)
    assert r.contact_index.shape == (8, 3)
    assert np.median(r.energy["dis"]) < 0.25 * np.median(r.init_energy["dis"])
    assert np.median(r.energy["pen"]) < 1e-3


def test_synthesis_on_the_shared_allegro(stores, shared_hand, tmp_path):
    rec = compute_hand_record(load_hand(shared_hand("allegro")), n_points=256, seed=0)
    write_hands([rec], tmp_path / "h.zarr", tmp_path / "h.parquet", project_root=tmp_path)
    sh = read_hand(tmp_path / "h.zarr", "allegro")
    kin = HandKinematics(sh.kinematic_spec())
    g = hand_geometry(kin, sh.arrays)
    assert kin.spec.token_links[g.palm] == "base_link" and g.n_fingers == 4
    r = synthesize(kin, sh, _box(stores), 8, FAST, seed=0)
    _check_result(r, kin, 8)
    assert np.median(r.energy["dis"]) < 0.25 * np.median(r.init_energy["dis"])
    assert np.median(r.energy["pen"]) < 1e-3


def test_augment_from_seeds(stores):
    sh, kin = _hand(stores, "gen_four_finger")
    obj = _box(stores)
    seeds = synthesize(kin, sh, obj, 4, FAST, seed=0)
    r = augment_from_seeds(kin, sh, obj, seeds.root_pose, seeds.q, 3, FAST, seed=5)
    _check_result(r, kin, 12)
    np.testing.assert_array_equal(r.seed_index, np.repeat(np.arange(4), 3))
    # perturbed: every copy differs from its seed, and copies of one seed differ
    moved = np.linalg.norm(r.root_pose[:, :3, 3] - seeds.root_pose[r.seed_index, :3, 3], axis=1)
    assert np.all(moved > 1e-4)
    assert not np.allclose(r.q[0], r.q[1])
    # re-optimised: the energy the perturbation raised (mostly penetration) falls again
    assert np.median(r.energy["total"]) < 0.5 * np.median(r.init_energy["total"])
    assert np.median(r.init_energy["pen"]) > 1e-3 > np.median(r.energy["pen"])
    assert np.median(r.energy["dis"]) < 0.05
    again = augment_from_seeds(kin, sh, obj, seeds.root_pose, seeds.q, 3, FAST, seed=5)
    np.testing.assert_array_equal(r.q, again.q)


def test_bad_input_is_an_input_error(stores):
    sh, kin = _hand(stores, "gen_parallel_jaw")
    obj = _box(stores)
    with pytest.raises(InputError):
        synthesize(kin, sh, obj, 0, FAST)
    with pytest.raises(InputError, match="seeds"):
        augment_from_seeds(kin, sh, obj, np.tile(np.eye(4), (2, 1, 1)), np.zeros((2, 5)), 2)
    with pytest.raises(InputError, match="contact_mode"):
        synthesize(kin, sh, obj, 1, dataclasses.replace(FAST, contact_mode="tips"))
    with pytest.raises(InputError, match="n_steps"):
        synthesize(kin, sh, obj, 1, dataclasses.replace(FAST, n_steps=0))
    with pytest.raises(InputError, match="object"):
        synthesize(kin, sh, obj.arrays, 1, FAST)
    # an ObjectTarget built once can be passed instead of the stored object
    t = stored_object_target(obj)
    assert len(synthesize(kin, sh, t, 2, dataclasses.replace(FAST, n_steps=5))) == 2


def test_grasp_terms_with_fixed_contacts_match_the_primitives(stores):
    sh, kin = _hand(stores, "gen_parallel_jaw")
    obj = _box(stores)
    r = synthesize(kin, sh, obj, 4, dataclasses.replace(FAST, n_steps=20), seed=2)
    t = stored_object_target(obj)
    geom = hand_geometry(kin, sh.arrays)
    q = torch.as_tensor(r.q)
    poses = kin.link_poses(q, torch.as_tensor(r.root_pose, dtype=torch.float32))
    c = torch.as_tensor(r.contact_index)
    terms = grasp_terms(poses, q, c, geom, t.sdf, centre=t.centre, normal_step=t.normal_step,
                        lower=kin.lower, upper=kin.upper, fc_force_min=FAST.fc_force_min)
    x = link_points(poses, geom.contact_link, geom.contact_points)
    x = torch.gather(x, 1, c[..., None].expand(-1, -1, 3))
    torch.testing.assert_close(terms["dis"], t.sdf(x).abs().sum(-1))
    n = sdf_normals(t.sdf, x, t.normal_step)
    torch.testing.assert_close(terms["fc"], force_closure(x, n, t.centre, FAST.fc_force_min))
    np.testing.assert_allclose(terms["dis"].numpy(), r.energy["dis"], rtol=1e-4, atol=1e-6)


def test_a_pair_result_survives_its_resume_part_exactly(tmp_path):
    """What a killed augment run resumes from is what the run had in memory: dtypes, shapes
    and values of every field, through a Parquet file."""
    import pyarrow.parquet as pq

    from pipeline.synthesis.optimize import SynthesisResult
    from pipeline.synthesis.pairs import PairResult, result_from_table, result_table

    rng = np.random.default_rng(0)
    res = SynthesisResult(rng.normal(size=(5, 4, 4)), rng.normal(size=(5, 7)).astype(np.float32),
                          {"total": rng.normal(size=5).astype(np.float32),
                           "pen": rng.normal(size=5).astype(np.float32)},
                          {"total": rng.normal(size=5).astype(np.float32)},
                          rng.integers(0, 100, size=(5, 4)), np.full(5, -1))
    pq.write_table(result_table(PairResult("h", "o", res, 1.25)), tmp_path / "p.parquet")
    back = result_from_table(pq.read_table(tmp_path / "p.parquet"))
    assert (back.hand, back.object_id, back.seconds) == ("h", "o", 1.25)
    for f in ("root_pose", "q", "contact_index", "seed_index"):
        a, b = getattr(res, f), getattr(back.result, f)
        assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b), f
    for d in ("energy", "init_energy"):
        a, b = getattr(res, d), getattr(back.result, d)
        assert a.keys() == b.keys()
        assert all(a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k]) for k in a)


def test_refine_lowers_the_energy_keeps_limits_and_zero_steps_is_the_input(stores):
    """Refinement (after a model's IK): started from the grasps as they are, each result is the
    lowest-energy state met — never above its start — and within the joint limits; 0 steps
    returns the input grasps bit for bit."""
    sh, kin = _hand(stores, "gen_four_finger")
    obj = _box(stores)
    start = synthesize(kin, sh, obj, 8, dataclasses.replace(FAST, n_steps=15), seed=5)
    root, q = start.root_pose, start.q
    zero = refine(kin, sh, obj, root, q, 0, FAST, seed=1)
    assert np.array_equal(zero.root_pose, root) and np.array_equal(zero.q, q)
    assert zero.q.dtype == q.dtype and np.array_equal(zero.seed_index, np.arange(8))
    res = refine(kin, sh, obj, root, q, 40, FAST, seed=1)
    e0, e1 = zero.energy["total"], res.energy["total"]
    assert np.all(e1 <= e0 + 1e-5) and np.mean(e1 < 0.9 * e0) >= 0.5
    np.testing.assert_allclose(res.init_energy["total"], e0, rtol=1e-5)
    lo, hi = kin.lower.numpy(), kin.upper.numpy()
    assert np.all(res.q >= lo - 1e-6) and np.all(res.q <= hi + 1e-6)
    # the same call twice → the same grasps
    again = refine(kin, sh, obj, root, q, 40, FAST, seed=1)
    assert np.array_equal(again.q, res.q) and np.array_equal(again.root_pose, res.root_pose)
    with pytest.raises(InputError):
        refine(kin, sh, obj, root, q, -1, FAST)
