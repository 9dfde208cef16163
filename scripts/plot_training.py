"""Plot training curves (metrics.csv) into a PNG: gates per episode, death rate, mean reward.

Usage: python scripts/plot_training.py RUN/metrics.csv[=LABEL] [MORE/metrics.csv[.gz][=LABEL] ...] OUT.png
(several runs share the axes, one colour each, labelled by LABEL or by their folder's name).
"""

from __future__ import annotations

import csv
import gzip
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from racelab.config import RaceConfig  # noqa: E402
from racelab.report.plots import png_bytes  # noqa: E402


def read_rows(metrics: str) -> dict[int, dict[str, str]]:
    """metrics.csv by iteration (the last row of each iteration wins: a resumed run repeats some)."""
    rows: dict[int, dict[str, str]] = {}
    with (gzip.open(metrics, "rt") if metrics.endswith(".gz") else open(metrics)) as f:
        for row in csv.DictReader(f):
            rows[int(row["iteration"])] = row
    return rows


def series(rows: dict[int, dict[str, str]], key: str) -> tuple[list[int], list[float]]:
    """The iterations that logged `key`, and its values."""
    pts = [(i, float(rows[i][key])) for i in sorted(rows) if rows[i].get(key) not in (None, "")]
    return [p[0] for p in pts], [p[1] for p in pts]


def stage_changes(curves: list[tuple[str, dict[int, dict[str, str]]]], last: int) -> list[int]:
    """Where the first run's logged curriculum stage goes up (a chain of forked runs keeps the stages of its
    first part, not those of the last part's train.iterations); without that column, table III's
    boundaries in training progress over `last` iterations.
    """
    for _, rows in curves:
        its, stages = series(rows, "Curriculum/stage")
        if its:
            return [i for i, s, before in zip(its[1:], stages[1:], stages[:-1], strict=True) if s > before]
    return [round(stage.until * last) for stage in RaceConfig().env.curriculum.stages[:-1]]


def main(runs: list[str], out: str) -> None:
    """Plot each RUN/metrics.csv[=LABEL] of `runs` on the same three axes."""
    curves = []
    for arg in runs:
        path, _, label = arg.partition("=")
        curves.append((label or Path(path).parent.name, read_rows(path)))
    last = max(max(rows) for _, rows in curves)
    fig, axes = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    for ax, key, label in zip(
        axes,
        ("Episode/gates_passed", "Episode/death_rate", "mean_reward"),
        ("gates passed per episode", "death rate of ended episodes", "mean episode reward"),
        strict=True,
    ):
        for name, rows in curves:
            ax.plot(*series(rows, key), lw=0.8, label=name if len(curves) > 1 else None)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    for ax in axes:
        for k, at in enumerate(stage_changes(curves, last)):
            ax.axvline(at, color="grey", lw=0.5, ls="--", label="curriculum stage" if k == 0 else None)
    axes[0].legend(loc="lower right", fontsize=8)
    axes[-1].set_xlabel("PPO iteration")
    fig.suptitle("powerloop, experiments/racing.yaml, 4096 envs")
    fig.tight_layout()
    Path(out).write_bytes(png_bytes(fig, dpi=110))


if __name__ == "__main__":
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    main(sys.argv[1:-1], sys.argv[-1])
