"""Performing a population in the calling process (`platform train --population-config`): K store runs of
one group trained together by `racelab.train.population.train_population`, each then evaluated by its
run's protocol and finished as a worker finishes a run (run.json, result.json, results in the store).

The training folder holds `population.json` (the database, the group, the member runs and their
directories) and one directory per member, `<k>-<name>`, which is that run's run directory. A member that
fails (NaN) is failed in the store at once, with the reason; the others go on. After an interruption
(Ctrl-C, or a kill -9 of the process) `platform train --resume FOLDER` queues the unfinished members
again and the population goes on from every member's last checkpoint; finished and failed members stay.

A cancel request on any member stops the whole population (one process trains them all): that member is
cancelled, the others are handed back to the queue for a `--resume`.
"""

from __future__ import annotations

import os
import socket
import threading
import traceback
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

from racelab.config import RaceConfig
from racelab.run_layout import (
    EVAL_TRAJECTORY,
    MEMBER_FAILURE,
    MEMBER_PRUNED,
    POPULATION_RECORD,
    read_folder_record,
    write_folder_record,
)
from racelab.runs.executor import last_progress, run_spec, write_result, write_run_spec
from racelab.runs.foreground import Cancelled
from racelab.runs.store import INTERRUPTED, Run, RunStore

PRUNED = "cancelled: its trial was pruned"  # the error of a pruned member's run, as a search's pruned runs


def member_dir(folder: Path, index: int, run: Run) -> Path:
    """Where member `index` (run `run`) of a population's training folder writes."""
    return folder / f"{index + 1}-{run.name}"


def write_population_file(folder: Path, store: RunStore, name: str, runs: list[Run],
                          dirs: dict[int, str] | None = None) -> None:
    """Record which runs a population folder holds (written before anything trains), each run's directory
    its `member_dir` unless `dirs` names it (runs imported from another store keep their folder names).
    """
    dirs = dirs or {r.id: str(member_dir(folder, k, r).resolve()) for k, r in enumerate(runs)}
    write_folder_record(folder, POPULATION_RECORD, {
        "db": store.url, "name": name, "group_id": runs[0].group_id, "runs": [r.id for r in runs],
        "dirs": {str(r.id): dirs[r.id] for r in runs}})


def read_population_file(folder: Path) -> dict | None:
    """The population of a training folder, if it holds one."""
    return read_folder_record(folder, POPULATION_RECORD)


#: The key of a member run's `origin` that names its population's training folder (an absolute path).
FOLDER_KEY = "population_folder"


def new_population_folder(workspace: Path, name: str) -> Path:
    """A fresh training folder for a population called `name` under `workspace` (absolute, so that a search
    resumed from another working directory finds it; unique, so that two stores never share one).
    """
    return workspace.resolve() / f"{name}-{uuid.uuid4().hex[:8]}"


def queue_population(store: RunStore, workspace: Path, name: str, members: list[dict],
                     **queue: Any) -> tuple[Path, list[Run]]:
    """Queue a population called `name` (`RunStore.create_population` of `members` with `queue`'s experiment,
    study, device, evaluation and owner) in a fresh training folder under `workspace` that every member's
    origin names (`FOLDER_KEY`), its record written; returns the folder and the member runs.
    """
    folder = new_population_folder(workspace, name)
    runs = store.create_population(
        members=[{**m, "origin": {**(m.get("origin") or {}), FOLDER_KEY: str(folder)}} for m in members], **queue)
    write_population_file(folder, store, folder.name, runs)
    return folder, runs


def population_folder(store: RunStore, runs: list[Run]) -> Path:
    """The training folder of the population `runs` (member runs that name it in their origin), with its
    record written again from the store if the process that made the runs stopped before writing it.
    """
    folder = Path((runs[0].origin or {})[FOLDER_KEY])
    if read_population_file(folder) is None:
        write_population_file(folder, store, folder.name, runs)
    return folder


class _Heartbeats(threading.Thread):
    """Heartbeats of every member run (with its last metrics row); a cancel request interrupts the main
    thread.
    """

    def __init__(self, store: RunStore, runs: dict[int, Path], worker: str, interval_s: float) -> None:
        super().__init__(daemon=True, name="population-heartbeat")
        self.store, self.runs, self.worker, self.interval_s = store, runs, worker, interval_s
        self.stopped = threading.Event()
        self.cancelled: int | None = None

    def run(self) -> None:
        import _thread

        while not self.stopped.wait(self.interval_s):
            try:
                for run_id, run_dir in list(self.runs.items()):
                    self.store.heartbeat(run_id, self.worker, last_progress(run_dir))
                    if self.store.cancel_requested(run_id):
                        self.cancelled = run_id
                        _thread.interrupt_main()
                        return
            except Exception:  # noqa: BLE001 - a database hiccup must not end the training
                continue


def perform_population_here(store: RunStore, folder: Path, *, heartbeat_s: float = 2.0,
                            log: Callable[[str], None] | None = None,
                            on_iteration: Callable[[int, list[dict]], list[int] | None] | None = None) -> list[Run]:
    """Train the queued members of the population in `folder` together, evaluate each, finish each run;
    returns all member runs as they end. Members already succeeded, failed (with `failure.json`) or
    pruned are not trained again. `on_iteration(it, rows)` (rows of the members trained here, in order)
    may return the indices (into those rows) of members to prune: their runs end cancelled, "pruned".
    """
    from racelab.train.evaluate import evaluate
    from racelab.train.population import train_population
    from racelab.train.trainer import latest_checkpoint

    record = read_population_file(folder)
    if record is None:
        raise FileNotFoundError(f"{folder} holds no {POPULATION_RECORD}")
    runs = [store.get(i) for i in record["runs"]]
    dirs = [Path(record["dirs"][str(r.id)]) for r in runs]
    todo = [k for k, r in enumerate(runs) if r.status == "queued"]
    if not todo:
        return runs
    worker = f"{socket.gethostname()}:{os.getpid()}:fg-{uuid.uuid4().hex[:6]}"
    claimed: dict[int, int] = {}  # run id → member index, while running
    for k in todo:
        if store.claim_next(worker, run_id=runs[k].id) is None:
            current = store.get(runs[k].id)
            raise RuntimeError(f"run {runs[k].id} is {current.status if current else 'gone'}, not queued")
        claimed[runs[k].id] = k
        dirs[k].mkdir(parents=True, exist_ok=True)
        store.set_run_dir(runs[k].id, str(dirs[k]))
        write_run_spec(dirs[k], run_spec(store, store.get(runs[k].id)))
    members = []
    for k in todo:
        cfg = RaceConfig.model_validate(runs[k].config)
        cfg.train.seed = int(runs[k].seed)
        members.append(cfg)
    member_dirs = [dirs[k] for k in todo]
    resume = any(latest_checkpoint(d) is not None or (d / MEMBER_FAILURE).is_file() or (d / MEMBER_PRUNED).is_file()
                 for d in member_dirs)
    beat = _Heartbeats(store, {runs[k].id: dirs[k] for k in todo}, worker, heartbeat_s)

    def failed(j: int, reason: str) -> None:
        run_id = runs[todo[j]].id
        store.finish(run_id, worker, status="failed", error=reason)
        claimed.pop(run_id, None)
        beat.runs.pop(run_id, None)

    try:
        beat.start()
        summaries = train_population(members, member_dirs, resume=resume, log=log, on_failure=failed,
                                     on_iteration=on_iteration)
        for j, summary in enumerate(summaries):
            run = runs[todo[j]]
            if "error" in summary:
                if run.id in claimed:  # a member that had failed before this attempt
                    failed(j, summary["error"])
                continue
            if "pruned_at" in summary:
                store.finish(run.id, worker, status="cancelled",
                             error=f"{PRUNED} at iteration {summary['pruned_at'] + 1}")
                claimed.pop(run.id, None)
                continue
            ev = run.evaluation or {"protocol": "flying", "num_envs": 1}
            result = evaluate(dirs[todo[j]], protocol=ev.get("protocol", "flying"), num_envs=ev.get("num_envs"),
                              device=members[j].train.device, trajectory_path=dirs[todo[j]] / EVAL_TRAJECTORY)
            out = result.to_dict()
            out.pop("per_env_three_lap_s", None)
            out["train"] = summary
            write_result(dirs[todo[j]], out)
            store.finish(run.id, worker, status="succeeded", results=out)
            claimed.pop(run.id, None)
            beat.runs.pop(run.id, None)
    except KeyboardInterrupt:
        beat.stopped.set()
        for run_id in list(claimed):
            if run_id == beat.cancelled:
                store.finish(run_id, worker, status="cancelled", error="cancelled on request")
            else:
                store.requeue(run_id, worker, "interrupted: `platform train --resume` goes on from its last "
                                              "checkpoint")
        if beat.cancelled is not None:
            raise Cancelled(f"run {beat.cancelled} was cancelled; the population's other members can go on "
                            f"with `platform train --resume {folder}`") from None
        raise
    except BaseException:
        beat.stopped.set()
        error = traceback.format_exc()
        for run_id, k in list(claimed.items()):
            (dirs[k] / "error.txt").write_text(error)
            store.finish(run_id, worker, status="failed", error=error)
        raise
    beat.stopped.set()
    return [store.get(r.id) for r in runs]


def resume_population(store: RunStore, folder: Path) -> list[Run]:
    """Queue again the members of `folder` that stopped without finishing (killed while running, handed
    back, cancelled, or failed other than by their own NaN); returns the member runs.
    """
    record = read_population_file(folder)
    if record is None:
        raise FileNotFoundError(f"--resume: {folder} holds no {POPULATION_RECORD}")
    runs = []
    for run_id in record["runs"]:
        run = store.get(run_id)
        if run is None:
            raise FileNotFoundError(f"--resume: run {run_id} of {folder} is not in {store.url}")
        d = Path(record["dirs"][str(run_id)])
        own_failure, pruned = (d / MEMBER_FAILURE).is_file(), (d / MEMBER_PRUNED).is_file()
        # Cancelled by an interrupted command (Ctrl-C of a search or report) goes on; cancelled on request stays.
        interrupted = run.status == "cancelled" and not pruned and (run.error or "").startswith(INTERRUPTED)
        if run.status == "running" or interrupted or (run.status == "failed" and not own_failure):
            store.retry(run_id)
        runs.append(store.get(run_id))
    return runs
