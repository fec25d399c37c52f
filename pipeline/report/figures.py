"""The report's plots (matplotlib, Agg, PNG bytes): success per hand, the guidance curve, the
training-loss curves."""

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
    ax.set_ylabel("success %")
    ax.set_ylim(0, 100)
    ax.legend(frameon=False, fontsize=8)
    ax.set_title("Success on held-out objects (* annotation-free, green)", fontsize=10)
    ax.spines[["top", "right"]].set_visible(False)
    return _png(fig)


def guidance_curve(scales: list[float], per_hand: dict[str, list[float]],
                   free: dict[str, bool]) -> bytes:
    """Success rate (%) against the guidance scale s, one line per hand."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.2, 3.2))
    palette = iter(["#4a78b5", "#d98a3d", "#8e5ea2", "#c44e52", "#5f6b7a", "#b8860b", "#2f8f9d"])
    for h, vals in per_hand.items():
        ax.plot(scales, vals, marker="o", color=GREEN if free.get(h) else next(palette, None),
                label=h + (" *" if free.get(h) else ""))
    ax.set_xlabel("guidance scale s")
    ax.set_ylabel("success %")
    ax.set_ylim(0, 100)
    ax.legend(frameon=False, fontsize=7)
    ax.set_title("Guidance sweep (Table 3b)", fontsize=10)
    ax.spines[["top", "right"]].set_visible(False)
    return _png(fig)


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
