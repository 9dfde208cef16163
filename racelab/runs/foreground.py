"""Performing runs in the calling process (`platform train`): the same store rows, run.json and results as
a worker's, with heartbeats from a thread, so that the run store, `platform runs` and the API see a
foreground training as they see any run.

A training folder (`--run-dir`) holds `recipe.json`: the database and the runs of its stages in order, so
that `platform train --resume FOLDER` finds them again. A plain configuration is one run trained in the
folder itself; a recipe's stages train in `FOLDER/<k>-<stage>`.
"""

from __future__ import annotations

import os
import socket
import threading
import traceback
import uuid
from collections.abc import Callable
from pathlib import Path

from racelab.run_layout import ERROR, RECIPE_RECORD, read_folder_record, write_folder_record
from racelab.runs.executor import last_progress, run_spec, write_result, write_run_spec
from racelab.runs.store import Run, RunStore


def stage_dir(folder: Path, run: Run, count: int) -> Path:
    """Where a run of a training folder writes: the folder for a single run, else `<k>-<stage>` in it."""
    if count == 1:
        return folder
    stage = run.stage or {}
    return folder / f"{int(stage.get('index', 0)) + 1}-{stage.get('name', run.id)}"


def write_recipe_file(folder: Path, store: RunStore, runs: list[Run]) -> None:
    """Record which runs a training folder holds (written before anything trains)."""
    write_folder_record(folder, RECIPE_RECORD, {
        "db": store.url, "runs": [r.id for r in runs],
        "dirs": {str(r.id): str(stage_dir(folder, r, len(runs)).resolve()) for r in runs}})


def read_recipe_file(folder: Path) -> dict | None:
    """The runs of a training folder, if it is one."""
    return read_folder_record(folder, RECIPE_RECORD)


class _Heartbeat(threading.Thread):
    """Sends the run's heartbeat (with its last metrics row) every `interval_s` while the run trains; a
    cancel request interrupts the main thread (the training stops as on Ctrl-C).
    """

    def __init__(self, store: RunStore, run_id: int, worker: str, run_dir: Path, interval_s: float) -> None:
        super().__init__(daemon=True, name=f"heartbeat-{run_id}")
        self.store, self.run_id, self.worker, self.run_dir, self.interval_s = store, run_id, worker, run_dir, interval_s
        self.stopped = threading.Event()
        self.cancelled = False

    def run(self) -> None:
        import _thread

        while not self.stopped.wait(self.interval_s):
            try:
                self.store.heartbeat(self.run_id, self.worker, last_progress(self.run_dir))
                if self.store.cancel_requested(self.run_id):
                    self.cancelled = True
                    _thread.interrupt_main()
                    return
            except Exception:  # noqa: BLE001 - a database hiccup must not end the training
                continue


class Cancelled(Exception):
    """The run was cancelled through the store while it trained in the foreground."""


def perform_here(store: RunStore, run: Run, run_dir: Path, *, heartbeat_s: float = 2.0,
                 perform: Callable[[Path], dict] | None = None) -> Run:
    """Claim the queued run `run` and perform it in this process in `run_dir`; returns the finished run.

    On Ctrl-C the run is handed back to the queue (the folder's checkpoints stay: `--resume` goes on from
    them) and KeyboardInterrupt is raised again; on an error the run is failed with the traceback (a
    recipe's later stages are then cancelled by the store) and the error is raised again.
    """
    if perform is None:
        from racelab.runs.child import perform
    worker = f"{socket.gethostname()}:{os.getpid()}:fg-{uuid.uuid4().hex[:6]}"
    claimed = store.claim_next(worker, run_id=run.id)
    if claimed is None:
        current = store.get(run.id)
        raise RuntimeError(f"run {run.id} is {current.status if current else 'gone'}, not queued")
    run_dir.mkdir(parents=True, exist_ok=True)
    store.set_run_dir(run.id, str(run_dir.resolve()))
    beat = _Heartbeat(store, run.id, worker, run_dir, heartbeat_s)
    try:
        write_run_spec(run_dir, run_spec(store, claimed))
        beat.start()
        results = perform(run_dir)
    except KeyboardInterrupt:
        beat.stopped.set()
        if beat.cancelled:
            store.finish(run.id, worker, status="cancelled", error="cancelled on request")
            raise Cancelled(f"run {run.id} was cancelled") from None
        store.requeue(run.id, worker, "interrupted: `platform train --resume` goes on from its last checkpoint")
        raise
    except BaseException:
        beat.stopped.set()
        error = traceback.format_exc()
        (run_dir / ERROR).write_text(error)
        store.finish(run.id, worker, status="failed", error=error)
        raise
    beat.stopped.set()
    write_result(run_dir, results)
    store.finish(run.id, worker, status="succeeded", results=results)
    return store.get(run.id)
