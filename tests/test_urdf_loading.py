"""URDF loading at library level: the repairs the shipped hands need, the content the loader
tolerates, the errors it must raise (file + line), virtual-root and mimic handling, hand.yaml,
point sampling and the content hash.

Small URDFs are written to ``tmp_path``; the real hands come from ``../shared/assets/hands``
(skipped when ``../shared`` is absent). Expected values are computed here from the geometry
(analytic surfaces, sizes written into the test URDFs), not from the library.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh
from shared_assets import SHARED_HANDS, needs_shared

from pipeline.core.errors import (
    HandFolderError,
    MeshNotFoundError,
    SomoError,
    URDFError,
)
from pipeline.hands.folder import content_hash
from pipeline.hands.links import MeshCache, link_mesh
from pipeline.hands.mesh_paths import MeshResolver
from pipeline.hands.model import load_hand
from pipeline.hands.record import compute_hand_record
from pipeline.hands.urdf import origin_matrix, parse_urdf

HANDS = SHARED_HANDS

CMAP_HANDS = ["cmap_allegro", "cmap_barrett", "cmap_ezgripper", "cmap_robotiq_3finger",
              "cmap_shadowhand"]
VIRTUAL_LINKS = ["root", "basex", "basey", "rot_0", "rot_1", "rot_2"]

# Tessellation tolerances of the primitive meshes (points lie on flat facets, so slightly
# inside curved surfaces): icosphere (subdivisions 3) ≈ 0.45 %, 32-sided cylinder ≈ 0.48 %,
# capsule (16×16) ≈ 2.4 % of the radius.
SPHERE_TOL = 5e-3
CYL_TOL = 5e-3
CAPSULE_TOL = 3e-2


# --------------------------------------------------------------------------- URDF builders


def visual(geom: str, xyz: str = "0 0 0", rpy: str = "0 0 0", tag: str = "visual") -> str:
    return f'<{tag}><origin xyz="{xyz}" rpy="{rpy}"/><geometry>{geom}</geometry></{tag}>'


def box(size: str = "0.02 0.02 0.02") -> str:
    return f'<box size="{size}"/>'


def link(name: str, *shapes: str) -> str:
    return f'<link name="{name}">{"".join(shapes)}</link>'


def joint(name: str, parent: str, child: str, jtype: str = "revolute", axis: str = "0 0 1",
          xyz: str = "0 0 0.03", rpy: str = "0 0 0", limit: tuple[float, float] | None = (-1, 1),
          mimic: str = "") -> str:
    lim = ("" if limit is None or jtype in ("fixed", "continuous")
           else f'<limit lower="{limit[0]}" upper="{limit[1]}" effort="1" velocity="1"/>')
    ax = "" if jtype == "fixed" else f'<axis xyz="{axis}"/>'
    return (f'<joint name="{name}" type="{jtype}"><origin xyz="{xyz}" rpy="{rpy}"/>'
            f'<parent link="{parent}"/><child link="{child}"/>{ax}{lim}{mimic}</joint>')


def robot(*elements: str, name: str = "t", decl: str = '<?xml version="1.0"?>') -> str:
    """One element per line, so line numbers are easy to predict."""
    return decl + "\n" + f'<robot name="{name}">\n' + "\n".join(elements) + "\n</robot>\n"


def simple_elements() -> list[str]:
    """base (box) -j1-> l1 (cylinder) -j2-> l2 (sphere): 3 token links, 2 joints."""
    return [
        link("base", visual(box())),
        link("l1", visual('<cylinder radius="0.008" length="0.04"/>', xyz="0 0 0.02")),
        link("l2", visual('<sphere radius="0.009"/>', xyz="0 0 0.01")),
        joint("j1", "base", "l1"),
        joint("j2", "l1", "l2", axis="1 0 0"),
    ]


def write_hand_dir(folder: Path, text: str | bytes, urdf_name: str = "hand.urdf",
                   files: dict[str, str | bytes] | None = None) -> Path:
    """A hand folder with one URDF (+ extra files, relative paths); returns the folder."""
    folder.mkdir(parents=True, exist_ok=True)
    p = folder / urdf_name
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_bytes(text if isinstance(text, bytes) else text.encode())
    for rel, data in (files or {}).items():
        q = folder / rel
        q.parent.mkdir(parents=True, exist_ok=True)
        q.write_bytes(data if isinstance(data, bytes) else data.encode())
    return folder


def mesh_bytes(mesh: trimesh.Trimesh, ext: str) -> bytes:
    data = mesh.export(file_type=ext)  # trimesh.exchange.export
    return data if isinstance(data, bytes) else data.encode()


def box_mesh(extents=(0.01, 0.02, 0.03)) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=extents)


def line_of(text: str, needle: str, nth: int = 0) -> int:
    """1-based line of the nth line containing ``needle``."""
    hits = [i + 1 for i, l in enumerate(text.splitlines()) if needle in l]
    return hits[nth]


def to_local(points: np.ndarray, xyz, rpy) -> np.ndarray:
    """Link-frame points → the frame of a visual placed at (xyz, rpy)."""
    T = np.linalg.inv(origin_matrix(tuple(xyz), tuple(rpy)))
    return points @ T[:3, :3].T + T[:3, 3]


def rotate_to_local(normals: np.ndarray, rpy) -> np.ndarray:
    R = origin_matrix((0, 0, 0), tuple(rpy))[:3, :3]
    return normals @ R  # R^T n, row-wise


def any_warning(hand, *needles: str) -> bool:
    return any(all(n in w for n in needles) for w in hand.warnings)


# --------------------------------------------------------------------------- shipped defects


@needs_shared
@pytest.mark.parametrize("name", CMAP_HANDS)
def test_cmap_visual_without_geometry_is_skipped_with_warning(name):
    hand = load_hand(HANDS / name)
    for ln in VIRTUAL_LINKS:
        assert any_warning(hand, f"'{ln}'", "without <geometry>"), (ln, hand.warnings)
    spec = parse_urdf(hand.source.urdf_path)
    for ln in VIRTUAL_LINKS:
        assert spec.link_map[ln].visuals == ()
    assert hand.virtual_root is not None
    assert len(hand.virtual_root.joint_names) == 6


@needs_shared
@pytest.mark.parametrize("name, n_dof, n_joints, n_tokens", [
    ("cmap_allegro", 16, 16, 21),
    ("cmap_barrett", 4, 8, 10),
    ("cmap_ezgripper", 2, 4, 6),
    ("cmap_robotiq_3finger", 11, 11, 13),
    ("cmap_shadowhand", 24, 24, 25),
])
def test_cmap_hands_load_with_documented_counts(name, n_dof, n_joints, n_tokens):
    # counts from ../shared/reference/assets.md §1
    hand = load_hand(HANDS / name)
    assert (hand.n_dof, hand.n_joints, len(hand.token_links)) == (n_dof, n_joints, n_tokens)
    assert not set(hand.virtual_root.joint_names) & set(hand.joint_names)


@needs_shared
def test_shadowhand_stray_second_robot_close_is_cut_with_warning():
    hand = load_hand(HANDS / "cmap_shadowhand")
    assert any_warning(hand, "line 797", "</robot>"), hand.warnings
    assert hand.root_link == "forearm"


@needs_shared
def test_ezgripper_second_root_world_is_dropped_with_warning():
    hand = load_hand(HANDS / "cmap_ezgripper")
    assert any_warning(hand, "'world'", "'fixed'"), hand.warnings
    spec = parse_urdf(hand.source.urdf_path)
    assert "world" not in spec.link_map
    assert "fixed" not in spec.joint_map
    assert spec.root == "root"
    assert hand.root_link == "base_link"


@needs_shared
def test_shadowhand_meshes_relative_to_hand_folder_all_resolve():
    hand_dir = HANDS / "cmap_shadowhand"
    hand = load_hand(hand_dir)
    assert len(hand.token_links) == 25
    rec = compute_hand_record(hand, n_points=16)
    assert rec.link_points.shape == (25, 16, 6)
    link_map = hand.robot.link_map
    for name, r in zip(hand.token_links, rec.link_radius):
        kinds = {s.geometry.kind for s in link_map[name].visuals}
        if kinds == {"mesh"}:
            assert r > 1e-3, (name, r)
        else:  # thbase / thhub are 1 mm boxes (assets.md §2)
            assert kinds == {"box"} and r > 4e-4, (name, kinds, r)
    assert sum({s.geometry.kind for s in link_map[n].visuals} == {"mesh"}
               for n in hand.token_links) == 23
    # the forearm resolved its mesh file (meshes/ next to robots/, not under it)
    resolver = MeshResolver(hand_dir, hand.source.urdf_path)
    fn = link_map["forearm"].visuals[0].geometry.filename
    assert fn == "meshes/forearm.obj"
    assert resolver.resolve(fn) == (hand_dir / "meshes" / "forearm.obj").resolve()
    forearm = link_mesh(link_map["forearm"], MeshCache(resolver))
    direct = trimesh.load(hand_dir / "meshes" / "forearm.obj", force="mesh")
    assert len(forearm.faces) == len(direct.faces) > 12
    np.testing.assert_allclose(forearm.extents, direct.extents, rtol=1e-9)


# --------------------------------------------------------------------------- tolerated content


def primitive_hand(tmp_path: Path) -> tuple[Path, dict]:
    poses = {
        "base": ("0.01 -0.02 0.03", "0.3 -0.2 0.1"),
        "cyl": ("0.02 0.01 0.0", "0.5 0.0 -0.4"),
        "sph": ("-0.01 0.02 0.005", "0 0 0"),
        "cap": ("0.0 0.0 0.02", "0.0 1.2 0.3"),
    }
    geoms = {
        "base": box("0.04 0.02 0.01"),
        "cyl": '<cylinder radius="0.008" length="0.05"/>',
        "sph": '<sphere radius="0.012"/>',
        "cap": '<capsule radius="0.007" length="0.03"/>',
    }
    els = [link(n, visual(geoms[n], *poses[n])) for n in poses]
    els += [joint("j1", "base", "cyl"), joint("j2", "cyl", "sph", axis="0 1 0"),
            joint("j3", "sph", "cap", axis="1 0 0")]
    folder = write_hand_dir(tmp_path / "prim", robot(*els))
    return folder, {n: (tuple(map(float, x.split())), tuple(map(float, r.split())))
                    for n, (x, r) in poses.items()}


@pytest.fixture
def primitive_record(tmp_path):
    folder, poses = primitive_hand(tmp_path)
    hand = load_hand(folder)
    assert hand.token_links == ("base", "cyl", "sph", "cap")
    rec = compute_hand_record(hand, n_points=500, seed=3)
    return rec, poses


def _local(rec, poses, name):
    i = rec.hand.token_links.index(name)
    pts = rec.link_points[i, :, :3].astype(np.float64)
    nrm = rec.link_points[i, :, 3:].astype(np.float64)
    xyz, rpy = poses[name]
    return to_local(pts, xyz, rpy), rotate_to_local(nrm, rpy)


def test_normals_are_unit(primitive_record):
    rec, _ = primitive_record
    n = np.linalg.norm(rec.link_points[..., 3:], axis=-1)
    np.testing.assert_allclose(n, 1.0, atol=1e-5)


def test_sphere_points_on_surface_normals_outward(primitive_record):
    rec, poses = primitive_record
    p, n = _local(rec, poses, "sph")
    r = 0.012
    norm = np.linalg.norm(p, axis=1)
    assert norm.max() <= r * (1 + 1e-5)
    assert norm.min() >= r * (1 - SPHERE_TOL)
    assert (np.sum(n * p / norm[:, None], axis=1) > 0.99).all()


def test_box_points_on_faces_normals_outward(primitive_record):
    rec, poses = primitive_record
    p, n = _local(rec, poses, "base")
    half = np.array([0.02, 0.01, 0.005])
    assert (np.abs(p) <= half + 1e-6).all()
    face = np.argmax(np.abs(p) / half, axis=1)
    on_face = np.abs(np.abs(p[np.arange(len(p)), face]) - half[face])
    assert on_face.max() < 1e-6
    expect = np.zeros_like(n)
    expect[np.arange(len(p)), face] = np.sign(p[np.arange(len(p)), face])
    np.testing.assert_allclose(n, expect, atol=1e-5)
    assert len(set(face.tolist())) == 3  # every face pair is sampled


def test_cylinder_points_on_surface_normals_outward(primitive_record):
    rec, poses = primitive_record
    p, n = _local(rec, poses, "cyl")
    r, half_l = 0.008, 0.025
    rad = np.linalg.norm(p[:, :2], axis=1)
    cap = np.abs(np.abs(p[:, 2]) - half_l) < 1e-6
    side = ~cap
    assert cap.any() and side.any()
    assert (np.abs(p[:, 2]) <= half_l + 1e-6).all()
    assert (rad <= r * (1 + 1e-5)).all()
    assert rad[side].min() >= r * (1 - CYL_TOL)
    np.testing.assert_allclose(n[cap, 2], np.sign(p[cap, 2]), atol=1e-5)
    radial = p[side, :2] / rad[side, None]
    assert np.abs(n[side, 2]).max() < 1e-5
    assert (np.sum(n[side, :2] * radial, axis=1) > 0.99).all()


def test_capsule_points_on_surface_normals_outward(primitive_record):
    rec, poses = primitive_record
    p, n = _local(rec, poses, "cap")
    r, half_l = 0.007, 0.015  # URDF capsule: length between the sphere centres
    axis_pt = np.zeros_like(p)
    axis_pt[:, 2] = np.clip(p[:, 2], -half_l, half_l)
    d = p - axis_pt
    dist = np.linalg.norm(d, axis=1)
    assert dist.max() <= r * (1 + 1e-5)
    assert dist.min() >= r * (1 - CAPSULE_TOL)
    assert (np.sum(n * d / dist[:, None], axis=1) > 0.95).all()
    # the hemispherical ends are there: |z| reaches half_l + r (not a plain cylinder)
    assert half_l + 0.8 * r < np.abs(p[:, 2]).max() <= half_l + r * (1 + 1e-5)
    assert (np.abs(p[:, 2]) > half_l + 1e-6).sum() > 0.2 * len(p)


def test_mesh_scale_scales_the_link(tmp_path):
    stl = mesh_bytes(box_mesh((0.01, 0.02, 0.03)), "stl")
    m = 'meshes/b.stl'
    els = [
        link("a", visual(f'<mesh filename="{m}"/>')),
        link("b", visual(f'<mesh filename="{m}" scale="2 2 2"/>')),
        link("c", visual(f'<mesh filename="{m}" scale="1 2 3"/>')),
        link("d", visual(f'<mesh filename="{m}" scale="0.5"/>')),
        link("e", visual(f'<mesh filename="{m}"/>')),  # after the scaled uses of the same file
        joint("j1", "a", "b"), joint("j2", "b", "c"), joint("j3", "c", "d"), joint("j4", "d", "e"),
    ]
    folder = write_hand_dir(tmp_path / "sc", robot(*els), files={m: stl})
    rec = compute_hand_record(load_hand(folder), n_points=40)
    ext = dict(zip(rec.hand.token_links, rec.link_extent))
    rad = dict(zip(rec.hand.token_links, rec.link_radius))
    base_r = np.linalg.norm([0.005, 0.01, 0.015])
    np.testing.assert_allclose(rad["a"], base_r, rtol=1e-6)
    np.testing.assert_allclose(rad["b"], 2 * base_r, rtol=1e-6)
    np.testing.assert_allclose(rad["d"], 0.5 * base_r, rtol=1e-6)
    np.testing.assert_allclose(rad["e"], base_r, rtol=1e-6)
    np.testing.assert_allclose(ext["c"], [0.01, 0.04, 0.09], rtol=1e-6)
    np.testing.assert_allclose(ext["e"], [0.01, 0.02, 0.03], rtol=1e-6)


def test_several_visuals_per_link_are_united(tmp_path):
    els = [
        link("base",
             visual(box("0.02 0.02 0.02"), xyz="-0.05 0 0"),
             visual(box("0.02 0.02 0.02"), xyz="0.05 0 0"),
             visual('<sphere radius="0.01"/>', xyz="0 0 0.1")),
        # visual preferred over collision; collision used when there is no visual
        link("l1", visual(box("0.02 0.02 0.02")), visual(box("0.2 0.2 0.2"), tag="collision")),
        link("l2", visual(box("0.01 0.03 0.05"), tag="collision")),
        joint("j1", "base", "l1"), joint("j2", "l1", "l2"),
    ]
    folder = write_hand_dir(tmp_path / "multi", robot(*els))
    rec = compute_hand_record(load_hand(folder), n_points=300)
    i = rec.hand.token_links.index("base")
    np.testing.assert_allclose(rec.link_extent[i], [0.12, 0.02, 0.12], atol=1e-6)
    p = rec.link_points[i, :, :3].astype(np.float64)
    left = (np.abs(p - [-0.05, 0, 0]) <= 0.01 + 1e-6).all(axis=1)
    right = (np.abs(p - [0.05, 0, 0]) <= 0.01 + 1e-6).all(axis=1)
    sph = np.abs(np.linalg.norm(p - [0, 0, 0.1], axis=1) - 0.01) < 0.01 * SPHERE_TOL
    assert (left | right | sph).all()
    assert left.sum() > 30 and right.sum() > 30 and sph.sum() > 5
    ext = dict(zip(rec.hand.token_links, rec.link_extent))
    np.testing.assert_allclose(ext["l1"], [0.02, 0.02, 0.02], atol=1e-6)
    np.testing.assert_allclose(ext["l2"], [0.01, 0.03, 0.05], atol=1e-6)


@pytest.mark.parametrize("ext", ["obj", "stl", "glb", "dae"])
def test_mesh_formats_load(tmp_path, ext):
    extents = (0.01, 0.02, 0.03)
    fn = f"meshes/part.{ext}"
    els = [link("base", visual(box())), link("l1", visual(f'<mesh filename="{fn}"/>')),
           joint("j1", "base", "l1")]
    folder = write_hand_dir(tmp_path / ext, robot(*els),
                            files={fn: mesh_bytes(box_mesh(extents), ext)})
    rec = compute_hand_record(load_hand(folder), n_points=20)
    i = rec.hand.token_links.index("l1")
    np.testing.assert_allclose(rec.link_extent[i], extents, rtol=1e-5)
    p = rec.link_points[i, :, :3]
    assert (np.abs(p) <= np.array(extents) / 2 + 1e-6).all()


def test_transmission_and_gazebo_blocks_are_ignored(tmp_path):
    els = simple_elements() + [
        '<transmission name="tr1"><type>transmission_interface/SimpleTransmission</type>'
        '<joint name="j1"><hardwareInterface>EffortJointInterface</hardwareInterface></joint>'
        '<actuator name="m1"><mechanicalReduction>1</mechanicalReduction></actuator>'
        '</transmission>',
        '<gazebo reference="l1"><material>Gazebo/Grey</material><mu1>0.9</mu1></gazebo>',
        '<gazebo><plugin name="mimic" filename="libroboticsgroup_gazebo_mimic_joint_plugin.so">'
        '<joint>j1</joint><mimicJoint>j2</mimicJoint></plugin></gazebo>',
    ]
    hand = load_hand(write_hand_dir(tmp_path / "tg", robot(*els)))
    assert hand.joint_names == ("j1", "j2")
    assert hand.mimic == {}
    assert hand.token_links == ("base", "l1", "l2")
    rec = compute_hand_record(hand, n_points=10)
    assert rec.link_points.shape == (3, 10, 6)


def test_latin1_bytes_in_comment(tmp_path):
    text = robot(*simple_elements()).encode()
    text = text.replace(b'<robot name="t">',
                        b'<robot name="t">\n<!-- Gr\xfc\xdfe, caf\xe9, \xb5m -->', 1)
    hand = load_hand(write_hand_dir(tmp_path / "l1", text))
    assert hand.token_links == ("base", "l1", "l2")
    assert any_warning(hand, "non-UTF-8")


@pytest.mark.parametrize("decl", ['<?xml version="0.0"?>', "<?xml version='0.0' ?>",
                                  '<?xml version="0.0" encoding="utf-8"?>'])
def test_xml_declaration_version_0_0(tmp_path, decl):
    hand = load_hand(write_hand_dir(tmp_path / "x", robot(*simple_elements(), decl=decl)))
    assert hand.joint_names == ("j1", "j2")
    # line numbers still count the declaration line
    els = simple_elements()
    els[4] = els[4].replace('type="revolute"', 'type="bogus"')
    text = robot(*els, decl=decl)
    with pytest.raises(URDFError) as ei:
        load_hand(write_hand_dir(tmp_path / "y", text))
    assert ei.value.line == line_of(text, 'type="bogus"')


def test_package_uri_resolves_to_named_folder_inside_hand(tmp_path):
    fn = "package://my_hand_description/meshes/part.stl"
    els = [link("base", visual(box())), link("l1", visual(f'<mesh filename="{fn}"/>')),
           joint("j1", "base", "l1")]
    folder = write_hand_dir(
        tmp_path / "h", robot(*els), urdf_name="urdf/h.urdf",
        files={"my_hand_description/meshes/part.stl": mesh_bytes(box_mesh((0.01, 0.02, 0.03)), "stl"),
               # a decoy at the fallback place: the package folder must win
               "meshes/part.stl": mesh_bytes(box_mesh((0.05, 0.05, 0.05)), "stl")})
    hand = load_hand(folder)
    resolver = MeshResolver(folder, hand.source.urdf_path)
    assert resolver.resolve(fn).resolve() == \
        (folder / "my_hand_description/meshes/part.stl").resolve()
    rec = compute_hand_record(hand, n_points=10)
    np.testing.assert_allclose(rec.link_extent[1], [0.01, 0.02, 0.03], rtol=1e-5)


def test_package_uri_falls_back_to_meshes_under_hand_folder(tmp_path):
    fn = "package://not_here/meshes/part.stl"
    els = [link("base", visual(box())), link("l1", visual(f'<mesh filename="{fn}"/>')),
           joint("j1", "base", "l1")]
    folder = write_hand_dir(tmp_path / "h", robot(*els), urdf_name="urdf/h.urdf",
                            files={"meshes/part.stl": mesh_bytes(box_mesh((0.01, 0.02, 0.03)),
                                                                 "stl")})
    hand = load_hand(folder)
    resolver = MeshResolver(folder, hand.source.urdf_path)
    assert resolver.resolve(fn).resolve() == (folder / "meshes/part.stl").resolve()
    rec = compute_hand_record(hand, n_points=10)
    np.testing.assert_allclose(rec.link_extent[1], [0.01, 0.02, 0.03], rtol=1e-5)


# --------------------------------------------------------------------------- errors


def _load_error(tmp_path: Path, text: str, sample: bool = False) -> tuple[URDFError, Path]:
    folder = write_hand_dir(tmp_path / "bad", text, urdf_name="bad.urdf")
    with pytest.raises(URDFError) as ei:
        hand = load_hand(folder)
        if sample:
            compute_hand_record(hand, n_points=8)
    urdf = folder / "bad.urdf"
    assert str(urdf) in str(ei.value), str(ei.value)
    assert "\n" not in str(ei.value)
    return ei.value, urdf


def _assert_line(err: URDFError, urdf: Path, line: int) -> None:
    assert err.line == line, (err.line, line, str(err))
    assert f"{urdf}:{line}:" in str(err)


def test_error_malformed_xml_unclosed_tag(tmp_path):
    text = ('<?xml version="1.0"?>\n<robot name="t">\n'
            '  <link name="base">\n'
            '    <visual><geometry><box size="0.01 0.01 0.01"/></geometry>\n'  # line 4: unclosed
            '  </link>\n'                                                     # line 5: detected
            '</robot>\n')
    err, urdf = _load_error(tmp_path, text)
    assert "malformed XML" in str(err)
    _assert_line(err, urdf, 5)
    assert "visual line 4" in str(err)  # the parser's own pointer to the unclosed tag


def test_error_missing_mesh_lists_every_place_tried(tmp_path):
    text = robot(link("base", visual(box())),
                 link("l1", visual('<mesh filename="meshes/nope.stl"/>')),
                 joint("j1", "base", "l1"))
    folder = write_hand_dir(tmp_path / "mm", text, urdf_name="robots/mm.urdf")
    hand = load_hand(folder)
    with pytest.raises(MeshNotFoundError) as ei:
        compute_hand_record(hand, n_points=8)
    msg = str(ei.value)
    urdf = folder / "robots" / "mm.urdf"
    assert isinstance(ei.value, URDFError)
    assert str(urdf) in msg and "nope.stl" in msg
    for place in (folder / "robots" / "meshes" / "nope.stl", folder / "meshes" / "nope.stl"):
        assert str(place.resolve()) in msg, msg
    assert ei.value.line == line_of(text, "nope.stl")


def test_error_two_real_roots(tmp_path):
    els = [link("a", visual(box())), link("a1", visual(box())),
           link("b", visual(box())), link("b1", visual(box())),
           joint("ja", "a", "a1"), joint("jb", "b", "b1")]
    text = robot(*els)
    err, urdf = _load_error(tmp_path, text)
    assert "root" in str(err) and "'a'" in str(err) and "'b'" in str(err)
    _assert_line(err, urdf, line_of(text, '<link name="b">'))


def test_error_joint_loop(tmp_path):
    # base is the root; l1 and l2 only hang off each other
    els = [link("base", visual(box())), link("l1", visual(box())), link("l2", visual(box())),
           link("l3", visual(box())),
           joint("j0", "base", "l3"), joint("j1", "l1", "l2"), joint("j2", "l2", "l1")]
    text = robot(*els)
    err, urdf = _load_error(tmp_path, text)
    assert "loop" in str(err)
    assert err.line in (line_of(text, 'name="j1"'), line_of(text, 'name="j2"'))
    assert f"{urdf}:{err.line}:" in str(err)


def test_error_joint_loop_without_root(tmp_path):
    els = [link("l1", visual(box())), link("l2", visual(box())),
           joint("j1", "l1", "l2"), joint("j2", "l2", "l1")]
    err, _ = _load_error(tmp_path, robot(*els))
    assert "loop" in str(err)


def test_error_joint_names_unknown_link(tmp_path):
    els = simple_elements() + [joint("j3", "l2", "ghost")]
    text = robot(*els)
    err, urdf = _load_error(tmp_path, text)
    assert "'ghost'" in str(err)
    _assert_line(err, urdf, line_of(text, 'name="j3"'))


def test_error_mimic_unknown_leader(tmp_path):
    els = simple_elements()
    els[4] = joint("j2", "l1", "l2", mimic='<mimic joint="ghost" multiplier="1"/>')
    text = robot(*els)
    err, urdf = _load_error(tmp_path, text)
    assert "'ghost'" in str(err)
    _assert_line(err, urdf, line_of(text, 'name="j2"'))


def test_error_mimic_unknown_leader_reached_through_a_chain(tmp_path):
    # j2 mimics j3, and j3 (later in the file) mimics a joint that does not exist
    els = simple_elements() + [link("l3", visual(box()))]
    els[4] = joint("j2", "l1", "l2", mimic='<mimic joint="j3"/>')
    els.append(joint("j3", "l2", "l3", mimic='<mimic joint="ghost"/>'))
    text = robot(*els)
    err, urdf = _load_error(tmp_path, text)
    assert "'ghost'" in str(err)
    _assert_line(err, urdf, line_of(text, 'name="j3"'))


def test_error_limit_lower_above_upper(tmp_path):
    text = ('<?xml version="1.0"?>\n<robot name="t">\n'
            + link("base", visual(box())) + "\n" + link("l1", visual(box())) + "\n"
            + '<joint name="j1" type="revolute">\n'           # line 5
            + '  <parent link="base"/><child link="l1"/><axis xyz="0 0 1"/>\n'
            + '  <limit lower="1.0" upper="-1.0" effort="1" velocity="1"/>\n'  # line 7
            + '</joint>\n</robot>\n')
    err, urdf = _load_error(tmp_path, text)
    assert "'j1'" in str(err) and "lower" in str(err)
    _assert_line(err, urdf, 7)


_JOINT_TEXT = ('<?xml version="1.0"?>\n<robot name="t">\n'
               + link("base", visual(box())) + "\n"
               + '<link name="l1"><inertial><mass value="{mass}"/>'
               + '<inertia ixx="{ixx}" ixy="0" ixz="0" iyy="1e-6" iyz="0" izz="1e-6"/></inertial>'
               + visual(box()) + "</link>\n"
               + '<joint name="j1" type="revolute">\n'                        # line 5
               + '  <origin xyz="{xyz}" rpy="{rpy}"/>\n'                      # line 6
               + '  <parent link="base"/><child link="l1"/><axis xyz="{axis}"/>\n'  # line 7
               + '  <limit lower="{lower}" upper="1.0" effort="1" velocity="1"/>\n'  # line 8
               + '</joint>\n</robot>\n')
_GOOD = {"mass": "0.1", "ixx": "1e-6", "xyz": "0 0 0.01", "rpy": "0 0 0", "axis": "0 0 1",
         "lower": "-1.0"}


@pytest.mark.parametrize("field, value, line", [
    ("axis", "inf 0 1", 7), ("axis", "nan 0 1", 7), ("axis", "1e999 0 0", 7),
    ("axis", "0 0 0", 5), ("axis", "1e-320 0 0", 5),
    ("xyz", "0 nan 0", 6), ("rpy", "inf 0 0", 6), ("lower", "-inf", 8),
    ("mass", "nan", 4), ("ixx", "inf", 4)])
def test_error_non_finite_numbers_and_zero_axis(tmp_path, field, value, line):
    err, urdf = _load_error(tmp_path, _JOINT_TEXT.format(**{**_GOOD, field: value}))
    _assert_line(err, urdf, line)


def test_huge_axis_components_normalise_instead_of_overflowing(tmp_path):
    """|(1e200, 1e200, 0)| overflows to inf: the axis loaded as (0, 0, 0) / NaN, silently."""
    folder = write_hand_dir(tmp_path / "h", _JOINT_TEXT.format(**{**_GOOD, "axis": "1e200 1e200 0"}),
                            urdf_name="h.urdf")
    hand = load_hand(folder)
    j = next(j for j in hand.robot.joints if j.name == "j1")
    np.testing.assert_allclose(j.axis, [2 ** -0.5, 2 ** -0.5, 0.0], atol=1e-15)
    rec = compute_hand_record(hand, n_points=8)
    assert np.isfinite(rec.link_points).all()


def test_error_unknown_joint_type(tmp_path):
    els = simple_elements()
    els[3] = els[3].replace('type="revolute"', 'type="hinge"')
    text = robot(*els)
    err, urdf = _load_error(tmp_path, text)
    assert "'hinge'" in str(err)
    _assert_line(err, urdf, line_of(text, 'name="j1"'))


def test_error_revolute_without_limit(tmp_path):
    els = simple_elements()
    els[4] = joint("j2", "l1", "l2", limit=None)
    text = robot(*els)
    err, urdf = _load_error(tmp_path, text)
    assert "'j2'" in str(err) and "<limit>" in str(err)
    _assert_line(err, urdf, line_of(text, 'name="j2"'))


# --------------------------------------------------------------------------- virtual root


def virtual_elements(names, origins=None, rot_type="revolute") -> list[str]:
    """root → v1 … v5 → base via 6 joints: prismatic x, y, z then rotation x, y, z."""
    origins = origins or ["0 0 0"] * 6
    chain = ["vroot", "v1", "v2", "v3", "v4", "v5", "base"]
    axes = ["1 0 0", "0 1 0", "0 0 1"] * 2
    els = [link(n) for n in chain[:-1]]
    for k in range(6):
        jt = "prismatic" if k < 3 else rot_type
        lim = (-1.5, 1.5) if k < 3 else (-6.283185, 6.283185)
        els.append(joint(names[k], chain[k], chain[k + 1], jtype=jt, axis=axes[k],
                         xyz=origins[k], limit=lim))
    return els


NAME_SETS = [
    ["move_x", "move_y", "move_z", "rot_r", "rot_p", "rot_y"],
    ["virtual_joint_x", "virtual_joint_y", "virtual_joint_z", "virtual_joint_roll",
     "virtual_joint_pitch", "virtual_joint_yaw"],
    ["alpha", "beta", "gamma", "delta", "epsilon", "zeta"],
]


@pytest.mark.parametrize("names", NAME_SETS, ids=["cmap", "extended", "arbitrary"])
@pytest.mark.parametrize("rot_type", ["revolute", "continuous"])
def test_virtual_root_joints_removed_whatever_their_names(tmp_path, names, rot_type):
    els = virtual_elements(names, rot_type=rot_type) + simple_elements()
    hand = load_hand(write_hand_dir(tmp_path / "v", robot(*els)))
    assert hand.virtual_root is not None
    assert hand.virtual_root.joint_names == tuple(names)
    assert hand.root_link == "base"
    assert hand.joint_names == ("j1", "j2")
    assert hand.n_joints == 2 and hand.n_dof == 2
    assert "vroot" not in hand.robot.link_map
    assert hand.token_links == ("base", "l1", "l2")


@pytest.mark.parametrize("k", [0, 4])
def test_virtual_chain_with_offset_origin_is_not_virtual(tmp_path, k):
    origins = ["0 0 0"] * 6
    origins[k] = "0 0 0.1"
    els = virtual_elements(NAME_SETS[2], origins=origins) + simple_elements()
    hand = load_hand(write_hand_dir(tmp_path / "v", robot(*els)))
    assert hand.virtual_root is None
    assert hand.root_link == "vroot"
    assert hand.n_joints == 8
    assert set(NAME_SETS[2]) <= set(hand.joint_names)


# --------------------------------------------------------------------------- mimic


def test_mimic_chain_composed_to_independent_leader(tmp_path):
    els = simple_elements() + [link("l3", visual(box()))]
    els[4] = joint("j2", "l1", "l2", mimic='<mimic joint="j1" multiplier="2" offset="0.1"/>')
    # j3 (mimics j2) written before j2 (mimics j1): file order must not matter
    els.insert(4, joint("j3", "l2", "l3",
                        mimic='<mimic joint="j2" multiplier="-3" offset="0.2"/>'))
    hand = load_hand(write_hand_dir(tmp_path / "m", robot(*els)))
    # j3 = -3 (2 j1 + 0.1) + 0.2 = -6 j1 - 0.1
    assert hand.mimic["j2"][0] == "j1"
    assert hand.mimic["j2"][1:] == pytest.approx((2.0, 0.1))
    assert hand.mimic["j3"][0] == "j1"
    assert hand.mimic["j3"][1:] == pytest.approx((-6.0, -0.1))
    assert hand.dof_names == ("j1",)
    assert (hand.n_dof, hand.n_joints) == (1, 3)
    A, b = hand.mimic_matrix()
    q = A @ np.array([0.3]) + b
    np.testing.assert_allclose(q, [0.3, 0.7, -1.9])


def test_mimic_cycle_is_an_error(tmp_path):
    els = simple_elements() + [link("l3", visual(box()))]
    els[4] = joint("j2", "l1", "l2", mimic='<mimic joint="j3"/>')
    els.append(joint("j3", "l2", "l3", mimic='<mimic joint="j2"/>'))
    text = robot(*els)
    err, urdf = _load_error(tmp_path, text)
    assert "cycle" in str(err)
    assert err.line in (line_of(text, 'name="j2"'), line_of(text, 'name="j3"'))


# --------------------------------------------------------------------------- hand.yaml


def test_hand_yaml_exclude_links(tmp_path):
    folder = write_hand_dir(tmp_path / "h", robot(*simple_elements()),
                            files={"hand.yaml": "exclude_links: [l1]\n"})
    hand = load_hand(folder)
    assert hand.token_links == ("base", "l2")
    assert "l1" in hand.robot.link_map  # still there for kinematics
    assert hand.joint_names == ("j1", "j2")
    assert list(hand.token_parent) == [-1, 0]
    rec = compute_hand_record(hand, n_points=8)
    assert rec.link_points.shape == (2, 8, 6)


def test_hand_yaml_root_reroots(tmp_path):
    folder = write_hand_dir(tmp_path / "h", robot(*simple_elements()),
                            files={"hand.yaml": "root: l1\n"})
    hand = load_hand(folder)
    assert hand.root_link == "l1"
    assert hand.virtual_root is None
    assert hand.joint_names == ("j2",)
    assert hand.token_links == ("l1", "l2")
    assert "base" not in hand.robot.link_map


def test_hand_yaml_chooses_urdf(tmp_path):
    a = robot(*simple_elements(), name="a")
    b = robot(*(simple_elements()[:2] + [simple_elements()[3]]), name="b")
    folder = write_hand_dir(tmp_path / "h", a, urdf_name="a.urdf",
                            files={"b.urdf": b, "hand.yaml": "urdf: b.urdf\n"})
    hand = load_hand(folder)
    assert hand.source.urdf_path.name == "b.urdf"
    assert hand.robot.name == "b"
    assert hand.joint_names == ("j1",)
    assert not any_warning(hand, "several URDFs")


def test_hand_yaml_unknown_key_is_an_error(tmp_path):
    folder = write_hand_dir(tmp_path / "h", robot(*simple_elements()),
                            files={"hand.yaml": "exclude_link: [l1]\n"})
    with pytest.raises(HandFolderError) as ei:
        load_hand(folder)
    assert "exclude_link" in str(ei.value)
    assert str(folder / "hand.yaml") in str(ei.value)


def test_two_urdfs_without_hand_yaml_pick_first_sorted_and_warn(tmp_path):
    a = robot(*simple_elements(), name="a")
    b = robot(*(simple_elements()[:2] + [simple_elements()[3]]), name="b")
    folder = write_hand_dir(tmp_path / "h", b, urdf_name="b_right.urdf",
                            files={"a_left.urdf": a})
    hand = load_hand(folder)
    assert hand.source.urdf_path.name == "a_left.urdf"
    assert hand.robot.name == "a"
    assert any_warning(hand, "several URDFs", "b_right.urdf"), hand.warnings


# --------------------------------------------------------------------------- point sampling


K = 37


@pytest.fixture
def simple_hand_dir(tmp_path):
    return write_hand_dir(tmp_path / "s", robot(*simple_elements()))


def test_every_token_link_gets_k_points_with_unit_normals(simple_hand_dir):
    rec = compute_hand_record(load_hand(simple_hand_dir), n_points=K, seed=0)
    assert rec.link_points.shape == (3, K, 6)
    assert rec.link_points.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(rec.link_points[..., 3:], axis=-1), 1.0, atol=1e-5)
    assert np.isfinite(rec.link_points).all()


def test_same_seed_same_points_different_seed_different(simple_hand_dir):
    a = compute_hand_record(load_hand(simple_hand_dir), n_points=K, seed=5).link_points
    b = compute_hand_record(load_hand(simple_hand_dir), n_points=K, seed=5).link_points
    c = compute_hand_record(load_hand(simple_hand_dir), n_points=K, seed=6).link_points
    np.testing.assert_array_equal(a, b)
    for i in range(a.shape[0]):
        assert not np.allclose(a[i, :, :3], c[i, :, :3])


def test_adding_a_link_keeps_other_links_points(tmp_path):
    base = simple_elements()
    more = base[:2] + [link("extra", visual('<sphere radius="0.02"/>'))] + base[2:] + \
        [joint("jx", "base", "extra", axis="0 1 0")]
    ra = compute_hand_record(load_hand(write_hand_dir(tmp_path / "a", robot(*base))),
                             n_points=K, seed=1)
    rb = compute_hand_record(load_hand(write_hand_dir(tmp_path / "b", robot(*more))),
                             n_points=K, seed=1)
    assert set(rb.hand.token_links) == set(ra.hand.token_links) | {"extra"}
    for i, name in enumerate(ra.hand.token_links):
        np.testing.assert_array_equal(ra.link_points[i],
                                      rb.link_points[rb.hand.token_links.index(name)])


# --------------------------------------------------------------------------- content hash


def test_content_hash_tracks_every_file(tmp_path):
    stl = mesh_bytes(box_mesh(), "stl")
    els = [link("base", visual(box())), link("l1", visual('<mesh filename="meshes/p.stl"/>')),
           joint("j1", "base", "l1")]
    folder = write_hand_dir(tmp_path / "h", robot(*els), files={"meshes/p.stl": stl})
    h0 = content_hash(folder)
    assert load_hand(folder).content_hash == h0
    # unchanged: rewriting the same bytes, touching, loading, copying elsewhere
    (folder / "meshes/p.stl").write_bytes(stl)
    (folder / "hand.urdf").touch()
    compute_hand_record(load_hand(folder), n_points=4)
    assert content_hash(folder) == h0
    shutil.copytree(folder, tmp_path / "copy")
    assert content_hash(tmp_path / "copy") == h0
    seen = {h0}

    def changed() -> str:
        h = content_hash(folder)
        assert h not in seen
        seen.add(h)
        return h

    # a mesh byte
    data = bytearray(stl)
    data[-1] ^= 1
    (folder / "meshes/p.stl").write_bytes(bytes(data))
    changed()
    (folder / "meshes/p.stl").write_bytes(stl)
    assert content_hash(folder) == h0
    # the URDF
    (folder / "hand.urdf").write_text(robot(*els) + "<!-- note -->\n")
    changed()
    (folder / "hand.urdf").write_text(robot(*els))
    assert content_hash(folder) == h0
    # a new file (hand.yaml), a new empty file, a rename
    (folder / "hand.yaml").write_text("exclude_links: []\n")
    changed()
    (folder / "hand.yaml").unlink()
    (folder / "notes.txt").write_bytes(b"")
    changed()
    (folder / "notes.txt").rename(folder / "notes2.txt")
    changed()
    (folder / "notes2.txt").unlink()
    assert content_hash(folder) == h0


def test_load_errors_are_somo_errors(tmp_path):
    # every loader error derives from the one family the CLI reports
    assert issubclass(URDFError, SomoError) and issubclass(HandFolderError, SomoError)
    with pytest.raises(HandFolderError):
        load_hand(tmp_path / "does_not_exist")
    (tmp_path / "empty").mkdir()
    with pytest.raises(HandFolderError):
        load_hand(tmp_path / "empty")
