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


def timed(run_id: int, start_s: float, end_s: float, *, group: int | None = None, start_iteration: int = 0) -> Run:
    """A run whose last attempt ran from `start_s` to `end_s` after NOW, trained from `start_iteration`."""
    return dataclasses.replace(run(run_id), started_at=NOW + dt.timedelta(seconds=start_s),
                               finished_at=NOW + dt.timedelta(seconds=end_s), group_id=group,
                               results={"train": {"start_iteration": start_iteration}})


def trained(*wall_s: float) -> pd.DataFrame:
    """metrics.csv by iteration with these cumulative wall times."""
    return pd.DataFrame({"iteration": [float(i) for i in range(len(wall_s))], "wall_s": list(wall_s)})


def test_the_wall_time_unites_the_runs_spans():
    one_by_one = [timed(1, 0, 100), timed(2, 100, 250), timed(3, 400, 450)]  # a pause between 250 and 400
    assert tables.wall_time_s(one_by_one, {}) == (300.0, 0.0)
    side_by_side = [timed(1, 0, 100, group=1), timed(2, 0, 120, group=1), timed(3, 10, 90, group=1)]
    assert tables.wall_time_s(side_by_side, {}) == (120.0, 0.0)
    assert tables.wall_time_s([run(1)], {}) == (None, 0.0)  # nothing finished


def test_the_wall_time_counts_the_training_before_a_resume_once_per_population():
    metrics = {1: trained(10, 20, 30, 40), 2: trained(11, 21, 31, 41), 3: trained(5, 9)}
    # Members 1 and 2 went on from iteration 3 (their training before it: 31 s at most); run 3 alone from 1.
    runs = [timed(1, 1000, 1050, group=1, start_iteration=3), timed(2, 1000, 1060, group=1, start_iteration=3),
            timed(3, 2000, 2010, start_iteration=1)]
    assert tables.wall_time_s(runs, metrics) == (60.0 + 10.0 + 31.0 + 5.0, 36.0)
    # A member that finished before the interruption holds the earlier training in its own span.
    finished_first = timed(4, 0, 500, group=1)
    assert tables.wall_time_s([*runs[:2], finished_first], metrics) == (560.0, 0.0)
