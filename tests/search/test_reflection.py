"""Reward reflection against hand-worked statistics, with missing and constant columns."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from racelab.search.reflection import format_reflection, pearson, read_columns, reflect, reflect_run


def write_metrics(path, rows):
    keys = list(dict.fromkeys(k for r in rows for k in r))
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys, restval="")
        w.writeheader()
        w.writerows(rows)


def test_pearson_hand_worked_and_degenerate():
    x = np.array([1.0, 2.0, 3.0, 4.0])
    assert pearson(x, 2 * x + 1) == pytest.approx(1.0)
    assert pearson(x, -x) == pytest.approx(-1.0)
    # x̄ = 2.5, ȳ = 2: Σ dx·dy = 1.5 − 0.5 − 0.5 + 1.5 = 2, Σ dx² = 5, Σ dy² = 4 → r = 2/√20 = 1/√5
    assert pearson(x, np.array([1.0, 3.0, 1.0, 3.0])) == pytest.approx(1.0 / math.sqrt(5.0))
    assert pearson(x, np.full(4, 7.0)) is None  # constant
    assert pearson(np.array([1.0, math.nan, 3.0]), np.array([1.0, 2.0, 3.0])) is None  # 2 finite pairs


def test_tenths_means_extremes_and_correlation_from_a_metrics_file(tmp_path):
    rows = []
    for it in range(20):
        row = {"iteration": it, "Episode/gates_passed": it / 10, "Episode_Reward/gate": 5.5 * it,
               "Episode_Reward/time": -0.08, "Episode_Reward/never": ""}
        if it == 3:  # no episode ended in this iteration: missing, not zero
            row["Episode_Reward/gate"] = ""
        rows.append(row)
    rows.append({**rows[-1], "Episode_Reward/gate": 5.5 * 19})  # a repeated iteration (a resume): last wins
    write_metrics(tmp_path / "metrics.csv", rows)
    r = reflect_run(tmp_path)
    assert r["iterations"] == 20 and r["slices"][0] == [0, 1] and r["slices"][-1] == [18, 19]
    gate = r["terms"]["gate"]
    assert gate["mean"][0] == pytest.approx(2.75) and gate["min"][0] == 0.0 and gate["max"][0] == 5.5
    assert gate["mean"][1] == pytest.approx(11.0)  # iteration 3 missing: only iteration 2
    assert gate["correlation"] == pytest.approx(1.0)
    assert r["terms"]["time"]["correlation"] is None and r["terms"]["time"]["overall_mean"] == pytest.approx(-0.08)
    assert r["terms"]["never"]["mean"] == [None] * 10 and r["terms"]["never"]["correlation"] is None
    assert r["gates"]["mean"][-1] == pytest.approx(1.85)
    text = format_reflection(r)
    assert "gate" in text and "+1.00" in text


def test_short_and_missing_runs():
    assert reflect(read_columns("/nonexistent/metrics.csv")) == {"iterations": 0, "slices": [], "gates":
                                                                  {"mean": [], "min": [], "max": []}, "terms": {}}
    cols = {"iteration": np.array([0.0, 1.0, 2.0]), "Episode_Reward/gate": np.array([1.0, 2.0, 4.0])}
    r = reflect(cols)  # no gates column: statistics, but no correlation
    assert len(r["slices"]) == 3 and r["terms"]["gate"]["mean"] == [1.0, 2.0, 4.0]
    assert r["terms"]["gate"]["correlation"] is None
