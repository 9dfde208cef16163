"""scripts/metrics_summary.py: the shrunken metrics file kept in policy folders (13 columns, 5 digits, gzip)."""

from __future__ import annotations

import csv
import gzip
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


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
    done = subprocess.run([sys.executable, str(ROOT / "scripts" / "metrics_summary.py"), str(metrics), str(out)],
                          capture_output=True, text=True, check=True)
    assert "2 iterations, 13 columns" in done.stdout
    with gzip.open(out, "rt") as f:
        rows = list(csv.DictReader(f))
    assert "Loss/value" not in rows[0] and len(rows[0]) == 13
    assert rows[0]["wall_s"] == "30.688" and rows[0]["steps_per_s"] == "5.1954e+05"
    assert rows[0]["Episode/gates_passed"] == "" and rows[1]["Episode/gates_passed"] == "0.083449"
    assert rows[1]["Eval/objective"] == ""  # a column the run did not log stays empty
    bad = subprocess.run([sys.executable, str(ROOT / "scripts" / "metrics_summary.py"), str(tmp_path / "no.csv"),
                          str(out)], capture_output=True, text=True)
    assert bad.returncode != 0 and "no.csv: no such file" in bad.stderr
