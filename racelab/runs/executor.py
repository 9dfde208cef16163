"""Executors: claim queued runs from the store and perform each in its own process.

`Executor` is the loop every executor shares. Each round: for each run in flight, record its outcome once it
ended (succeeded with the results of `result.json`, failed with the traceback of `error.txt`, else the exit
code or signal and the tail of its output), honour cancellation (kill it, mark cancelled), or send a heartbeat
(with the last training iteration as progress); requeue or fail runs whose worker stopped sending heartbeats;
then claim queued runs into free slots. Subclasses only say how to start a run, whether it has
ended, and how to kill it: `Worker` here runs `python -m racelab.runs.child RUN_DIR` as a local process;
`racelab.runs.ray_executor.RayExecutor` runs the same child as a Ray task somewhere in a Ray cluster. A crash
or out-of-memory kill of a run never takes the executor down.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from racelab.run_layout import ERROR, OUTCOME_FILES, OWNER_MARKER, RESULT, RUN_SPEC, WORKER_LOG, read_metrics
from racelab.runs.store import Run, RunStore, default_workspace


@dataclass
class _Child:
    """A run in flight: `handle` is what the executor started (a process, a Ray task)."""

    run: Run
    run_dir: Path | None
    handle: Any
    log_path: Path | None = None
    info: dict = field(default_factory=dict)

    @property
    def proc(self) -> Any:
        """The local worker's child process (its handle)."""
        return self.handle


@dataclass(frozen=True)
class Outcome:
    """How a run ended. `status` "retry": its executor lost it (not the run's fault): it is queued again for
    another attempt, or failed with `error` once it has used its attempts.
    """

    status: str  # succeeded | failed | retry
    results: dict | None = None
    error: str | None = None


def run_directory(workspace: Path, run: Run, db_url: str = "") -> Path:
    """Where a run writes its files: <workspace>/<id>-<name>, unless that folder belongs to another run
    (the same id in another database sharing the workspace): then <id>-<name>-<hash of the run's identity>.
    Reusing it would resume the other run's checkpoints as if they were this run's.
    """
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in run.name)[:80]
    plain = workspace / f"{run.id:06d}-{safe}"
    owner = _owner(run, db_url)
    marker = plain / OWNER_MARKER
    # A folder made before the markers existed is ours if the store recorded it for this run.
    ours = marker.read_text() == owner if marker.exists() else run.run_dir == str(plain)
    if not plain.exists() or ours:
        return plain
    return workspace / f"{run.id:06d}-{safe}-{hashlib.sha1(owner.encode()).hexdigest()[:8]}"


def run_spec(store: RunStore, run: Run) -> dict:
    """What the run process needs (run.json): the configuration, the seed, the evaluation, and for a
    recipe's stage the stage and its parent's run directory.
    """
    spec = {"id": run.id, "config": run.config, "seed": run.seed,
            "evaluation": run.evaluation or {"protocol": "flying", "num_envs": 1}}
    if run.stage is not None:
        spec["stage"] = run.stage
    if run.parent_id is not None:
        parent = store.get(run.parent_id)
        if parent is None or parent.status != "succeeded" or not parent.run_dir:
            raise RuntimeError(f"run {run.id}: its parent run {run.parent_id} has not succeeded")
        spec["parent_run_dir"] = parent.run_dir
    elif (run.origin or {}).get("fork_of"):  # `platform train --fork`: a run directory outside the store
        spec["parent_run_dir"] = run.origin["fork_of"]
    return spec


def _owner(run: Run, db_url: str) -> str:
    created = run.created_at.isoformat() if run.created_at else ""
    return f"{db_url}|{run.id}|{created}"


def prepare_run_dir(workspace: Path, run: Run, db_url: str, spec: dict) -> Path:
    """Make (or reuse, with its checkpoints) the run's directory and write `run.json` (`spec`, made by
    `run_spec` where the store is at hand) for the child.
    """
    run_dir = run_directory(workspace, run, db_url)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / OWNER_MARKER).write_text(_owner(run, db_url))
    write_run_spec(run_dir, spec)
    return run_dir


def write_run_spec(run_dir: Path, spec: dict) -> None:
    """Write `run.json` into `run_dir` (made if missing) and drop an earlier attempt's result.json and
    error.txt, so that only this attempt's outcome is read back.
    """
    run_dir.mkdir(parents=True, exist_ok=True)
    for stale in OUTCOME_FILES:
        (run_dir / stale).unlink(missing_ok=True)
    (run_dir / RUN_SPEC).write_text(json.dumps(spec, indent=2))


def write_result(run_dir: Path, results: dict) -> None:
    """Write a finished run's `result.json` whole (a temporary file renamed), as `read_outcome` reads it."""
    tmp = run_dir / (RESULT + ".tmp")
    tmp.write_text(json.dumps(results, indent=2))
    tmp.replace(run_dir / RESULT)


def child_command(run_dir: Path) -> list[str]:
    """The command line of a run's process."""
    return [sys.executable, "-m", "racelab.runs.child", str(run_dir)]


def read_outcome(run_dir: Path, code: int | None, log_path: Path | None) -> Outcome:
    """The outcome of a child that exited with `code`: its results, its traceback, or how it died."""
    result_path, error_path = run_dir / RESULT, run_dir / ERROR
    if code == 0 and result_path.exists():
        return Outcome("succeeded", results=json.loads(result_path.read_text()))
    if error_path.exists():
        return Outcome("failed", error=error_path.read_text())
    how = f"killed by signal {-code}" if code is not None and code < 0 else f"exit code {code}"
    tail = log_path.read_text(errors="replace")[-3000:] if log_path is not None and log_path.exists() else ""
    return Outcome("failed", error=f"run process died ({how}); last output:\n{tail}")


#: Set in each child's environment: the worker's pid, which the child stops without (racelab.runs.child).
WORKER_PID_ENV = "RACELAB_WORKER_PID"
#: Thread-count variables a child's numerical libraries read at start-up (torch's intra-op pool is OpenMP).
THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS")


def usable_cpus() -> int:
    """Cores this process may run on: its CPU affinity where the OS has one, else all of the machine's."""
    try:
        return len(os.sched_getaffinity(0)) or 1
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def child_environment(slots: int, base: dict[str, str] | None = None, cpus: int | None = None) -> dict[str, str]:
    """The environment of a run process: `base` (default os.environ), unbuffered output, and, when several
    runs share the machine and the user has set no thread count, an equal share of the CPU cores each.

    Every torch process otherwise starts one thread per core: two trainings on two cores then run four
    busy threads and each ran at 44 % of its speed (3.7k against 8.4k env steps/s, docs/PERFORMANCE.md).
    The share is of the cores this process may use (a container's or taskset's CPU set), fixed by `slots`
    rather than by how many runs are live.
    """
    env = dict(os.environ if base is None else base)
    env["PYTHONUNBUFFERED"] = "1"
    if slots > 1 and not any(env.get(v) for v in THREAD_VARS):
        share = str(max(1, (cpus or usable_cpus()) // slots))
        for v in THREAD_VARS:
            env[v] = share
    return env


def last_progress(run_dir: Path) -> dict | None:
    """The last row of the run's metrics.csv (iteration and a few statistics), if any; None also while the file
    cannot be read whole (the trainer rewriting it).
    """
    try:
        metrics = read_metrics(run_dir)
    except (OSError, ValueError):
        return None
    if metrics.empty:
        return None
    row = metrics.iloc[-1]
    keep = ("iteration", "wall_s", "env_steps", "steps_per_s", "mean_reward", "Episode/gates_passed")
    return {k: (None if math.isnan(row[k]) else float(row[k])) for k in keep if k in metrics.columns}


class Executor:
    """Performs queued runs of one run store: the claim / heartbeat / cancel / finish loop of every executor.

    Subclasses implement `_launch` (start a claimed run), `_outcome` (None while it runs, else how it
    ended), `_terminate` (kill it) and may refine `_claim` (which runs fit) and `_progress`.

    Args:
        store: The run store.
        slots: Runs at a time.
        device: Only claim runs for this device ("cpu", "cuda", …); None claims any.
        workspace: Folder of the run directories.
        heartbeat_s: Seconds between heartbeats.
        stale_s: A running run without a heartbeat for this long is requeued (its worker died).
        max_attempts: Attempts of a run whose worker died (or whose executor lost it) before it is failed.
        name: Worker name in the store (default host:pid:random).
        owner: Only claim runs queued by this owner (a command's embedded worker); None claims any.
    """

    #: Recorded as the placement's "executor".
    kind = "local"

    def __init__(
        self,
        store: RunStore,
        *,
        slots: int = 1,
        device: str | None = None,
        workspace: Path | None = None,
        heartbeat_s: float = 2.0,
        stale_s: float = 60.0,
        max_attempts: int = 2,
        name: str | None = None,
        owner: str | None = None,
    ) -> None:
        if slots < 1:
            raise ValueError("slots must be at least 1")
        self.store = store
        self.slots = slots
        self.device = device
        self.workspace = Path(workspace or default_workspace())
        self.workspace.mkdir(parents=True, exist_ok=True)
        self.heartbeat_s = heartbeat_s
        self.stale_s = stale_s
        self.max_attempts = max_attempts
        self.name = name or f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:6]}"
        self.owner = owner
        self.children: dict[int, _Child] = {}
        self._stop = False

    def stop(self) -> None:
        """Finish the current poll and return from `serve`; running children are stopped and requeued."""
        self._stop = True

    def close(self) -> None:
        """Release what the executor holds beyond its runs (a cluster connection); after the last `serve`."""

    def describe(self) -> str:
        """One line for the log: what performs the runs."""
        return f"{self.slots} slot(s)"

    def _log(self, message: str) -> None:
        print(f"[worker {self.name}] {message}", flush=True)

    # ------------------------------------------------------------------ what differs between executors
    def _launch(self, run: Run) -> _Child:
        raise NotImplementedError

    def _outcome(self, child: _Child) -> Outcome | None:
        raise NotImplementedError

    def _terminate(self, child: _Child) -> None:
        raise NotImplementedError

    def _claim(self) -> Run | None:
        """Claim the next queued run this executor can perform (None: none now)."""
        return self.store.claim_next(self.name, device=self.device, owner=self.owner)

    def _progress(self, child: _Child) -> dict | None:
        return last_progress(child.run_dir) if child.run_dir is not None else None

    # ------------------------------------------------------------------ the loop
    def _record(self, child: _Child, outcome: Outcome) -> None:
        run_id = child.run.id
        if outcome.status == "succeeded":
            results = outcome.results or {}
            self.store.finish(run_id, self.name, status="succeeded", results=results)
            self._log(f"run {run_id} succeeded: three laps {results.get('three_lap_time_s')}, "
                      f"gates {results.get('gates_passed_mean')}")
            return
        error = outcome.error or "no error recorded"
        if outcome.status == "retry":
            attempts = (self.store.get(run_id) or child.run).attempts
            if attempts < self.max_attempts:
                self.store.requeue(run_id, self.name, f"requeued after attempt {attempts}: {error}")
                self._log(f"run {run_id} requeued (attempt {attempts} of {self.max_attempts}): {error}")
                return
            error = f"{error} (after {attempts} attempts)"
        self.store.finish(run_id, self.name, status="failed", error=error)
        self._log(f"run {run_id} failed: {error.strip().splitlines()[-1]}")

    def poll(self) -> None:
        """One round: watch children (outcomes, cancellation, heartbeats), reap stale runs, fill free slots."""
        for run_id, child in list(self.children.items()):
            outcome = self._outcome(child)
            if outcome is not None:
                self._record(child, outcome)
                del self.children[run_id]
                continue
            if self.store.cancel_requested(run_id):
                self._terminate(child)
                self.store.finish(run_id, self.name, status="cancelled", error="cancelled on request")
                self._log(f"run {run_id} cancelled")
                del self.children[run_id]
                continue
            if not self.store.heartbeat(run_id, self.name, self._progress(child)):
                # The store no longer has this run as ours (reaped as stale): stop doing the work twice.
                self._terminate(child)
                del self.children[run_id]
        # After our own heartbeats: a slow round (a loaded machine, a slow database) never reaps our own runs.
        self.store.reap_stale(timeout_s=self.stale_s, max_attempts=self.max_attempts)
        while len(self.children) < self.slots and not self._stop:
            run = self._claim()
            if run is None:
                break
            if (run.progress or {}).get("waiting"):  # why it waited (racelab.runs.ray_executor): no longer so
                self.store.set_waiting(run.id, None)
            try:
                self.children[run.id] = self._launch(run)
            except Exception as exc:  # a run that cannot even start is failed, the executor goes on
                self.store.finish(run.id, self.name, status="failed", error=f"could not start: {exc!r}")
                self._log(f"run {run.id} could not start: {exc!r}")

    def _store_idle(self) -> bool:
        """No run queued that this executor may claim, and none running anywhere (a running one may yet be
        requeued from a dead worker); for a worker with an owner, no run of its owner. A foreground
        training's runs (`platform train`) are its own and do not keep a worker busy.
        """
        if self.store.list(status="running", owner=self.owner, limit=1)[1]:
            return False
        queued, _ = self.store.list(status="queued", owner=self.owner, limit=1000)
        return all(r.in_foreground for r in queued)

    def serve(self, *, until_idle: bool = False, poll_s: float | None = None) -> None:
        """Poll until `stop()` (or, with `until_idle`, until the store has no queued or running run)."""
        poll_s = self.heartbeat_s if poll_s is None else poll_s
        try:
            while not self._stop:
                self.poll()
                if until_idle and not self.children and self._store_idle():
                    return
                time.sleep(poll_s)
        finally:
            for run_id, child in list(self.children.items()):
                self._terminate(child)
                self.store.requeue(run_id, self.name, "requeued: its worker stopped")
            self.children.clear()


class Worker(Executor):
    """The local executor: performs queued runs of one run store in child processes of this one.

    Args:
        store: The run store.
        slots: Runs at a time (each gets 1/slots of the usable cores as its thread count unless OMP_NUM_THREADS or
            MKL_NUM_THREADS is set).
        device, workspace, heartbeat_s, stale_s, max_attempts, name: as `Executor`'s.
    """

    kind = "local"

    def _launch(self, run: Run) -> _Child:
        run_dir = prepare_run_dir(self.workspace, run, self.store.url, run_spec(self.store, run))
        self.store.set_run_dir(run.id, str(run_dir))
        self.store.set_placement(run.id, {"executor": self.kind, "node": socket.gethostname(),
                                          "worker_pid": os.getpid()})
        log_path = run_dir / WORKER_LOG
        log = log_path.open("ab")
        proc = subprocess.Popen(
            child_command(run_dir),
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # its own process group: a kill reaches its helpers too
            env={**child_environment(self.slots), WORKER_PID_ENV: str(os.getpid())},
        )
        log.close()
        self._log(f"run {run.id} ({run.name}) started, pid {proc.pid}, dir {run_dir}")
        return _Child(run=run, run_dir=run_dir, handle=proc, log_path=log_path)

    def _outcome(self, child: _Child) -> Outcome | None:
        code = child.proc.poll()
        if code is None:
            return None
        return read_outcome(child.run_dir, code, child.log_path)

    def _terminate(self, child: _Child) -> None:
        kill_process_group(child.proc)


def kill_process_group(proc: subprocess.Popen, grace_s: float = 10.0) -> None:
    """SIGTERM the process group of `proc` (started with its own session), SIGKILL after `grace_s`."""
    try:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=grace_s)
    except (ProcessLookupError, subprocess.TimeoutExpired):
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait()


class ExecutorError(ValueError):
    """An executor that cannot be made as asked (unknown name, options it does not take, Ray missing or its
    cluster unreachable): the message says what to do.
    """
