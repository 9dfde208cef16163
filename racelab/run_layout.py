"""The run-directory contract: the name of every file of a run directory (and of a policy folder), and the one
reader and writer of metrics.csv. The trainer, the executor, the API, the reports and the scripts all name
these files through this module.

A run directory holds (who writes each):
    run.json         what the run process is asked to do: configuration, seed, evaluation, a recipe stage and
                     its parent's run directory (the executor, racelab.runs.executor.write_run_spec)
    .owner           which run of which store the folder belongs to (the executor)
    .lock            held by the run's process while it runs (racelab.runs.child)
    worker.log       the run process's output (the executor)
    config.yaml      the fully resolved configuration (the trainer)
    reward.py        the reward program (env.reward.code) as a readable module, when the run has one
    model_<k>.pt     rsl-rl checkpoints: actor, critic, optimiser, iteration k
    events.out.*     TensorBoard logs (rsl-rl's logger)
    metrics.csv      one row per iteration: throughput, losses, episode statistics, curriculum, evaluations
    policy.pt        the final actor with its observation normaliser, TorchScript (36-D obs → 4 actions)
    policy_eval.pt   the policy an evaluation during training flies, while it flies
    policy_best.pt   with train.eval_interval: the best actor of the evaluations during training,
    best.json        its iteration and evaluation
    train.json       summary: iterations, wall time, env steps, steps/s, device, the per-action std
    fork.json        for a run forked from another (racelab.train.fork): the source run, its checkpoint,
                     iteration; for a fork of an actor alone (a policy folder) also the critic warm-up and std
    eval.npz         the flights of the evaluation after training (racelab.train.evaluate)
    result.json      the results of a run that succeeded: evaluation and training summary (racelab.runs.child)
    error.txt        the traceback of a run that failed
    failure.json     a population member that failed alone (NaN): its iteration and the reason
    pruned.json      a population member stopped by its search's pruner: the iteration
A recipe trained in the foreground keeps its stages' run directories in one folder with recipe.json; a
population (racelab.runs.population) its members' run directories in one folder with population.json.

A policy folder (`platform export`, racelab.report.policy_folder) holds policy.pt, policy.onnx, config.yaml,
train.json, reward.py, lineage.json, eval.json, eval-<protocol>.npz, metrics-summary.csv.gz and
training-curve.png (older committed folders: metrics.csv.gz).
"""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import pandas as pd

# ---------------------------------------------------------------------------------------------- run directory
RUN_SPEC = "run.json"
OWNER_MARKER = ".owner"
LOCK = ".lock"
WORKER_LOG = "worker.log"
CONFIG = "config.yaml"
REWARD_PROGRAM = "reward.py"
METRICS = "metrics.csv"
POLICY = "policy.pt"
POLICY_EVAL = "policy_eval.pt"
POLICY_BEST = "policy_best.pt"
BEST = "best.json"
TRAIN_SUMMARY = "train.json"
FORK_RECORD = "fork.json"
EVAL_TRAJECTORY = "eval.npz"
RESULT = "result.json"
ERROR = "error.txt"
#: Where an attempt's outcome lies; a new attempt removes the old one's first.
OUTCOME_FILES = (RESULT, ERROR)
#: The folder of a recipe trained in the foreground: its stages' run directories and this record.
RECIPE_RECORD = "recipe.json"
#: The folder of a population: its members' run directories and this record.
POPULATION_RECORD = "population.json"
#: A population member that failed alone (NaN) or was pruned: {"iteration", "error"} / {"iteration"}.
MEMBER_FAILURE = "failure.json"
MEMBER_PRUNED = "pruned.json"
CHECKPOINT_GLOB = "model_*.pt"
_CHECKPOINT = re.compile(r"model_(\d+)\.pt")

# ---------------------------------------------------------------------------------------------- policy folder
POLICY_ONNX = "policy.onnx"
LINEAGE = "lineage.json"
EVALUATIONS = "eval.json"
METRICS_SUMMARY = "metrics-summary.csv.gz"
TRAINING_CURVE = "training-curve.png"
#: The full metrics of a policy folder committed before the summary existed.
METRICS_GZ = "metrics.csv.gz"


def checkpoint_name(iteration: int) -> str:
    """The file name of the checkpoint after iteration `iteration` (0-based, as rsl-rl counts)."""
    return f"model_{iteration}.pt"


def checkpoint_iteration(name: str) -> int | None:
    """The iteration of a checkpoint's file name, None for any other file."""
    m = _CHECKPOINT.fullmatch(name)
    return int(m.group(1)) if m else None


def evaluation_trajectory(protocol: str) -> str:
    """The flights of one protocol's evaluation, as `platform eval` and a policy folder name them."""
    return f"eval-{protocol}.npz"


# ---------------------------------------------------------------------------------------------- metrics.csv
def write_folder_record(folder: Path, name: str, record: dict[str, Any]) -> None:
    """Write a training folder's record (`RECIPE_RECORD`, `POPULATION_RECORD`: the database, the runs and their
    directories) at once, so a crash leaves the old record or the new one, never half of one.
    """
    folder.mkdir(parents=True, exist_ok=True)
    tmp = folder / (name + ".tmp")
    tmp.write_text(json.dumps(record, indent=2))
    tmp.replace(folder / name)


def read_folder_record(folder: Path, name: str) -> dict[str, Any] | None:
    """A training folder's record `name`, if the folder holds one."""
    path = Path(folder) / name
    return json.loads(path.read_text()) if path.is_file() else None


def read_metrics(path: str | Path) -> pd.DataFrame:
    """A metrics file as numbers: one row per line of the file, in file order, one float column per header column,
    in header order; empty (and non-numeric) cells are NaN.

    `path` is a run directory or policy folder (its metrics.csv), or a metrics.csv, or a gzipped one (`.gz`).
    No file yet (a run that has not started) is an empty frame without columns; a file without an
    `iteration` column is a ValueError naming it. A number the trainer wrote (Python's repr of a float) reads
    back as that float.
    """
    import pandas as pd  # here, not at the top: most importers only want the names (a run process, the API)

    path = Path(path)
    if path.is_dir():
        path = path / METRICS
    if not path.is_file():
        return pd.DataFrame()
    try:  # only an empty cell is missing
        frame = pd.read_csv(path, keep_default_na=False, na_values=[""])
    except pd.errors.EmptyDataError:
        return pd.DataFrame()
    if "iteration" not in frame.columns:
        raise ValueError(f"{path}: no 'iteration' column; is this a racelab metrics.csv?")
    for name in frame.columns:
        if not pd.api.types.is_numeric_dtype(frame[name]):  # a column with text in it
            frame[name] = pd.to_numeric(frame[name], errors="coerce")
    return frame.astype(float)


def by_iteration(metrics: pd.DataFrame) -> pd.DataFrame:
    """One row per iteration, in order: a resumed run's file repeats the iterations trained again, and the last
    row of each wins. Rows without an iteration are dropped.
    """
    if metrics.empty:
        return metrics
    kept = metrics.dropna(subset=["iteration"]).drop_duplicates("iteration", keep="last")
    return kept.sort_values("iteration", kind="stable").reset_index(drop=True)


def last_logged(metrics: pd.DataFrame, columns: tuple[str, ...]) -> dict[str, float]:
    """The last value each of `columns` was logged with (the last row where it is not empty); columns never
    logged are left out.
    """
    found = {}
    for column in columns:
        if column in metrics.columns and len(logged := metrics[column].dropna()):
            found[column] = float(logged.iloc[-1])
    return found


class MetricsFile:
    """metrics.csv as the trainer writes it: a row appended per iteration, a column added where a row brings a
    new key (the file is rewritten with the wider header), the rows from an iteration on dropped on a resume.
    Cells are written as Python's str() writes the row's values; a dropped or rewritten row keeps its text.

    Args:
        path: The file (it may exist: a resumed or forked run goes on with its rows).
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.columns: list[str] | None = None
        if self.path.exists():
            with self.path.open() as f:
                self.columns = next(csv.reader(f), None)

    def append(self, row: dict[str, Any]) -> None:
        """Append one row (missing columns empty)."""
        new_file = self.columns is None
        if new_file:
            self.columns = list(row)
        added = [k for k in row if k not in self.columns]
        if added:  # a key that appeared later (e.g. a curriculum stage's first log)
            self.columns.extend(added)
            if self.path.exists():
                self._write(self._rows())
        with self.path.open("a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=self.columns, restval="")
            if new_file:
                writer.writeheader()
            writer.writerow(row)

    def truncate(self, iteration: int) -> dict[str, str] | None:
        """Drop the rows of `iteration` and after; returns the last row kept (its cells as text), if any."""
        rows = self._rows()
        kept = [r for r in rows if int(r["iteration"]) < iteration]
        if len(kept) < len(rows):
            self._write(kept)
        return kept[-1] if kept else None

    def _rows(self) -> list[dict[str, str]]:
        if not self.path.exists():
            return []
        with self.path.open() as f:
            return list(csv.DictReader(f))

    def _write(self, rows: list[dict[str, str]]) -> None:
        """Rewrite the file with the current header and `rows`."""
        with self.path.open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=self.columns, restval="")
            writer.writeheader()
            writer.writerows(rows)
