"""Local executor / worker: claims queued runs and performs each in its own process.

One `Worker` has `slots` concurrent child processes. Each loop: requeue or fail runs whose worker stopped
sending heartbeats; claim queued runs into free slots; for each child, send a heartbeat (with the last
training iteration as progress), honour cancellation (kill the child, mark cancelled), and on exit record
succeeded (results from `result.json`) or failed (the traceback from `error.txt`, else the exit code or
signal and the tail of the child's output). A crash or out-of-memory kill of a child never takes the
worker down.
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

from racelab.runs.store import Run, RunStore, default_workspace


@dataclass
class _Child:
    run: Run
    run_dir: Path
    proc: subprocess.Popen
    log_path: Path


def run_directory(workspace: Path, run: Run, db_url: str = "") -> Path:
    """Where a run writes its files: <workspace>/<id>-<name>, unless that folder belongs to another run
    (the same id in another database sharing the workspace): then <id>-<name>-<hash of the run's identity>.
    Reusing it would resume the other run's checkpoints as if they were this run's.
    """
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in run.name)[:80]
    plain = workspace / f"{run.id:06d}-{safe}"
    owner = _owner(run, db_url)
    marker = plain / ".owner"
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
    """The last row of the run's metrics.csv (iteration and a few statistics), if any."""
    path = run_dir / "metrics.csv"
    if not path.exists():
        return None
    try:
        with path.open() as f:
            rows = list(csv.DictReader(f))
    except (OSError, csv.Error):
        return None
    if not rows:
        return None
    row = rows[-1]
    keep = ("iteration", "wall_s", "env_steps", "steps_per_s", "mean_reward", "Episode/gates_passed")
    return {k: (float(row[k]) if row.get(k) not in (None, "") else None) for k in keep if k in row}


class Worker:
    """Performs queued runs of one run store.

    Args:
        store: The run store.
        slots: Runs at a time (each gets 1/slots of the usable cores as its thread count unless OMP_NUM_THREADS or
            MKL_NUM_THREADS is set).
        device: Only claim runs for this device ("cpu", "cuda", …); None claims any.
        workspace: Folder of the run directories.
        heartbeat_s: Seconds between heartbeats.
        stale_s: A running run without a heartbeat for this long is requeued (its worker died).
        name: Worker name in the store (default host:pid:random).
        owner: Only claim runs queued by this owner (a command's embedded worker); None claims any.
    """

    def __init__(
        self,
        store: RunStore,
        *,
        slots: int = 1,
        device: str | None = None,
        workspace: Path | None = None,
        heartbeat_s: float = 2.0,
        stale_s: float = 60.0,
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
        self.name = name or f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:6]}"
        self.owner = owner
        self.children: dict[int, _Child] = {}
        self._stop = False

    def stop(self) -> None:
        """Finish the current poll and return from `serve`; running children are stopped and requeued."""
        self._stop = True

    # ------------------------------------------------------------------ one run
    def _start(self, run: Run) -> None:
        run_dir = run_directory(self.workspace, run, self.store.url)
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / ".owner").write_text(_owner(run, self.store.url))
        for stale in ("result.json", "error.txt"):
            (run_dir / stale).unlink(missing_ok=True)
        (run_dir / "run.json").write_text(json.dumps(run_spec(self.store, run), indent=2))
        self.store.set_run_dir(run.id, str(run_dir))
        log_path = run_dir / "worker.log"
        log = log_path.open("ab")
        proc = subprocess.Popen(
            [sys.executable, "-m", "racelab.runs.child", str(run_dir)],
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # its own process group: a kill reaches its helpers too
            env={**child_environment(self.slots), WORKER_PID_ENV: str(os.getpid())},
        )
        log.close()
        self.children[run.id] = _Child(run=run, run_dir=run_dir, proc=proc, log_path=log_path)
        print(f"[worker {self.name}] run {run.id} ({run.name}) started, pid {proc.pid}, dir {run_dir}", flush=True)

    def _kill(self, child: _Child) -> None:
        try:
            os.killpg(child.proc.pid, signal.SIGTERM)
            child.proc.wait(timeout=10)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            try:
                os.killpg(child.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            child.proc.wait()

    def _finish(self, child: _Child) -> None:
        code = child.proc.returncode
        result_path, error_path = child.run_dir / "result.json", child.run_dir / "error.txt"
        if code == 0 and result_path.exists():
            results = json.loads(result_path.read_text())
            self.store.finish(child.run.id, self.name, status="succeeded", results=results)
            print(f"[worker {self.name}] run {child.run.id} succeeded: "
                  f"three laps {results.get('three_lap_time_s')}, gates {results.get('gates_passed_mean')}", flush=True)
            return
        if error_path.exists():
            error = error_path.read_text()
        else:
            how = f"killed by signal {-code}" if code is not None and code < 0 else f"exit code {code}"
            tail = child.log_path.read_text(errors="replace")[-3000:] if child.log_path.exists() else ""
            error = f"run process died ({how}); last output:\n{tail}"
        self.store.finish(child.run.id, self.name, status="failed", error=error)
        print(f"[worker {self.name}] run {child.run.id} failed: {error.strip().splitlines()[-1]}", flush=True)

    # ------------------------------------------------------------------ the loop
    def poll(self) -> None:
        """One round: reap stale runs, watch children, fill free slots."""
        self.store.reap_stale(timeout_s=self.stale_s)
        for run_id, child in list(self.children.items()):
            if child.proc.poll() is not None:
                self._finish(child)
                del self.children[run_id]
                continue
            if self.store.cancel_requested(run_id):
                self._kill(child)
                self.store.finish(run_id, self.name, status="cancelled", error="cancelled on request")
                print(f"[worker {self.name}] run {run_id} cancelled", flush=True)
                del self.children[run_id]
                continue
            if not self.store.heartbeat(run_id, self.name, last_progress(child.run_dir)):
                # The store no longer has this run as ours (reaped as stale): stop doing the work twice.
                self._kill(child)
                del self.children[run_id]
        while len(self.children) < self.slots and not self._stop:
            run = self.store.claim_next(self.name, device=self.device, owner=self.owner)
            if run is None:
                break
            try:
                self._start(run)
            except Exception as exc:  # noqa: BLE001 - a run that cannot start fails alone, with the reason
                self.store.finish(run.id, self.name, status="failed", error=f"could not start: {exc}")
                print(f"[worker {self.name}] run {run.id} could not start: {exc}", flush=True)

    def _store_idle(self) -> bool:
        """No run queued, and none running anywhere (a running one may yet be requeued from a dead worker);
        for a worker with an owner, no run of its owner.
        """
        return not any(self.store.list(status=status, owner=self.owner, limit=1)[1] for status in ("queued", "running"))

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
                self._kill(child)
                self.store.requeue(run_id, self.name, "requeued: its worker stopped")
            self.children.clear()
