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


def wall_time_s(runs: Iterable[Run], metrics: Mapping[int, pd.DataFrame]) -> tuple[float | None, float]:
    """How long the runs took (training and evaluation) by the run store's times, and the part of it from
    before a resume: (seconds, seconds before a resume); None without a finished run.

    The store's span of a run is its last attempt (claimed → finished); the spans are united, so runs
    trained side by side (a population's members, `--slots`) count once. A run that went on from a
    checkpoint (`results["train"]["start_iteration"]` > 0) adds the training its metrics.csv (`metrics`, by
    run id) records before that iteration: the cumulative `wall_s` of the last row kept, once per run
    trained alone and once per population (its members trained together, in one process), unless one of
    the population's members finished in the earlier attempt: its span holds that training already.
    """
    runs = list(runs)
    spans = sorted((r.started_at, r.finished_at) for r in runs if r.started_at is not None and r.finished_at)
    if not spans:
        return None, 0.0
    total = 0.0
    start, end = spans[0]
    for s, e in spans[1:]:
        if s > end:
            total += (end - start).total_seconds()
            start, end = s, e
        else:
            end = max(end, e)
    total += (end - start).total_seconds()
    before: dict[tuple[str, int], float] = {}
    covered = set()  # populations with a member that trained from iteration 0 in its last attempt
    for r in runs:
        first = int(((r.results or {}).get("train") or {}).get("start_iteration") or 0)
        key = ("group", r.group_id) if r.group_id is not None else ("run", r.id)
        frame = metrics.get(r.id, pd.DataFrame())
        if first <= 0:
            if r.results and r.results.get("train"):
                covered.add(key)
            continue
        if r.finished_at is None or "wall_s" not in frame.columns:
            continue
        kept = frame.loc[frame["iteration"] < first, "wall_s"].dropna()
        if not kept.empty:
            before[key] = max(before.get(key, 0.0), float(kept.iloc[-1]))
    earlier = sum(v for k, v in before.items() if k not in covered)
    return total + earlier, earlier
