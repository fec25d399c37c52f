"""The report: one self-contained HTML page (images and 3D scenes embedded as data URIs, the one
script it runs inlined, nothing fetched: it opens without a server or a network) with the
paper-style tables, the plots and grasp renders — each render pair also as an interactive 3D
scene (a GLB in a ``<model-viewer>`` element, :mod:`pipeline.report.scene3d`).

Input is the evaluation's rows table (``pairs.parquet``: one row per hand × object | ``all`` ×
condition, :mod:`pipeline.evaluation.run`), the plots (PNG bytes) and the renders; every number
on the page comes from those rows.
"""

from __future__ import annotations

import base64
import html
import math
from dataclasses import dataclass, field

import pyarrow as pa

from pipeline.report.scene3d import viewer_script

PROTOCOL_NOTES = (
    "Simulator: pybullet (Bullet 3, p.DIRECT), not Isaac Gym (PhysX). The protocol is D(R,O)'s: "
    "gravity off, dt 1/100 s with 2 substeps, combined friction μ = 3 at every hand–object "
    "contact (Bullet multiplies the two bodies' coefficients, so each gets √3; PhysX averages), "
    "objects of density 500 kg/m³ from a CoACD decomposition, the grasp opened 25 % then "
    "squeezed 15 % towards geometry-derived closing directions, six 1 s pushes of 0.5 × mass "
    "at the COM, success = the COM within 2 cm of where the grasp phase left it.",
    "Differences: the hand root is a fixed base (Isaac holds six virtual joints with PD), "
    "pybullet position motors (gain 0.1, 1 N·m / 20 N) rather than Isaac's stiff PD, collision "
    "hulls capped at 64 vertices, closing directions from geometry rather than a per-hand "
    "table. Verdicts of marginal grasps are chaotic in any engine (README: Sensitivity).",
)


@dataclass
class Render:
    """A grasp pair to show: one successful and one failed grasp of a hand on an object
    (PNG bytes; None when there is none of that kind), and both as one 3D scene (GLB bytes,
    success left, failure right; None: no 3D view)."""

    hand: str
    object_id: str
    annotation_free: bool
    success: bytes | None
    failure: bytes | None
    scene: bytes | None = None


@dataclass
class ReportInputs:
    """What the page shows. ``rows``: the evaluation rows table; ``main``: the key of the main
    condition; ``scale``: label → value lines (hands, objects, grasps per pair, training steps,
    device); ``plots``: caption → PNG; ``loo``: leave-one-out rows (hand, success with the hand
    annotation-free, success supervised), or None."""

    title: str
    rows: pa.Table
    main: str
    scale: dict[str, str]
    plots: dict[str, bytes] = field(default_factory=dict)
    renders: list[Render] = field(default_factory=list)
    loo: list[dict] | None = None
    loo_note: str = ""
    card: dict | None = None              # the dataset card (pipeline/grasps/card.py)
    design: list[dict] | None = None      # the design study's table rows (schemas/design.py)
    design_note: str = ""


def _fmt(v, digits: int = 1) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "–"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return html.escape(str(v))


def _table(headers: list[str], body: list[list[str]], caption: str = "") -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in headers)
    rows = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in r) + "</tr>" for r in body)
    cap = f"<caption>{html.escape(caption)}</caption>" if caption else ""
    return f"<table>{cap}<thead><tr>{head}</tr></thead><tbody>{rows}</tbody></table>"


def _img(png: bytes, alt: str, cls: str = "") -> str:
    data = base64.b64encode(png).decode()
    return (f'<img class="{cls}" alt="{html.escape(alt)}" '
            f'src="data:image/png;base64,{data}">')


def _records(rows: pa.Table, **match) -> list[dict]:
    out = []
    for r in rows.to_pylist():
        if all(r[k] == v for k, v in match.items()):
            out.append(r)
    return out


def _hand_name(r: dict) -> str:
    return html.escape(r["hand"]) + (' <span class="free">annotation-free</span>'
                                     if r["annotation_free"] else "")


def main_table(rows: pa.Table, main: str) -> str:
    """Table 2 / 4 of the paper: per hand Suc., Div., Eff., PF, DF, … of the main condition,
    with the synthesis baseline and the no-prior ablation where they ran."""
    synth = {r["hand"]: r for r in _records(rows, key="synthesis", object="all")}
    noprior = {r["hand"]: r for r in _records(rows, condition="no-prior", object="all")}
    body = []
    for r in _records(rows, key=main, object="all"):
        s, npr = synth.get(r["hand"]), noprior.get(r["hand"])
        body.append([
            _hand_name(r), _fmt(r["success_rate"]), _fmt(r["diversity"], 3),
            _fmt(r["seconds_per_grasp"], 3), _fmt(r.get("cpu_seconds_per_grasp"), 3),
            str(r["pf"]), str(r["df"]), _fmt(r["pf_share"]),
            _fmt(r["penetration_mean_mm"]), _fmt(r["ik_error_mm"], 2), _fmt(r["ik_error_deg"]),
            _fmt(s["success_rate"]) if s else "–", _fmt(s["seconds_per_grasp"], 3) if s else "–",
            _fmt(s.get("cpu_seconds_per_grasp"), 3) if s else "–",
            _fmt(npr["success_rate"]) if npr else "–"])
    return _table(["hand", "Suc. %", "Div. rad", "Eff. s/grasp", "CPU-s/grasp", "PF", "DF",
                   "PF/(PF+DF) %", "penetration mm", "IK error mm", "IK error °",
                   "synthesis Suc. %", "synthesis s/grasp", "synthesis CPU-s/grasp",
                   "no-prior Suc. %"], body,
                  "Per hand, held-out objects (SOMO Table 2 / Table 4; Fig. 4's ablation). "
                  "Eff. = wall-clock seconds of the generator's whole run on the evaluation's "
                  "cores per grasp, the same for the model and the synthesis baseline; CPU-s "
                  "= CPU time of all its threads and workers per grasp")


def sweep_table(rows: pa.Table) -> str:
    """Table 3b: success per hand against the guidance scale (full clouds, main model)."""
    recs = [r for r in rows.to_pylist() if r["object"] == "all" and r["partial_view"] < 0
            and r["condition"] in ("full", "guidance")]
    scales = sorted({r["guidance"] for r in recs})
    hands = list(dict.fromkeys(r["hand"] for r in recs))
    body = []
    for h in hands:
        by = {r["guidance"]: r for r in recs if r["hand"] == h}
        first = by[scales[0]] if scales[0] in by else next(iter(by.values()))
        body.append([_hand_name(first)] + [_fmt(by[s]["success_rate"]) if s in by else "–"
                                           for s in scales])
    return _table(["hand"] + [f"s = {s:g}" for s in scales], body,
                  "Success % against the guidance scale (SOMO Table 3b)")


def partial_table(rows: pa.Table, main: str) -> str:
    """Table 5: full vs one-side partial clouds."""
    full = {r["hand"]: r for r in _records(rows, key=main, object="all")}
    part = {r["hand"]: r for r in _records(rows, condition="partial", object="all")}
    body = [[_hand_name(r), _fmt(r["success_rate"]),
             _fmt(part[h]["success_rate"]) if h in part else "–"]
            for h, r in full.items()]
    return _table(["hand", "full cloud Suc. %", "one-side 50 % partial Suc. %"], body,
                  "Full vs partial object clouds (SOMO Table 5)")


def pair_table(rows: pa.Table, main: str) -> str:
    """Per (hand, object) figures of the main condition."""
    body = [[_hand_name(r), html.escape(r["object"]), str(r["n"]), _fmt(r["success_rate"]),
             _fmt(r["diversity"], 3), str(r["pf"]), str(r["df"]), _fmt(r["ik_error_mm"], 2)]
            for r in _records(rows, key=main) if r["object"] != "all"]
    return _table(["hand", "object", "grasps", "Suc. %", "Div. rad", "PF", "DF",
                   "IK error mm"], body, "Per hand × held-out object")


def loo_table(loo: list[dict]) -> str:
    """Fig. 4: each hand withheld in turn (annotation-free) vs supervised."""
    body = [[html.escape(r["hand"]), _fmt(r.get("free")), _fmt(r.get("supervised"))]
            for r in loo]
    return _table(["hand", "annotation-free Suc. %", "supervised Suc. %"], body,
                  "Leave-one-out: each hand trained without its grasps (SOMO Fig. 4)")


def card_table(card: dict) -> str:
    """The dataset card per hand: tested, stable, yield, Div., and the growth's share."""
    body = []
    for h, v in card["hands"].items():
        s, g = v["synthesised"], v["grown"]
        body.append([html.escape(h), str(v["grasps"]), str(v["stable"]), _fmt(v["yield_pct"]),
                     _fmt(v["diversity_rad"], 3), f"{s['stable']} / {s['grasps']}",
                     _fmt(s["yield_pct"]), f"{g['stable']} / {g['grasps']}",
                     _fmt(g["yield_pct"]), str(len(v["objects"]))])
    cpu = card.get("stable_per_cpu_minute")
    note = (f"{card['grasps']} grasps tested, {card['stable']} stable ({_fmt(card['yield_pct'])} "
            f"%), {html.escape(str(card.get('simulator')))}, protocol "
            f"{html.escape(str(card.get('protocol_hash')))}"
            + (f"; {cpu} stable grasps per CPU-minute of synthesis + test" if cpu else ""))
    return _table(["hand", "tested", "stable", "yield %", "Div. rad", "synthesised stable",
                   "yield %", "grown stable", "yield %", "objects"], body,
                  "Dataset card (artifacts/filter/card.json): " + note)


def design_table(rows: list[dict]) -> str:
    """SOMO Table I: the base hand and its variants, each trained through the prior path only,
    on the held-out objects."""
    body = [[html.escape(r["variant"]), html.escape(r["edit"]), str(r["dof"]), str(r["links"]),
             str(r["n"]), _fmt(r["success_rate"]), _fmt(r["diversity"], 3), str(r["pf"]),
             str(r["df"]), "–" if r["edit"] == "base" else f"{r['success_vs_base']:+.1f}"]
            for r in rows]
    return _table(["hand", "edit", "DOF", "links", "grasps", "Suc. %", "Div. rad", "PF", "DF",
                   "Suc. vs base (pp)"], body,
                  "Hand-design study: variants trained without grasp annotations, prior path "
                  "only (SOMO Appendix C, Table I)")


STYLE = """
body { font-family: system-ui, -apple-system, Segoe UI, Helvetica, Arial, sans-serif;
       margin: 2rem auto; max-width: 1180px; color: #1f2328; padding: 0 1rem; }
h1 { font-size: 1.6rem; margin-bottom: .2rem; } h2 { font-size: 1.15rem; margin-top: 2rem;
border-bottom: 1px solid #d0d7de; padding-bottom: .3rem; }
.scale { color: #57606a; font-size: .92rem; } .scale b { color: #1f2328; }
table { border-collapse: collapse; margin: .8rem 0; font-size: .86rem; }
caption { text-align: left; font-weight: 600; padding-bottom: .4rem; }
th, td { border: 1px solid #d0d7de; padding: .3rem .55rem; text-align: right; }
th:first-child, td:first-child { text-align: left; } th { background: #f6f8fa; }
.free { background: #dff3e2; color: #1a7f37; border-radius: 4px; padding: 0 .35rem;
        font-size: .75rem; }
.plots img { max-width: 560px; margin-right: 1rem; vertical-align: top; }
.renders { display: flex; flex-wrap: wrap; gap: 1rem; }
.render { border: 1px solid #d0d7de; border-radius: 6px; padding: .5rem; }
.render.free-hand { border-color: #4caf50; background: #f3fbf4; }
.render img { width: 240px; height: 240px; display: inline-block; }
.render p { margin: .2rem 0; font-size: .82rem; } .notes { font-size: .86rem; color: #57606a; }
.render model-viewer { display: block; width: 484px; height: 260px; background: #f6f8fa;
                       border-radius: 4px; margin-top: .3rem; }
.render .hint { color: #57606a; font-size: .75rem; }
"""

CHECK_SCRIPT = """
window.addEventListener('load', function () {
  var imgs = document.images, ok = 0;
  for (var i = 0; i < imgs.length; i++) { if (imgs[i].complete && imgs[i].naturalWidth > 0) ok++; }
  document.body.setAttribute('data-images-loaded', ok + '/' + imgs.length);
});
(function () {
  var scenes = document.querySelectorAll('model-viewer');
  function count() {
    var ok = 0;
    for (var i = 0; i < scenes.length; i++) { if (scenes[i].loaded) ok++; }
    document.body.setAttribute('data-scenes-loaded', ok + '/' + scenes.length);
  }
  for (var i = 0; i < scenes.length; i++) {
    scenes[i].addEventListener('load', count);
    scenes[i].addEventListener('error', function (e) {
      document.body.setAttribute('data-scene-error', JSON.stringify(e.detail || {}));
    });
  }
  count();
})();
"""


def _scene(glb: bytes, alt: str) -> str:
    data = base64.b64encode(glb).decode()
    return (f'<model-viewer alt="{html.escape(alt)}" src="data:model/gltf-binary;base64,{data}" '
            'camera-controls interaction-prompt="none" loading="eager" shadow-intensity="0.5" '
            'camera-orbit="-35deg 65deg auto"></model-viewer>'
            '<p class="hint">3D: drag to turn, scroll to zoom — success left, failure right</p>')


def build_page(inputs: ReportInputs) -> str:
    """The whole page (UTF-8 HTML text)."""
    scale = " · ".join(f"{html.escape(k)} <b>{html.escape(v)}</b>"
                       for k, v in inputs.scale.items())
    parts = [f"<h1>{html.escape(inputs.title)}</h1>", f'<p class="scale">{scale}</p>',
             "<h2>Results</h2>", main_table(inputs.rows, inputs.main),
             sweep_table(inputs.rows), partial_table(inputs.rows, inputs.main)]
    if inputs.card:
        parts.append("<h2>Dataset</h2>" + card_table(inputs.card))
    parts.append("<h2>Leave-one-out</h2>")
    parts.append(loo_table(inputs.loo) if inputs.loo else
                 f'<p class="notes">{html.escape(inputs.loo_note)}</p>')
    if inputs.design:
        parts.append("<h2>Hand-design study</h2>" + design_table(inputs.design))
        if inputs.design_note:
            parts.append(f'<p class="notes">{html.escape(inputs.design_note)}</p>')
    if inputs.plots:
        parts.append('<h2>Plots</h2><div class="plots">' + "".join(
            _img(png, cap) for cap, png in inputs.plots.items()) + "</div>")
    if inputs.renders:
        cards = []
        for r in inputs.renders:
            imgs = "".join(_img(png, f"{r.hand} on {r.object_id}: {kind}") if png else
                           f'<p>no {kind} grasp</p>'
                           for kind, png in (("success", r.success), ("failure", r.failure)))
            tag = ' <span class="free">annotation-free</span>' if r.annotation_free else ""
            scene = _scene(r.scene, f"{r.hand} on {r.object_id}: 3D") if r.scene else ""
            cards.append(f'<div class="render{" free-hand" if r.annotation_free else ""}">'
                         f"<p><b>{html.escape(r.hand)}</b>{tag} on {html.escape(r.object_id)}"
                         f" — left: success, right: failure</p>{imgs}{scene}</div>")
        parts.append('<h2>Sampled grasps</h2><div class="renders">' + "".join(cards) + "</div>")
    parts.append("<h2>Per object</h2>" + pair_table(inputs.rows, inputs.main))
    parts.append("<h2>Simulator protocol</h2>" + "".join(
        f'<p class="notes">{html.escape(n)}</p>' for n in PROTOCOL_NOTES))
    body = "\n".join(parts)
    viewer = ""
    if any(r.scene for r in inputs.renders):
        # the vendored viewer, inlined (it holds no "</script" to end the element early)
        viewer = "<script>" + viewer_script().replace("</script", "<\\/script") + "</script>\n"
    return (f'<!doctype html>\n<html lang="en"><head><meta charset="utf-8">'
            f"<title>{html.escape(inputs.title)}</title><style>{STYLE}</style></head>"
            f"<body>\n{body}\n{viewer}<script>{CHECK_SCRIPT}</script></body></html>\n")
