"""racelab.report.tables: the reports' tables over runs, trials and variants, against hand-worked values."""

from __future__ import annotations

import dataclasses
import datetime as dt
import math

import pandas as pd

from racelab.report import tables
from racelab.runs import Run

NOW = dt.datetime(2025, 1, 1, tzinfo=dt.timezone.utc)


def run(run_id: int, *, trial: int | None = None, seed: int = 0, status: str = "succeeded",
        time: float | None = None, success: float | None = None, gates: float | None = None) -> Run:
    fields = {f.name: None for f in dataclasses.fields(Run)}
    fields.update(id=run_id, name=f"r{run_id}", experiment="", config={}, seed=seed, status=status, created_at=NOW,
                  device="cpu", git_commit="abc", host="", run_dir="", attempts=1, cancel_requested=False,
                  trial=trial, three_lap_time_s=time, success_rate=success, gates_passed=gates)
    return Run(**fields)


def test_per_trial_means_over_seeds_and_the_best_time():
    runs = [run(1, trial=0, seed=0, time=20.0, success=0.5, gates=10.0),
            run(2, trial=0, seed=1, time=18.0, success=1.0, gates=14.0),
            run(3, trial=1, seed=0, gates=3.0)]  # no laps, no success recorded
    table = tables.per_trial(tables.runs_frame(runs))
    assert table.loc[0].to_dict() == {"gates": 12.0, "time_best": 18.0, "success": 0.75}
    assert table.loc[1, "gates"] == 3.0 and math.isnan(table.loc[1, "time_best"])
    assert tables.number(table.loc[1, "success"]) is None


def test_per_variant_counts_succeeded_runs_only_and_keeps_the_variants_order():
    metrics = {1: pd.DataFrame({"iteration": [0.0, 1.0, 2.0], "Episode/gates_passed": [1.0, float("nan"), 4.0]}),
               2: pd.DataFrame({"iteration": [0.0], "Episode/gates_passed": [6.0]})}
    by_variant = {"speed bonus": [run(3, status="failed", time=1.0)],
                  "baseline": [run(1, time=20.0, success=1.0, gates=21.0), run(2, time=22.0, success=0.5, gates=20.0)]}
    runs, table = tables.per_variant(by_variant, metrics)
    assert list(table.index) == ["speed bonus", "baseline"] and sorted(runs["id"]) == [1, 2]
    base = table.loc["baseline"]
    assert (base["time_mean"], base["time_best"], base["success"], base["eval_gates"]) == (21.0, 20.0, 0.75, 20.5)
    assert base["gates"] == (2.5 + 6.0) / 2  # run 1's training gates: the mean of the logged 1 and 4
    assert table.loc["speed bonus"].isna().all()


def test_the_best_run_succeeds_most_then_passes_most_gates_then_flies_fastest():
    frame = tables.runs_frame([run(1, success=0.5, gates=20.0, time=15.0), run(2, success=1.0, gates=19.0, time=19.0),
                               run(3, success=1.0, gates=21.0, time=18.0), run(4, success=1.0, gates=21.0, time=17.0),
                               run(5, success=1.0, gates=21.0, time=17.0)])
    assert tables.best_run(frame) == 4  # the first of equals
    assert tables.best_run(tables.runs_frame([])) is None
    assert tables.best_run(tables.runs_frame([run(7), run(8, gates=1.0)])) == 8
