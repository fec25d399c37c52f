"""The report's inline 3D scenes (``pipeline/report/scene3d.py``): a render pair as one GLB — read
back here from its glTF JSON and binary chunks, not through the writer — holds each mesh once,
places every link by the node transform it was given (object frame turned to glTF's y-up, the
failure shifted beside the success), keeps the page budget of faces, and carries the colours;
the page embeds it in a ``<model-viewer>`` with the vendored script inlined."""

from __future__ import annotations

import base64
import json
import re
import struct

import numpy as np
import pyarrow as pa
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from pipeline.report.page import Render, ReportInputs, build_page
from pipeline.report.scene3d import (
    HAND_FACES,
    OBJECT_FACES,
    VIEWER_JS,
    link_budgets,
    pair_glb,
)

Y_UP = np.array([[1.0, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]])


def read_glb(data: bytes) -> tuple[dict, bytes]:
    """(glTF JSON, binary chunk) of a GLB file (the Khronos container layout)."""
    magic, version, length = struct.unpack("<4sII", data[:12])
    assert magic == b"glTF" and version == 2 and length == len(data)
    n, kind = struct.unpack("<I4s", data[12:20])
    assert kind == b"JSON"
    gltf = json.loads(data[20:20 + n])
    m, kind = struct.unpack("<I4s", data[20 + n:28 + n])
    assert kind == b"BIN\0"
    return gltf, data[28 + n:28 + n + m]


def node_matrix(node: dict) -> np.ndarray:
    return np.array(node.get("matrix", np.eye(4).ravel(order="F").tolist())).reshape(4, 4).T


def accessor_count(gltf: dict, mesh: int, what: str) -> int:
    prim = gltf["meshes"][mesh]["primitives"][0]
    idx = prim["indices"] if what == "indices" else prim["attributes"][what]
    return gltf["accessors"][idx]["count"]


def poses(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    T[:, :3, 3] = rng.normal(scale=0.05, size=(n, 3))
    return T


@pytest.fixture()
def parts():
    obj = trimesh.creation.icosphere(subdivisions=6, radius=0.04)      # 81,920 faces
    links = [trimesh.creation.box((0.02, 0.01, 0.04)), None,
             trimesh.creation.cylinder(0.008, 0.03, sections=24),
             trimesh.creation.icosphere(subdivisions=5, radius=0.01)]    # 20,480 faces
    return obj, links


def test_a_pair_is_one_glb_with_shared_meshes_at_the_given_poses(parts):
    obj, links = parts
    success, failure = poses(4, 1), poses(4, 2)
    glb = pair_glb(obj, links, [success, failure], hand_color=(0.35, 0.72, 0.42, 1.0),
                   object_color=(0.85, 0.62, 0.38, 1.0))
    gltf, _ = read_glb(glb)
    with_geometry = [i for i, m in enumerate(links) if m is not None]
    # one mesh per part (object + links with geometry), two nodes each (the two grasps)
    assert len(gltf["meshes"]) == 1 + len(with_geometry)
    nodes = {n["name"]: n for n in gltf["nodes"] if "mesh" in n}
    assert len(nodes) == 2 * (1 + len(with_geometry))
    for g in (0, 1):
        assert nodes[f"g0_link{g}"]["mesh"] == nodes[f"g1_link{g}"]["mesh"]
    # the success in place (object frame → y-up), the failure shifted along +x only
    np.testing.assert_allclose(node_matrix(nodes["g0_object"]), Y_UP, atol=1e-12)
    shift = node_matrix(nodes["g1_object"]) @ np.linalg.inv(Y_UP)
    np.testing.assert_allclose(shift[:3, :3], np.eye(3), atol=1e-12)
    assert shift[0, 3] > 0 and shift[1, 3] == shift[2, 3] == 0
    for k, link in enumerate(with_geometry):
        np.testing.assert_allclose(node_matrix(nodes[f"g0_link{k}"]), Y_UP @ success[link],
                                   atol=1e-9)
        np.testing.assert_allclose(node_matrix(nodes[f"g1_link{k}"]),
                                   Y_UP @ shift @ failure[link], atol=1e-9)
    # side by side: the two grasps' boxes do not overlap along x
    def xs(poses_, sh):
        pts = [obj.vertices] + [links[i].vertices @ poses_[i][:3, :3].T + poses_[i][:3, 3]
                                for i in with_geometry]
        return np.concatenate(pts)[:, 0] + sh
    assert xs(success, 0).max() < xs(failure, shift[0, 3]).min()
    # the page's face budgets hold, light links keep every face
    obj_mesh = nodes["g0_object"]["mesh"]
    assert accessor_count(gltf, obj_mesh, "indices") // 3 <= OBJECT_FACES
    hand_faces = sum(accessor_count(gltf, nodes[f"g0_link{k}"]["mesh"], "indices") // 3
                     for k in range(len(with_geometry)))
    assert hand_faces <= HAND_FACES
    assert accessor_count(gltf, nodes["g0_link0"]["mesh"], "indices") // 3 == 12   # the box
    # colours: linear-RGB PBR factors of the sRGB colours
    mats = [gltf["materials"][gltf["meshes"][m]["primitives"][0]["material"]]
            for m in range(len(gltf["meshes"]))]
    factors = np.array([m["pbrMetallicRoughness"]["baseColorFactor"] for m in mats])
    for srgb in ([0.85, 0.62, 0.38], [0.35, 0.72, 0.42]):         # object, hand
        lin = ((np.array(srgb) + 0.055) / 1.055) ** 2.4
        # (trimesh stores the factor as 8-bit)
        assert (np.abs(factors - [*lin, 1.0]).max(axis=1) <= 0.5 / 255 + 1e-9).any(), factors
    assert len(glb) < 400_000


def test_a_missing_grasp_leaves_one_and_budgets_share_the_faces(parts):
    obj, links = parts
    gltf, _ = read_glb(pair_glb(obj, links, [None, poses(4, 3)], hand_color=(0.6, 0.6, 0.6),
                                object_color=(0.8, 0.6, 0.4)))
    names = {n["name"] for n in gltf["nodes"] if "mesh" in n}
    assert names == {"g1_object", "g1_link0", "g1_link1", "g1_link2"}
    np.testing.assert_allclose(node_matrix(next(n for n in gltf["nodes"]
                                                if n["name"] == "g1_object")), Y_UP)
    budgets = link_budgets(links, total=1000)
    assert budgets[1] == 0 and budgets[0] == 12 and budgets[2] == len(links[2].faces)
    assert budgets[3] == 1000 - 12 - len(links[2].faces)
    assert sum(link_budgets([trimesh.creation.icosphere(5)] * 3, total=900)) == 900
    with pytest.raises(ValueError):
        pair_glb(obj, links, [None, None], hand_color=(1, 1, 1), object_color=(1, 1, 1))


def test_the_page_embeds_each_scene_and_the_viewer_once(parts):
    obj, links = parts
    glb = pair_glb(obj, links, [poses(4, 1), None], hand_color=(0.6, 0.6, 0.6),
                   object_color=(0.8, 0.6, 0.4))
    rows = pa.table({"key": pa.array([], pa.string())})
    page = build_page(ReportInputs(title="t", rows=rows, main="m", scale={}, renders=[
        Render("h", "o", False, None, None, glb), Render("h", "p", True, None, None, None)]))
    srcs = re.findall(r'<model-viewer[^>]* src="data:model/gltf-binary;base64,([^"]+)"', page)
    assert len(srcs) == 1 and base64.b64decode(srcs[0]) == glb
    assert page.count(VIEWER_JS.read_text(encoding="utf-8")[:200]) == 1
    assert page.count("<script>") == 2                          # the viewer + the load check
    no_scene = build_page(ReportInputs(title="t", rows=rows, main="m", scale={}, renders=[
        Render("h", "p", True, None, None, None)]))
    assert "<model-viewer" not in no_scene and VIEWER_JS.read_text()[:200] not in no_scene
