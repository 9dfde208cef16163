"""Shrink a run's metrics.csv into the metrics-summary.csv.gz kept in policy folders (the full file is ~1 MiB).

Keeps the columns a training curve is read by (throughput, reward, std, gates, deaths, curriculum stage and
the in-training evaluations), every iteration, at 5 significant digits, gzipped: ~40 KiB for 1500
iterations. `scripts/plot_training.py` reads either file.

Usage: python scripts/metrics_summary.py RUN/metrics.csv OUT/metrics-summary.csv.gz
"""

from __future__ import annotations

import csv
import gzip
import sys
from pathlib import Path

COLUMNS = (
    "iteration", "wall_s", "steps_per_s", "mean_reward", "mean_episode_length", "learning_rate", "action_std",
    "Episode/gates_passed", "Episode/death_rate", "Curriculum/stage", "Eval/three_lap_time_s",
    "Eval/success_rate", "Eval/objective",
)


def short(value: str) -> str:
    """A number at 5 significant digits; text and empty cells as they are."""
    try:
        number = float(value)
    except ValueError:
        return value
    return f"{number:.5g}"


def read_rows(metrics: Path) -> list[dict[str, str]]:
    """The rows of a racelab metrics.csv, one dict per iteration."""
    with metrics.open(newline="") as f:
        reader = csv.DictReader(f)
        if "iteration" not in (reader.fieldnames or []):
            raise SystemExit(f"{metrics}: no 'iteration' column; is this a racelab metrics.csv?")
        return list(reader)


def write_summary(rows: list[dict[str, str]], out: Path) -> int:
    """Write the summary of metrics ROWS to `out`; returns the number of rows."""
    out.parent.mkdir(parents=True, exist_ok=True)
    with gzip.open(out, "wt", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(COLUMNS)
        for row in rows:
            writer.writerow([short(row.get(c) or "") for c in COLUMNS])
    return len(rows)


def summarise(metrics: Path, out: Path) -> int:
    """Write the summary of `metrics` to `out`; returns the number of rows."""
    return write_summary(read_rows(metrics), out)


def main(argv: list[str]) -> None:
    """The command line: METRICS OUT."""
    if len(argv) != 2:
        raise SystemExit(__doc__.split("Usage: ")[1])
    metrics, out = Path(argv[0]), Path(argv[1])
    if not metrics.is_file():
        raise SystemExit(f"{metrics}: no such file")
    n = summarise(metrics, out)
    print(f"{out}: {n} iterations, {len(COLUMNS)} columns, {out.stat().st_size / 1024:.0f} KiB")


if __name__ == "__main__":
    main(sys.argv[1:])
