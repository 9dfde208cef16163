"""The metrics summary a policy folder keeps (metrics-summary.csv.gz): a run's metrics.csv shrunk to the
columns a training curve is read by (throughput, reward, std, gates, deaths, curriculum stage and the
in-training evaluations), every iteration, at 5 significant digits, gzipped: ~40 KiB for 1500 iterations
where the full file is ~1 MiB. `racelab.report.training_curve` plots either file.

A recipe's whole curve is its last stage's metrics.csv (each stage starts from a copy of its parent's);
`chain_metrics` also joins runs whose files do not repeat the rows before them (a fork of a copied checkpoint).

Usage: python -m racelab.report.metrics_summary RUN/metrics.csv OUT/metrics-summary.csv.gz
"""

from __future__ import annotations

import csv
import gzip
import io
import math
import sys
from collections.abc import Sequence
from pathlib import Path

import pandas as pd

from racelab.run_layout import METRICS, METRICS_SUMMARY, read_metrics

COLUMNS = (
    "iteration", "wall_s", "steps_per_s", "mean_reward", "mean_episode_length", "learning_rate", "action_std",
    "Episode/gates_passed", "Episode/death_rate", "Curriculum/stage", "Eval/three_lap_time_s",
    "Eval/success_rate", "Eval/objective",
)
SUMMARY_FILE = METRICS_SUMMARY


def short(value: float) -> str:
    """A number at 5 significant digits; a missing one (NaN) empty."""
    return "" if math.isnan(value) else f"{value:.5g}"


def chain_metrics(parts: Sequence[tuple[str, Path]], *, warn=print) -> pd.DataFrame:
    """The whole curve of a chain of runs (name, run directory), each going on from the one before: the last
    run's metrics rows, preceded by each earlier run's rows before the first iteration the curve holds so far
    (a run's file may or may not repeat its source's rows). A run without metrics.csv is skipped, with a
    warning.
    """
    curve: pd.DataFrame | None = None
    for name, run in reversed(parts):
        if not (Path(run) / METRICS).is_file():
            warn(f"part {name}: no metrics.csv in {run}; its iterations are missing from the curve")
            continue
        part = read_metrics(run)
        if curve is not None and len(curve):
            part = part[part["iteration"] < curve["iteration"].iloc[0]]
        if curve is None:
            curve = part
        elif len(part):
            curve = pd.concat([part, curve], ignore_index=True)
    return pd.DataFrame() if curve is None else curve.reset_index(drop=True)


def write_summary(metrics: pd.DataFrame, out: str | Path) -> int:
    """Write the summary of the metrics rows `metrics` to `out` (gzipped CSV, `COLUMNS`; a column the run did not
    log stays empty); returns the number of rows. The gzip header carries no time stamp or name, so the same
    rows give the same bytes.
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    columns = metrics.reindex(columns=list(COLUMNS)).astype(float)
    with open(out, "wb") as raw, gzip.GzipFile(filename="", mode="wb", fileobj=raw, mtime=0) as gz:
        with io.TextIOWrapper(gz, newline="", encoding="utf-8") as f:
            writer = csv.writer(f)
            writer.writerow(COLUMNS)
            writer.writerows([short(v) for v in row] for row in columns.itertuples(index=False))
    return len(columns)


def summarise(metrics: str | Path, out: str | Path) -> int:
    """Write the summary of the file `metrics` to `out`; returns the number of rows."""
    return write_summary(read_metrics(metrics), out)


def main(argv: list[str]) -> int:
    """The command line: METRICS OUT."""
    if len(argv) != 2:
        print(__doc__.split("Usage: ")[1].strip(), file=sys.stderr)
        return 2
    metrics, out = Path(argv[0]), Path(argv[1])
    if not metrics.is_file():
        print(f"{metrics}: no such file", file=sys.stderr)
        return 1
    try:
        n = summarise(metrics, out)
    except ValueError as exc:
        print(exc, file=sys.stderr)
        return 1
    print(f"{out}: {n} iterations, {len(COLUMNS)} columns, {out.stat().st_size / 1024:.0f} KiB")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
