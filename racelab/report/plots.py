"""Plots for the reports, as inline PNG data URIs (the HTML stays self-contained)."""

from __future__ import annotations

import base64
import io
from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib
import matplotlib.ticker

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

if TYPE_CHECKING:
    import pandas as pd


def png_bytes(fig, *, dpi: int = 90, **savefig_kwargs) -> bytes:
    """Render a figure as a 256-colour palette PNG and close it.

    A line plot needs few colours beyond its antialiasing, so the palette image looks the same at about
    40 % of matplotlib's RGBA size (docs/img, and every report that inlines its plots, get lighter; the
    repository's files travel with each GPU call, under a size budget).
    """
    from PIL import Image

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, **savefig_kwargs)
    plt.close(fig)
    buf.seek(0)
    with Image.open(buf) as image:
        palette = image.convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT,
                                                dither=Image.Dither.NONE)
    out = io.BytesIO()
    palette.save(out, format="png", optimize=True)
    return out.getvalue()


def to_data_uri(fig) -> str:
    """Render a figure as a PNG data URI and close it."""
    return "data:image/png;base64," + base64.b64encode(png_bytes(fig, bbox_inches="tight")).decode()


def training_curves(curves: dict[str, list[pd.DataFrame]], key: str, ylabel: str) -> str:
    """One line per run (its metrics by iteration), coloured by variant."""
    fig, ax = plt.subplots(figsize=(7, 3.2))
    for i, (variant, runs) in enumerate(curves.items()):
        for j, metrics in enumerate(runs):
            if key in metrics.columns:
                ax.plot(metrics["iteration"], metrics[key], color=f"C{i}", lw=0.9, alpha=0.8,
                        label=variant if j == 0 else None)
    ax.set_xlabel("PPO iteration")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return to_data_uri(fig)


def flight_views(trajectory: str | Path) -> str:
    """Top-down and side views of the recorded flights through the gates (eval .npz of a run)."""
    data = np.load(trajectory)
    pos, corners = data["positions"], data["gate_corners"]
    fig, (top, side) = plt.subplots(1, 2, figsize=(10, 4))
    for g, c in enumerate(corners):
        ring = np.vstack([c, c[:1]])
        top.plot(ring[:, 0], ring[:, 1], color="k", lw=2)
        top.annotate(str(g), ring[0, :2], fontsize=8)
        side.plot(ring[:, 0], ring[:, 2], color="k", lw=1)
    for k in range(min(pos.shape[1], 4)):
        top.plot(pos[:, k, 0], pos[:, k, 1], lw=0.8)
        side.plot(pos[:, k, 0], pos[:, k, 2], lw=0.8)
    top.set_title("top-down (x, y)")
    side.set_title("side (x, z)")
    for ax in (top, side):
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
    return to_data_uri(fig)


def history(values: list[tuple[int, float]]) -> str:
    """Optimisation history: objective per trial and the running best."""
    fig, ax = plt.subplots(figsize=(7, 3))
    if values:
        xs, ys = zip(*values, strict=True)
        ax.scatter(xs, ys, s=14)
        ax.plot(xs, np.minimum.accumulate(ys), color="C1", label="best so far")
        ax.legend(fontsize=7)
    ax.set_xlabel("trial")
    ax.set_ylabel("objective (lower is better)")
    ax.grid(alpha=0.3)
    return to_data_uri(fig)


def importances(scores: dict[str, float]) -> str:
    """Horizontal bars of parameter importances."""
    fig, ax = plt.subplots(figsize=(7, 0.4 * max(3, len(scores)) + 0.6))
    names = list(scores)
    ax.barh(names, [scores[n] for n in names])
    ax.set_xlabel("importance (fANOVA)")
    return to_data_uri(fig)


def rounds_history(points: list[tuple[int, int, float]]) -> str:
    """Reward-code search: objective per candidate (x: candidate index, colour: round) and the running best."""
    fig, ax = plt.subplots(figsize=(7, 3))
    if points:
        xs, rounds, ys = (np.array(v) for v in zip(*points, strict=True))
        for k, r in enumerate(sorted(set(rounds.tolist()))):
            sel = rounds == r
            ax.scatter(xs[sel], ys[sel], s=18, color=f"C{k % 10}", label=f"round {r}")
        order = np.argsort(xs)
        ax.plot(xs[order], np.minimum.accumulate(ys[order]), color="k", lw=1, label="best so far")
        ax.legend(fontsize=7)
    ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    ax.set_xlabel("candidate")
    ax.set_ylabel("objective (lower is better)")
    ax.grid(alpha=0.3)
    return to_data_uri(fig)


def reflection_terms(reflection: dict) -> str:
    """One panel per reward term: its mean per-episode sum over each tenth of training, the min–max band of
    the iterations in that tenth, and its correlation r with gates per episode in the title.
    """
    terms = reflection.get("terms", {})
    n = max(1, len(terms))
    cols = min(4, n)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(2.6 * cols, 2.1 * rows), squeeze=False)
    slices = reflection.get("slices", [])
    x = np.array([(a + b) / 2 for a, b in slices], dtype=float)
    for ax, (name, t) in zip(axes.flat, terms.items(), strict=False):
        mean = np.array([np.nan if v is None else v for v in t["mean"]], dtype=float)
        lo = np.array([np.nan if v is None else v for v in t["min"]], dtype=float)
        hi = np.array([np.nan if v is None else v for v in t["max"]], dtype=float)
        ax.fill_between(x, lo, hi, alpha=0.25, color="C0")
        ax.plot(x, mean, marker="o", ms=3, color="C0")
        r = t.get("correlation")
        ax.set_title(f"{name}  (r = {'—' if r is None else format(r, '+.2f')})", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(terms):]:
        ax.axis("off")
    fig.supxlabel("PPO iteration (centre of each tenth)", fontsize=8)
    fig.tight_layout()
    return to_data_uri(fig)
