"""The reports' tables over runs as DataFrames: one row per run of the store, then grouped by trial (a study's
seeds) or by variant (an ablation's seeds). Missing numbers are NaN; `number` turns them back into None for
the templates.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping

import pandas as pd

from racelab.run_layout import by_iteration, read_metrics
from racelab.runs import Run

#: The columns of `runs_frame`, from the run record.
RUN_COLUMNS = ("id", "name", "trial", "seed", "status", "device", "git_commit", "run_dir", "three_lap_time_s",
               "success_rate", "gates_passed")
#: Training iterations whose gates per episode make an ablation run's training score.
TRAINING_TAIL = 20


def number(value: float | None) -> float | None:
    """A table cell as a template shows it: None where it is missing (None or NaN)."""
    return None if value is None or (isinstance(value, float) and math.isnan(value)) else float(value)


def runs_frame(runs: Iterable[Run]) -> pd.DataFrame:
    """One row per run (`RUN_COLUMNS`), in the order given; the evaluation's numbers as floats (NaN: none)."""
    frame = pd.DataFrame([{k: getattr(r, k) for k in RUN_COLUMNS} for r in runs], columns=list(RUN_COLUMNS))
    for column in ("three_lap_time_s", "success_rate", "gates_passed"):
        frame[column] = pd.to_numeric(frame[column], errors="coerce").astype(float)
    return frame


def training_gates(metrics: pd.DataFrame, tail: int = TRAINING_TAIL) -> float:
    """The mean gates per episode of a run's last `tail` iterations (`metrics` by iteration; NaN: none logged)."""
    if "Episode/gates_passed" not in metrics.columns:
        return math.nan
    return float(metrics["Episode/gates_passed"].tail(tail).mean())


def run_metrics(runs: Iterable[Run]) -> dict[int, pd.DataFrame]:
    """Each run's metrics.csv by iteration (racelab.run_layout), by run id; empty for a run without one."""
    return {r.id: by_iteration(read_metrics(r.run_dir)) if r.run_dir else pd.DataFrame() for r in runs}


def per_trial(runs: pd.DataFrame) -> pd.DataFrame:
    """A study's trials (index: trial number): the mean evaluated gates over its seeds, the best three laps,
    the mean success rate.
    """
    return runs.groupby("trial").agg(gates=("gates_passed", "mean"), time_best=("three_lap_time_s", "min"),
                                     success=("success_rate", "mean"))


def per_variant(runs_by_variant: Mapping[str, Iterable[Run]],
                metrics: Mapping[int, pd.DataFrame]) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The succeeded runs of each ablation variant (`runs_frame` with `variant` and `train_gates`: the mean
    training gates of the last iterations, from `metrics` by run id), and the variants (index: name, in the
    order given) over their seeds: mean and best three laps, mean success rate, mean training gates and mean
    evaluated gates.
    """
    parts = []
    for name, runs in runs_by_variant.items():
        frame = runs_frame(r for r in runs if r.status == "succeeded")
        gates = [training_gates(metrics.get(i, pd.DataFrame())) for i in frame["id"]]
        parts.append(frame.assign(variant=name, train_gates=pd.Series(gates, index=frame.index, dtype=float)))
    parts = [p for p in parts if not p.empty] or [runs_frame([]).assign(variant=pd.Series(dtype=object),
                                                                          train_gates=pd.Series(dtype=float))]
    runs = pd.concat(parts, ignore_index=True)
    table = runs.groupby("variant", sort=False).agg(
        time_mean=("three_lap_time_s", "mean"), time_best=("three_lap_time_s", "min"),
        success=("success_rate", "mean"), gates=("train_gates", "mean"), eval_gates=("gates_passed", "mean"))
    return runs, table.reindex(list(runs_by_variant))


def best_run(runs: pd.DataFrame) -> int | None:
    """The id of the best run: the highest success rate, then the most gates, then the fastest three laps
    (missing: no success, no gates, no laps); the first of equals.
    """
    if runs.empty:
        return None
    ranked = runs.assign(s=-runs["success_rate"].fillna(0.0), g=-runs["gates_passed"].fillna(0.0),
                         t=runs["three_lap_time_s"].fillna(1e9))
    return int(ranked.sort_values(["s", "g", "t"], kind="stable").iloc[0]["id"])
