"""Training curves (metrics.csv or metrics-summary.csv.gz) as a PNG: gates per episode, death rate, mean
reward; curriculum stage changes dashed, a recipe's stage boundaries solid and named.

Usage: python -m racelab.report.training_curve RUN/metrics.csv[=LABEL] [MORE/metrics.csv[.gz][=LABEL] ...] OUT.png
(several runs share the axes, one colour each, labelled by LABEL or by their folder's name).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pandas as pd  # noqa: E402

from racelab.config import RaceConfig  # noqa: E402
from racelab.report.plots import png_bytes  # noqa: E402
from racelab.run_layout import TRAINING_CURVE, by_iteration, read_metrics  # noqa: E402

CURVE_FILE = TRAINING_CURVE
PANELS = (
    ("Episode/gates_passed", "gates passed per episode"),
    ("Episode/death_rate", "death rate of ended episodes"),
    ("mean_reward", "mean episode reward"),
)

def read_curve(metrics: str | Path) -> pd.DataFrame:
    """metrics.csv (plain or gzipped) by iteration (the last row of each iteration wins: a resumed run
    repeats some).
    """
    return by_iteration(read_metrics(metrics))


def series(curve: pd.DataFrame, key: str) -> tuple[list[int], list[float]]:
    """The iterations that logged `key` (of a curve by iteration), and its values."""
    if key not in curve.columns:
        return [], []
    logged = curve[["iteration", key]].dropna()
    return [int(i) for i in logged["iteration"]], [float(v) for v in logged[key]]


def stage_changes(curves: Sequence[tuple[str, pd.DataFrame]], last: int) -> list[int]:
    """Where the first run's logged curriculum stage goes up; without that column, table III's boundaries
    in training progress over `last` iterations.
    """
    for _, curve in curves:
        its, stages = series(curve, "Curriculum/stage")
        if its:
            return [i for i, s, before in zip(its[1:], stages[1:], stages[:-1], strict=True) if s > before]
    return [round(stage.until * last) for stage in RaceConfig().env.curriculum.stages[:-1]]


def plot_curves(curves: Sequence[tuple[str, pd.DataFrame]], out: str | Path, *,
                recipe_stages: Sequence[tuple[str, int]] = (), title: str | None = None) -> Path:
    """Plot `curves` (label, metrics by iteration) on three shared axes into the PNG `out`.

    `recipe_stages`: (name, first iteration) of a recipe's stages; each boundary after the first is a solid
    line and every stage's name is written at its start.
    """
    if not curves or all(curve.empty for _, curve in curves):
        raise ValueError("no metrics rows to plot")
    first = int(min(curve["iteration"].min() for _, curve in curves if not curve.empty))
    last = int(max(curve["iteration"].max() for _, curve in curves if not curve.empty))
    fig, axes = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    for ax, (key, label) in zip(axes, PANELS, strict=True):
        for name, curve in curves:
            ax.plot(*series(curve, key), lw=0.8, label=name if len(curves) > 1 else None)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    changes = stage_changes(curves, last)
    for ax in axes:
        for k, at in enumerate(changes):
            ax.axvline(at, color="grey", lw=0.5, ls="--", label="curriculum stage" if k == 0 else None)
        for k, (_, start) in enumerate(recipe_stages[1:]):
            ax.axvline(start, color="tab:red", lw=1.0, label="recipe stage" if k == 0 else None)
    for name, start in recipe_stages:
        axes[0].annotate(name, xy=(start, 1.0), xycoords=("data", "axes fraction"), xytext=(3, -3),
                         textcoords="offset points", va="top", fontsize=8, color="tab:red")
    axes[0].set_xlim(first, max(last, first + 1))
    axes[0].legend(loc="lower right", fontsize=8)
    axes[-1].set_xlabel("PPO iteration")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    out = Path(out)
    out.write_bytes(png_bytes(fig, dpi=110))
    return out


def main(argv: list[str]) -> int:
    """The command line: METRICS[=LABEL] ... OUT.png."""
    if len(argv) < 2:
        print(__doc__.split("Usage: ")[1].strip(), file=sys.stderr)
        return 2
    curves = []
    for arg in argv[:-1]:
        path, _, label = arg.partition("=")
        curves.append((label or Path(path).parent.name, read_curve(path)))
    plot_curves(curves, argv[-1])
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
