"""racelab.report.metrics_summary: the shrunken metrics file of a policy folder (13 columns, 5 digits, gzip),
and the whole curve of a chain of runs whichever way each part kept it."""

from __future__ import annotations

import csv
import gzip
import subprocess
import sys
from pathlib import Path

import pytest

from racelab.report.metrics_summary import COLUMNS, chain_metrics, write_summary
from racelab.run_layout import read_metrics


@pytest.mark.slow
def test_summary_keeps_the_curve_columns_at_five_digits(tmp_path):
    metrics = tmp_path / "metrics.csv"
    with metrics.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["iteration", "wall_s", "Loss/value", "steps_per_s", "Episode/gates_passed"])
        w.writeheader()
        w.writerow({"iteration": 0, "wall_s": 30.68812345, "Loss/value": 3.0, "steps_per_s": 519544.4,
                    "Episode/gates_passed": ""})
        w.writerow({"iteration": 1, "wall_s": 31.0, "Loss/value": 2.0, "steps_per_s": 7.0,
                    "Episode/gates_passed": 0.0834491})
    out = tmp_path / "docs" / "metrics-summary.csv.gz"
    done = subprocess.run([sys.executable, "-m", "racelab.report.metrics_summary", str(metrics), str(out)],
                          capture_output=True, text=True, check=True)
    assert "2 iterations, 13 columns" in done.stdout
    with gzip.open(out, "rt") as f:
        rows = list(csv.DictReader(f))
    assert "Loss/value" not in rows[0] and len(rows[0]) == 13
    assert rows[0]["wall_s"] == "30.688" and rows[0]["steps_per_s"] == "5.1954e+05"
    assert rows[0]["Episode/gates_passed"] == "" and rows[1]["Episode/gates_passed"] == "0.083449"
    assert rows[1]["Eval/objective"] == ""  # a column the run did not log stays empty
    summary = read_metrics(out)  # gzipped files read as plain ones
    assert tuple(summary.columns) == COLUMNS and summary["wall_s"].tolist() == [30.688, 31.0]
    assert summary["Episode/gates_passed"].isna().tolist() == [True, False]
    first = out.read_bytes()
    write_summary(read_metrics(metrics), out)
    assert out.read_bytes() == first  # no time stamp in the gzip header: the same rows, the same bytes
    bad = subprocess.run([sys.executable, "-m", "racelab.report.metrics_summary", str(tmp_path / "no.csv"),
                          str(out)], capture_output=True, text=True)
    assert bad.returncode != 0 and "no.csv: no such file" in bad.stderr


def write_metrics(run: Path, iterations: range, reward: float) -> Path:
    run.mkdir(parents=True)
    with (run / "metrics.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["iteration", "mean_reward"])
        w.writeheader()
        for i in iterations:
            w.writerow({"iteration": i, "mean_reward": reward})
    return run


def test_chain_takes_each_part_up_to_the_next_parts_first_iteration(tmp_path):
    # explore to 10; its continuation forked at 5 repeats 0..5 (a fork of a whole run dir) and goes to 12;
    # a settling forked from a copied checkpoint of 8 keeps only its own 9..14; one part kept no metrics.
    explore = write_metrics(tmp_path / "explore", range(0, 10), 1.0)
    more = write_metrics(tmp_path / "more", range(0, 13), 2.0)
    lost = tmp_path / "lost"
    lost.mkdir()
    settle = write_metrics(tmp_path / "settle", range(9, 15), 3.0)
    warnings: list[str] = []
    curve = chain_metrics([("explore", explore), ("more", more), ("lost", lost), ("settle", settle)],
                          warn=warnings.append)
    assert curve["iteration"].tolist() == list(range(15))
    assert curve["mean_reward"].tolist() == [2.0] * 9 + [3.0] * 6
    assert len(warnings) == 1 and "part lost: no metrics.csv" in warnings[0]


def test_chain_of_one_part_is_its_own_file(tmp_path):
    run = write_metrics(tmp_path / "run", range(3), 1.0)
    assert chain_metrics([("run", run)])["iteration"].tolist() == [0, 1, 2]
