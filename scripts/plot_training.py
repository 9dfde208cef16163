"""Plot a run's training curve (metrics.csv) into a PNG: gates per episode, death rate, mean reward.

Usage: python scripts/plot_training.py RUN/metrics.csv OUT.png
"""

from __future__ import annotations

import csv
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def main(metrics: str, out: str) -> None:
    """Read metrics.csv (the last row of each iteration wins: a resumed run repeats some) and plot."""
    rows: dict[int, dict[str, str]] = {}
    for row in csv.DictReader(open(metrics)):
        rows[int(row["iteration"])] = row
    its = sorted(rows)

    def series(key: str) -> tuple[list[int], list[float]]:
        pts = [(i, float(rows[i][key])) for i in its if rows[i].get(key) not in (None, "")]
        return [p[0] for p in pts], [p[1] for p in pts]

    fig, axes = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    for ax, key, label in zip(
        axes,
        ("Episode/gates_passed", "Episode/death_rate", "mean_reward"),
        ("gates passed per episode", "death rate of ended episodes", "mean episode reward"),
        strict=True,
    ):
        x, y = series(key)
        ax.plot(x, y, lw=0.8)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    for ax in axes:
        for k, until in enumerate((0.05, 0.12, 0.25, 0.50)):
            ax.axvline(until * max(its), color="grey", lw=0.5, ls="--", label="curriculum stage" if k == 0 else None)
    axes[0].legend(loc="upper left")
    axes[-1].set_xlabel("PPO iteration")
    fig.suptitle("powerloop, seed configuration (experiments/racing.yaml), 4096 envs")
    fig.tight_layout()
    fig.savefig(out, dpi=110)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
