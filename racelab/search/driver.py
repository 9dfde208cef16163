"""The loop of every command that queues runs and waits for them (the Optuna search, the reward-code search, the
ablations): queue runs → let the embedded executor perform them → settle what finished → stop.

A `RunDriver` holds the command's embedded executor (none where separate `platform worker`s serve the store)
and its live progress. Inside `with driver.running(...)`, `driver.wait(settle)` polls the executor and calls
`settle` until it says the command's runs are done. Interrupted (Ctrl-C: KeyboardInterrupt), the driver stops
the executor (its running runs are killed and handed back to the queue), cancels the runs of its owner that had
not finished with an error starting with INTERRUPTED, says how to go on, and lets the KeyboardInterrupt through;
the same command run again queues those runs again (`RunStore.requeue_interrupted`) and training goes on from
their last checkpoints.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from racelab.runs import Run, RunStore
from racelab.runs.executor import Executor
from racelab.runs.executors import make_executor
from racelab.runs.progress import RunProgress
from racelab.runs.store import INTERRUPTED


class RunDriver:
    """Drives the runs one command queued, owned by `owner`, through an embedded executor.

    Args:
        store: The run store.
        owner: The `owner` of the command's runs: the embedded executor claims only these.
        name: The executor's worker name in the store (runs it left running are found by it).
        title: The live progress's title.
        slots: Runs at a time.
        workspace: Folder of the run directories.
        embedded_worker: Perform the runs here; False leaves them to separate workers on the same store.
        executor: The embedded executor's options (`racelab.runs.executor.make_executor`: {"executor": "ray",
            "address": …}).
        poll_s: Seconds between rounds.
    """

    def __init__(self, store: RunStore, *, owner: str, name: str, title: str, slots: int = 1,
                 workspace: Path | None = None, embedded_worker: bool = True, executor: dict[str, Any] | None = None,
                 poll_s: float = 2.0) -> None:
        self.store = store
        self.owner = owner
        self.slots = slots
        self.poll_s = poll_s
        self.worker: Executor | None = (
            make_executor(store, slots=slots, workspace=workspace, name=name, owner=owner, **(executor or {}))
            if embedded_worker else None)
        self.progress = RunProgress(title)
        self._stopped = False

    def requeue_orphans(self, runs: Iterable[Run | None]) -> list[int]:
        """Runs among `runs` still marked running by this command's executor of an earlier process (killed
        before it could hand them back): queued again; returns their ids.
        """
        if self.worker is None:
            return []
        again = []
        for run in runs:
            if run is not None and run.status == "running" and run.worker == self.worker.name:
                self.store.requeue(run.id, run.worker, "requeued: the search resumed")
                again.append(run.id)
        return again

    def wait(self, settle: Callable[[], bool], *, queue: Callable[[], None] | None = None,
             show: Callable[[RunProgress], None] | None = None) -> None:
        """One round after another until `settle()` says the runs waited for are done: `queue()` (queue more
        runs), the executor's poll (outcomes, heartbeats, claims), `settle()`, `show(progress)`, a pause.
        """
        while True:
            if queue is not None:
                queue()
            if self.worker is not None:
                self.worker.poll()
            if settle():
                return
            if show is not None:
                show(self.progress)
            time.sleep(self.poll_s)

    @contextmanager
    def running(self, *, what: str, stopped: str, again: str, run_ids: list[int] | None = None) -> Iterator[RunDriver]:
        """The command's live part: the progress is shown, and the executor is stopped on the way out.
        Interrupted, the owner's runs that had not finished (of `run_ids`, when given) are cancelled with the
        error "interrupted: `stopped`", and stderr says "cancelled N `what` that had not finished …; run the same
        command again to `again`".
        """
        try:
            with self.progress:
                yield self
        except KeyboardInterrupt:
            self.stop()
            cancelled = self.store.cancel_pending(owner=self.owner, run_ids=run_ids, reason=f"{INTERRUPTED} {stopped}")
            print(f"\ninterrupted: cancelled {len(cancelled)} {what} that had not finished"
                  + (f" ({', '.join(map(str, cancelled))})" if cancelled else "")
                  + f"; run the same command again to {again}", file=sys.stderr, flush=True)
            raise
        finally:
            self.stop()

    def stop(self) -> None:
        """Stop the embedded executor (once): its running runs are killed and handed back to the queue."""
        if self.worker is not None and not self._stopped:
            self._stopped = True
            self.worker.stop()
            self.worker.serve()
            self.worker.close()
