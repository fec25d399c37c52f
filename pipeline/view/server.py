"""The viewer's viser glue: a viser server whose scene shows :mod:`pipeline.view.scene`'s nodes of
one grasp (or prior sample) at a time, and GUI controls to choose it.

Imported only by ``somo-data view`` (viser is the optional ``view`` extra). Scene frame = the
object frame, z up, metres. A node whose geometry arrays and look are those already drawn under
its name is moved, not sent again (stepping through one hand's grasps of one object with one
verdict sends only poses).
"""

from __future__ import annotations

import contextlib
import html
import io
import threading
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
import viser

from pipeline.geometry.rotations import matrix_to_quaternion
from pipeline.view.assets import Assets, HandAssets, PriorSamples
from pipeline.view.records import VERDICTS, GraspRecord, verdict
from pipeline.view.scene import (
    VERDICT_COLORS,
    MeshNode,
    Node,
    PointsNode,
    SceneOptions,
    SegmentsNode,
    grasp_nodes,
    node_bounds,
    prior_nodes,
)

ALL = "all"
DEFAULT_OPTIONS = SceneOptions()


def pose_wxyz_position(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(4, 4) pose → (wxyz (4,), position (3,)) as viser's handles take them."""
    q = matrix_to_quaternion(torch.as_tensor(T[:3, :3], dtype=torch.float64)[None])[0].numpy()
    return q, np.asarray(T[:3, 3], np.float64)


def _hex(c: tuple[float, float, float]) -> str:
    return "#" + "".join(f"{round(v * 255):02x}" for v in c)


class SceneView:
    """A viser server and the nodes it shows. ``handles``: scene path → viser handle of the
    nodes drawn now; ``nodes``: those nodes."""

    def __init__(self, *, host: str, port: int, title: str) -> None:
        with contextlib.redirect_stdout(io.StringIO()):   # viser's own banner: we print the URL
            self.server = viser.ViserServer(host=host, port=port, label=title, verbose=False)
        self.server.scene.set_up_direction("+z")
        self.server.gui.configure_theme(control_width="large", show_logo=False,
                                        show_share_button=False)
        self.handles: dict[str, Any] = {}
        self.nodes: dict[str, Node] = {}
        self._framed = False
        self.lock = threading.RLock()

    @property
    def url(self) -> str:
        host = self.server.get_host()
        return f"http://{'127.0.0.1' if host in ('0.0.0.0', '') else host}:" \
               f"{self.server.get_port()}"

    def draw(self, nodes: Sequence[Node]) -> None:
        """Show exactly ``nodes`` (remove the others); frame the camera on the first call."""
        with self.lock:
            keep = {n.name for n in nodes}
            for name in [k for k in self.handles if k not in keep]:
                self.handles.pop(name).remove()
                self.nodes.pop(name)
            for n in nodes:
                self._draw(n)
            if not self._framed and nodes:
                self.frame(node_bounds(list(nodes)))
                self._framed = True

    def _draw(self, n: Node) -> None:
        old = self.nodes.get(n.name)
        scene = self.server.scene
        if isinstance(n, MeshNode):
            wxyz, pos = pose_wxyz_position(n.pose)
            if isinstance(old, MeshNode) and old.vertices is n.vertices and \
                    old.faces is n.faces and old.color == n.color and old.opacity == n.opacity:
                h = self.handles[n.name]
                h.wxyz, h.position = wxyz, pos
            else:
                if n.name in self.handles:
                    self.handles.pop(n.name).remove()
                self.handles[n.name] = scene.add_mesh_simple(
                    n.name, n.vertices, n.faces, color=n.color,
                    opacity=None if n.opacity >= 1 else n.opacity,
                    side="front" if n.opacity >= 1 else "double", wxyz=wxyz, position=pos)
        else:
            if n.name in self.handles:
                self.handles.pop(n.name).remove()
            if isinstance(n, PointsNode):
                self.handles[n.name] = scene.add_point_cloud(
                    n.name, n.points, colors=n.color, point_size=n.size, point_shape="circle",
                    precision="float32")
            elif isinstance(n, SegmentsNode):
                self.handles[n.name] = scene.add_line_segments(
                    n.name, n.points, colors=n.color, thickness=0.0008)
        self.nodes[n.name] = n

    def frame(self, bounds: np.ndarray, *, clients: bool = False) -> None:
        """Point the camera at the centre of ``bounds`` (2, 3) from +x −y +z, at a distance
        that fits them: the initial camera (new pages, "reset view"), and with ``clients``
        every open page's too."""
        center = bounds.mean(axis=0)
        radius = max(float(np.linalg.norm(bounds[1] - bounds[0])) / 2, 0.02)
        d = np.array([1.0, -0.8, 0.7])
        eye = center + d / np.linalg.norm(d) * radius * 1.9
        cam = self.server.initial_camera
        cam.look_at, cam.position, cam.up = center, eye, (0.0, 0.0, 1.0)
        if clients:
            for c in self.server.get_clients().values():
                with c.atomic():          # position first: it drags look_at along
                    c.camera.position = eye
                    c.camera.look_at = center
                    c.camera.up_direction = (0.0, 0.0, 1.0)

    def frame_current(self) -> None:
        """Frame what is drawn now, on every open page."""
        with self.lock:
            if self.nodes:
                self.frame(node_bounds(list(self.nodes.values())), clients=True)

    def stop(self) -> None:
        with contextlib.redirect_stdout(io.StringIO()):
            self.server.stop()


def _legend() -> str:
    return " · ".join(f'<span style="color:{_hex(VERDICT_COLORS[v])}">■</span> {v}'
                      for v in VERDICTS)


class GraspViewer(SceneView):
    """The grasps of one file, one at a time, on their object.

    GUI: hand / object / stable / condition choices (those the file has), a slider and
    previous / next buttons over the grasps chosen, a button that frames the grasp, switches for
    the predicted links, contact points and settled pose, the object's opacity, and the grasp's
    numbers. The GUI's state is the server's: every open page shows the same grasp.
    ``chosen`` = the records the choices select, ``current`` the one shown.
    """

    def __init__(self, records: list[GraspRecord], assets: Assets, *, title: str,
                 options: SceneOptions = DEFAULT_OPTIONS, host: str = "127.0.0.1",
                 port: int = 8080, hand: str | None = None, object_id: str | None = None,
                 start: int = 0) -> None:
        super().__init__(host=host, port=port, title=title)
        self.records = records
        self.assets = assets
        self.options = options
        gui = self.server.gui
        gui.add_markdown(f"**{html.escape(title)}** — {len(records)} grasps")
        hands = sorted({r.hand for r in records})
        objects = sorted({r.object_id for r in records})
        conditions = list(dict.fromkeys(r.condition for r in records))
        self.hand = gui.add_dropdown("hand", [ALL, *hands],
                                     initial_value=hand if hand in hands else ALL)
        self.object = gui.add_dropdown("object", [ALL, *objects],
                                       initial_value=object_id if object_id in objects else ALL)
        tested = any(r.stable is not None for r in records)
        self.stable = gui.add_dropdown("stable", [ALL, "stable", "not stable"],
                                       disabled=not tested)
        self.condition = gui.add_dropdown("condition", [ALL, *conditions],
                                          disabled=len(conditions) < 2)
        self.slider = gui.add_slider("grasp", min=0, max=1, step=1, initial_value=0)
        prev_, next_ = gui.add_button("previous"), gui.add_button("next")
        gui.add_button("frame this grasp").on_click(lambda _: self.frame_current())
        self.show_pred = gui.add_checkbox(
            "predicted links", options.predicted,
            disabled=not any(r.link_pose_pred is not None for r in records))
        self.show_contacts = gui.add_checkbox("contact points", options.contacts)
        self.show_settled = gui.add_checkbox(
            "settled pose", options.settled,
            disabled=not any(r.q_settled is not None for r in records))
        self.object_opacity = gui.add_slider("object opacity", min=0.1, max=1.0, step=0.05,
                                             initial_value=options.object_opacity)
        self.info = gui.add_markdown("")
        gui.add_markdown(_legend())
        self.chosen: list[GraspRecord] = []
        self.current: GraspRecord | None = None

        def refilter(_: Any = None) -> None:
            self.choose()

        for h in (self.hand, self.object, self.stable, self.condition):
            h.on_update(refilter)
        self.slider.on_update(lambda _: self.show(int(self.slider.value)))
        for h in (self.show_pred, self.show_contacts, self.show_settled, self.object_opacity):
            h.on_update(lambda _: self.show(int(self.slider.value)))
        prev_.on_click(lambda _: self.step(-1))
        next_.on_click(lambda _: self.step(+1))
        self.choose(start)

    def choose(self, start: int = 0) -> None:
        """Apply the GUI's choices; show grasp ``start`` of those chosen."""
        want = {"stable": True, "not stable": False}.get(self.stable.value)
        self.chosen = [r for r in self.records
                       if self.hand.value in (ALL, r.hand)
                       and self.object.value in (ALL, r.object_id)
                       and (want is None or bool(r.stable) == want)
                       and self.condition.value in (ALL, r.condition)]
        n = len(self.chosen)
        start = min(max(start, 0), max(n - 1, 0))
        self.slider.max = max(n - 1, 1)
        self.slider.disabled = n < 2
        if int(self.slider.value) != start:
            self.slider.value = start         # its on_update shows it
        else:
            self.show(start)

    def step(self, delta: int) -> None:
        if self.chosen:
            self.slider.value = (int(self.slider.value) + delta) % len(self.chosen)

    def show(self, i: int) -> None:
        """Draw grasp ``i`` of :attr:`chosen` (nothing but a note when none is chosen)."""
        with self.lock:
            if not self.chosen:
                self.current = None
                self.draw([])
                self.info.content = "no grasp matches these choices"
                return
            rec = self.chosen[min(max(i, 0), len(self.chosen) - 1)]
            opts = SceneOptions(predicted=bool(self.show_pred.value),
                                contacts=bool(self.show_contacts.value),
                                settled=bool(self.show_settled.value),
                                object_opacity=float(self.object_opacity.value),
                                contact_tolerance=self.options.contact_tolerance,
                                penetration_tolerance=self.options.penetration_tolerance)
            nodes = grasp_nodes(rec, self.assets.hand(rec.hand), self.assets.object(rec.object_id),
                                opts)
            self.draw(nodes)
            self.current = rec
            self.info.content = grasp_summary(rec, i, len(self.chosen),
                                              self.options.penetration_tolerance)


def _mm(v: float | None) -> str:
    return "–" if v is None or not np.isfinite(v) else f"{v * 1e3:.1f} mm"


def grasp_summary(rec: GraspRecord, i: int, n: int, penetration_tolerance: float) -> str:
    """The numbers of a grasp as the GUI's markdown."""
    v = verdict(rec, penetration_tolerance)
    lines = [f"**{i + 1} / {n}** · row {rec.row} · `{rec.grasp_id}`",
             (f"{html.escape(rec.hand)} on {html.escape(rec.object_id)} · "
              f"{html.escape(rec.condition)}"),
             f'<span style="color:{_hex(VERDICT_COLORS[v])}">■</span> **{v}**']
    if rec.stable is not None:
        lines.append(f"displacement {_mm(rec.displacement)} · penetration {_mm(rec.penetration)}")
    if rec.ik_converged is not None:
        err = rec.ik_position_error_mean
        lines.append(f"IK {'converged' if rec.ik_converged else 'not converged'} · "
                     f"mean link error {'–' if err is None else f'{err:.1f} mm'}")
    return "  \n".join(lines)


class PriorViewer(SceneView):
    """A hand's prior samples, one at a time (a slider and previous / next buttons)."""

    def __init__(self, samples: PriorSamples, hand: HandAssets, *, title: str,
                 host: str = "127.0.0.1", port: int = 8080, start: int = 0) -> None:
        super().__init__(host=host, port=port, title=title)
        self.samples = samples
        self.hand_assets = hand
        gui = self.server.gui
        n = len(samples.poses)
        gui.add_markdown(f"**{html.escape(title)}** — {n} prior samples of "
                         f"{html.escape(hand.name)} (root at the origin)")
        self.slider = gui.add_slider("sample", min=0, max=max(n - 1, 1), step=1,
                                     initial_value=min(max(start, 0), n - 1),
                                     disabled=n < 2)
        prev_, next_ = gui.add_button("previous"), gui.add_button("next")
        gui.add_button("frame this sample").on_click(lambda _: self.frame_current())
        self.info = gui.add_markdown("")
        self.slider.on_update(lambda _: self.show(int(self.slider.value)))

        def step(d: int) -> None:
            self.slider.value = (int(self.slider.value) + d) % n

        prev_.on_click(lambda _: step(-1))
        next_.on_click(lambda _: step(+1))
        self.current = -1
        self.show(int(self.slider.value))

    def show(self, i: int) -> None:
        with self.lock:
            self.draw(prior_nodes(self.samples.poses[i], self.hand_assets))
            self.current = i
            q = self.samples.q[i]
            self.info.content = f"sample {i + 1} / {len(self.samples.poses)} · q = " + \
                ", ".join(f"{v:.2f}" for v in q[:12]) + (" …" if len(q) > 12 else "")
