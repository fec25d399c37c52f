"""The report's plots (matplotlib, Agg, PNG bytes): success per hand, the guidance curve, the
training-loss curves, and the grid of grasp renders (the README's picture)."""

from __future__ import annotations

import io

import numpy as np

GREEN, GREY, BLUE, ORANGE = "#4caf50", "#8a8f98", "#4a78b5", "#d98a3d"


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return buf.getvalue()


def _success_png(fig, ax, title: str, *, xlabel: str | None = None, legend_size: int = 8,
                 ylabel: str = "success %", ymax: float = 100) -> bytes:
    """The report's success-% axes finished alike (0-ymax %, legend, title, open frame) → PNG."""
    if xlabel is not None:
        ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_ylim(0, ymax)
    ax.legend(frameon=False, fontsize=legend_size)
    ax.set_title(title, fontsize=10)
    ax.spines[["top", "right"]].set_visible(False)
    return _png(fig)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def success_per_hand(hands: list[str], model: list[float], free: list[bool],
                     synthesis: list[float] | None = None,
                     noprior: list[float] | None = None) -> bytes:
    """Bars of the model's success rate (%) per hand (annotation-free hands green), with the
    synthesis baseline and the no-prior ablation beside them where given (NaN = not run)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 3.2))
    x = np.arange(len(hands))
    series = [("SOMO", model, None)]
    if synthesis is not None:
        series.append(("synthesis (DFC energy)", synthesis, ORANGE))
    if noprior is not None and np.isfinite(np.asarray(noprior, float)).any():
        series.append(("no prior (λ = 0)", noprior, BLUE))
    w = 0.8 / len(series)
    for k, (name, vals, color) in enumerate(series):
        colors = color or [GREEN if f else GREY for f in free]
        ax.bar(x + (k - (len(series) - 1) / 2) * w, np.nan_to_num(np.asarray(vals, float)), w,
               color=colors, label=name, edgecolor="white")
    ax.set_xticks(x, [h + (" *" if f else "") for h, f in zip(hands, free)], rotation=15)
    return _success_png(fig, ax, "Success on held-out objects (* annotation-free, green)")


def guidance_curve(scales: list[float], per_hand: dict[str, list[float]],
                   free: dict[str, bool]) -> bytes:
    """Success rate (%) against the guidance scale s, one line per hand."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.2, 3.2))
    palette = iter(["#4a78b5", "#d98a3d", "#8e5ea2", "#c44e52", "#5f6b7a", "#b8860b", "#2f8f9d"])
    for h, vals in per_hand.items():
        ax.plot(scales, vals, marker="o", color=GREEN if free.get(h) else next(palette, None),
                label=h + (" *" if free.get(h) else ""))
    return _success_png(fig, ax, "Guidance sweep (Table 3b)", xlabel="guidance scale s",
                        legend_size=7)


def success_time_curve(points: list[dict]) -> bytes:
    """Success % (mean over hands) against wall-clock seconds per grasp (log x), one line per
    generator (``points``: metrics.json's ``success_time``), each point labelled by its steps."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.6, 3.4))
    styles = {"synthesis": (ORANGE, "s"), "model": (GREY, "o"), "model+refine": (GREEN, "o")}
    by: dict[str, list[dict]] = {}
    for p in points:
        by.setdefault(p["generator"], []).append(p)
    model = by.get("model", [])
    if model and "model+refine" in by:         # the refinement curve starts at the model alone
        by["model+refine"] = model + by["model+refine"]
    for gen, pts in by.items():
        if gen == "model" and "model+refine" in by:
            continue
        pts = sorted(pts, key=lambda p: p["seconds_per_grasp"])
        color, marker = styles.get(gen, (BLUE, "^"))
        ax.plot([p["seconds_per_grasp"] for p in pts], [p["success_rate"] for p in pts],
                marker=marker, color=color, label=gen)
        for p in pts:
            ax.annotate(str(p["steps"]), (p["seconds_per_grasp"], p["success_rate"]),
                        textcoords="offset points", xytext=(4, 4), fontsize=7)
    ax.set_xscale("log")
    return _success_png(fig, ax, "Success against time per grasp (labels: optimiser steps)",
                        xlabel="seconds per grasp (wall clock, the evaluation's cores)")


def card_histograms(card: dict) -> bytes:
    """The dataset card's penetration and displacement distributions, stable and not."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(7.6, 3.0))
    for ax, key, title in ((axes[0], "penetration", "input penetration (mm)"),
                           (axes[1], "displacement", "test displacement (mm)")):
        h = card[key]
        edges = h["edges_mm"]
        labels = [f"{a:g}–{b:g}" if b is not None else f">{a:g}" for a, b in
                  zip(edges[:-1], edges[1:])]
        x = np.arange(len(labels))
        ax.bar(x - 0.2, h["stable"], 0.4, color=GREEN, label="stable")
        ax.bar(x + 0.2, h["not_stable"], 0.4, color=GREY, label="not stable")
        ax.set_xticks(x, labels, rotation=45, fontsize=7)
        ax.set_title(title, fontsize=9)
        ax.spines[["top", "right"]].set_visible(False)
    axes[0].set_ylabel("grasps")
    axes[0].legend(frameon=False, fontsize=7)
    fig.tight_layout()
    return _png(fig)


def scaling_curve(rows: list[dict]) -> bytes:
    """The learning curve (``bench/somo.py scaling``): mean success % against training steps
    (log x), one line per dataset size, ±1σ (binomial over each cell's n_per_hand × hands
    grasps)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.2, 3.2))
    top = 0.0
    for f in sorted({r["fraction"] for r in rows}):
        rr = sorted((r for r in rows if r["fraction"] == f), key=lambda r: r["steps"])
        p = np.array([r["success_rate"] for r in rr]) / 100
        n = np.array([r["n_per_hand"] * len(r["per_hand"]) for r in rr])
        sd = 100 * np.sqrt(np.maximum(p * (1 - p), 1e-4) / n)
        ax.errorbar([r["steps"] for r in rr], 100 * p, yerr=sd, marker="o", capsize=3,
                    label=f"{rr[0]['gt_grasps']} stable grasps")
        top = max(top, float((100 * p + sd).max()))
    ax.set_xscale("log")
    return _success_png(fig, ax, "Learning curve (bench/somo.py scaling)", xlabel="training steps",
                        ylabel="success % (held-out objects, ±1σ)",
                        ymax=min(100.0, max(10.0, 1.3 * top)))


def loss_curves(curves: dict[str, tuple[np.ndarray, np.ndarray]]) -> bytes:
    """Training losses: name → (step (n,), loss (n,)), smoothed over 50 steps."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.2, 3.2))
    for name, (x, y) in curves.items():
        ok = np.isfinite(y)
        if ok.sum() < 2:
            continue
        xs, ys = x[ok], y[ok]
        k = min(50, len(ys))
        smooth = np.convolve(ys, np.ones(k) / k, mode="valid")
        ax.plot(xs[k - 1:], smooth, label=name)
    ax.set_xlabel("step")
    ax.set_ylabel("loss (per example, Eq. 6)")
    ax.set_yscale("log")
    ax.legend(frameon=False, fontsize=8)
    ax.set_title("Training loss", fontsize=10)
    ax.spines[["top", "right"]].set_visible(False)
    return _png(fig)


def image_png(rgb: np.ndarray) -> bytes:
    """(H, W, 3) uint8 → PNG bytes."""
    plt = _plt()
    buf = io.BytesIO()
    plt.imsave(buf, rgb, format="png")
    return buf.getvalue()


def render_grid(pairs: list[tuple[str, bytes | None, bytes | None, bool]], *,
                per_row: int = 2, gutter: int = 16, title_px: int = 32) -> bytes:
    """The report's render pairs as one PNG: ``per_row`` pairs (success left, failure right) a
    row, ``gutter`` px apart, each under a ``title_px`` px title (annotation-free hands in
    green), a missing render left grey with a note. ``pairs``: (title, success PNG | None,
    failure PNG | None, annotation_free). Each render keeps its pixel size: the image is
    ``per_row · 2 · size + (per_row − 1) · gutter`` px wide (fewer pairs: fewer columns)."""
    import matplotlib.image as mpimg

    plt = _plt()
    if not pairs:
        raise ValueError("render_grid needs at least one pair")
    imgs = [[None if p is None else mpimg.imread(io.BytesIO(p), format="png") for p in pr[1:3]]
            for pr in pairs]
    sizes = [i.shape[0] for row in imgs for i in row if i is not None]
    size = sizes[0] if sizes else 240
    cols = min(per_row, len(pairs))
    rows = -(-len(pairs) // cols)
    W = cols * 2 * size + (cols - 1) * gutter
    H = rows * (size + title_px) + (rows - 1) * gutter
    fig = plt.figure(figsize=(W / 100, H / 100), dpi=100)

    def box(x: float, y: float, w: float, h: float) -> tuple[float, float, float, float]:
        """Pixel box (left, top, width, height) → figure fractions (left, bottom, w, h)."""
        return x / W, 1 - (y + h) / H, w / W, h / H

    for k, ((title, _, _, free), pair) in enumerate(zip(pairs, imgs)):
        r, c = divmod(k, cols)
        x0, y0 = c * (2 * size + gutter), r * (size + title_px + gutter)
        fig.text((x0 + size) / W, 1 - (y0 + title_px / 2) / H, title, ha="center",
                 va="center", fontsize=10, color=GREEN if free else "#1f2328")
        for j, (img, kind) in enumerate(zip(pair, ("success", "failure"))):
            ax = fig.add_axes(box(x0 + j * size, y0 + title_px, size, size))
            ax.set_axis_off()
            if img is None:
                ax.imshow(np.full((size, size, 3), 0.96))
                ax.text(size / 2, size / 2, f"no {kind}", ha="center", va="center",
                        color=GREY, fontsize=9)
            else:
                ax.imshow(img)
            ax.text(6, size - 8, kind, color=GREEN if kind == "success" else ORANGE,
                    fontsize=8, va="bottom")
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return buf.getvalue()
