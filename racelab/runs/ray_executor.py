"""The Ray executor: performs queued runs of the run store as Ray tasks, anywhere in a Ray cluster.

The loop is `Executor`'s (claim, heartbeat, cancel, finish, stale-run recovery), run by the driver: the process
of `platform worker --executor ray` (or of a search or server with an embedded executor). Each claimed run
becomes one Ray task that declares its resources (`cpus_per_run`, and `gpus_per_run` of a card for a run on a
CUDA device: a fraction lets several runs share one). The task does what the local worker does: it makes the
run directory under the workspace on its node, runs `python -m racelab.runs.child RUN_DIR` as a subprocess and
returns the child's outcome (results, traceback, or how it died), so results reach the store whether or not
the nodes share a file system. While it runs, the task reports where it runs (node, GPU ids) and the run's
progress to a small actor of the driver, whose snapshot the driver puts in the store with each heartbeat.

Faults: a Ray worker process or node that dies mid-run (WorkerCrashedError, NodeDiedError, …) is not the run's
fault: the run is queued again and its next attempt resumes from the run directory's last checkpoint (on the
same node, or on any node where the workspace is a shared file system), or it is failed once it has used
`max_attempts`. A driver that dies takes its tasks with it (Ray kills the tasks of a dead job); its runs stop
sending heartbeats and the stale-run rule of any executor on the same store requeues them.

Claiming: the driver claims a run only while the cluster's CPUs and GPUs, less those of its own runs in
flight, hold one more. A run on a CUDA device that asks for more GPUs than the whole cluster has stays queued,
with the reason in its `progress["waiting"]` (`platform runs show` prints it).
"""

from __future__ import annotations

import os
import socket
import subprocess
from dataclasses import asdict
from pathlib import Path
from typing import Any

from racelab.run_layout import WORKER_LOG
from racelab.runs.executor import (
    WORKER_PID_ENV,
    Executor,
    ExecutorError,
    Outcome,
    _Child,
    child_command,
    child_environment,
    kill_process_group,
    last_progress,
    prepare_run_dir,
    read_outcome,
    run_spec,
)
from racelab.runs.store import Run, RunStore

INSTALL_HINT = "pip install 'racelab[ray]'"
_EPS = 1e-6


class RayUnavailable(ExecutorError):
    """Ray is not installed, or its cluster cannot be reached."""


def import_ray():
    """The `ray` module, or RayUnavailable naming the install command."""
    try:
        import ray
    except ImportError as exc:
        raise RayUnavailable(f"the Ray executor needs Ray, which is not installed here ({exc}): {INSTALL_HINT}") \
            from None
    return ray


def _host_port(address: str) -> tuple[str, int] | None:
    """(host, port) of a Ray address ("host:port", "ray://host:port", "[v6]:port"); None for "auto"/"local"."""
    rest = address.split("://", 1)[1] if "://" in address else address
    if rest in ("auto", "local", ""):
        return None
    if rest.startswith("["):  # [v6]:port
        host, _, port = rest[1:].partition("]:")
    else:
        host, _, port = rest.rpartition(":")
    if not host or not port.isdigit():
        raise RayUnavailable(f"Ray address {address!r}: expected HOST:PORT (the head's GCS port, 6379 by default)")
    return host, int(port)


def check_reachable(address: str, timeout_s: float = 3.0) -> None:
    """Fail within `timeout_s` where nothing answers at `address` (ray.init itself can wait for minutes)."""
    hp = _host_port(address)
    if hp is None:
        return
    try:
        with socket.create_connection(hp, timeout=timeout_s):
            pass
    except OSError as exc:
        raise RayUnavailable(
            f"cannot reach the Ray cluster at {address}: {exc or type(exc).__name__} (is `ray start --head` "
            f"running there, and is its port open from here?)"
        ) from None


def connect(address: str | None = None) -> tuple[Any, bool]:
    """Connect this process to a Ray cluster: `address` (HOST:PORT of the head), else $RAY_ADDRESS, else a
    cluster started on this machine by `ray start`, else a new local one. Returns (ray, whether this call
    connected: False where the process was connected already).
    """
    ray = import_ray()
    target = address or os.environ.get("RAY_ADDRESS")
    if target:
        check_reachable(target)
    if ray.is_initialized():
        current = ray.get_runtime_context().gcs_address
        if target and _host_port(target) not in (None, _host_port(current)):
            raise RayUnavailable(f"this process is connected to the Ray cluster at {current} already, not {target}")
        return ray, False
    try:
        ray.init(address=target, include_dashboard=False, namespace="racelab", configure_logging=False,
                 log_to_driver=False)
    except (ConnectionError, RuntimeError, TimeoutError, ray.exceptions.RayError) as exc:
        where = f"at {target}" if target else "on this machine"
        raise RayUnavailable(f"cannot connect to the Ray cluster {where}: {exc}") from None
    return ray, True


# ---------------------------------------------------------------------------- inside the cluster
class _Board:
    """The driver's actor to which each run's task reports its placement and progress."""

    def __init__(self) -> None:
        self.reports: dict[str, dict] = {}

    def report(self, key: str, fields: dict) -> None:
        self.reports.setdefault(key, {}).update(fields)

    def drop(self, key: str) -> None:
        self.reports.pop(key, None)

    def snapshot(self) -> dict[str, dict]:
        return self.reports


def placement_here(ray) -> dict[str, Any]:
    """Where the calling Ray task runs: node address, host name, node id, its GPUs, its worker's pid."""
    ctx = ray.get_runtime_context()
    return {"executor": "ray", "node": ray.util.get_node_ip_address(), "hostname": socket.gethostname(),
            "node_id": ctx.get_node_id(), "gpu_ids": [str(g) for g in ray.get_gpu_ids()], "worker_pid": os.getpid()}


def perform_run(run: Run, spec: dict, workspace: str, db_url: str, key: str, board,
                heartbeat_s: float) -> dict[str, Any]:
    """The Ray task of one run: the run directory on this node (`spec` is its run.json, made by the driver
    from the store; a recipe stage's parent directory must be reachable from the node), the child process,
    its outcome.
    """
    import ray

    placement = placement_here(ray)
    run_dir = prepare_run_dir(Path(workspace), run, db_url, spec)
    board.report.remote(key, {"placement": placement, "run_dir": str(run_dir)})
    log_path = run_dir / WORKER_LOG
    with log_path.open("ab") as log:
        proc = subprocess.Popen(
            child_command(run_dir),
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # its own process group: a kill reaches its helpers too
            # The child stops with this Ray worker process (killed, or its task cancelled with force).
            env={**child_environment(1), WORKER_PID_ENV: str(os.getpid())},
        )
    try:
        while True:
            try:
                code = proc.wait(timeout=heartbeat_s)
                break
            except subprocess.TimeoutExpired:
                board.report.remote(key, {"progress": last_progress(run_dir)})
    except BaseException:  # cancelled: the child goes too
        kill_process_group(proc, grace_s=5.0)
        raise
    outcome = read_outcome(run_dir, code, log_path)
    return {"outcome": asdict(outcome), "placement": placement, "run_dir": str(run_dir)}


# ---------------------------------------------------------------------------- the driver
class RayExecutor(Executor):
    """Performs queued runs of one run store as Ray tasks (see the module's doc).

    Args:
        store: The run store (PostgreSQL where several machines share it).
        address: The Ray cluster (HOST:PORT of its head); default $RAY_ADDRESS, else a cluster started on
            this machine, else a new local one.
        cpus_per_run: CPUs each run's task declares (default 1).
        gpus_per_run: GPUs each run on a CUDA device declares (default 1; a fraction such as 0.25 puts several
            runs on one card; above 1 a whole number). Runs on the CPU declare none.
        slots: At most this many runs at a time (default: as many as the cluster's resources hold).
        device, workspace, heartbeat_s, stale_s, max_attempts, name: as `Executor`'s. The workspace is the
            same path on every node (a shared file system lets a retried run resume on another node).
    """

    kind = "ray"

    def __init__(
        self,
        store: RunStore,
        *,
        address: str | None = None,
        cpus_per_run: float | None = None,
        gpus_per_run: float | None = None,
        slots: int | None = None,
        **kwargs: Any,
    ) -> None:
        cpus = 1.0 if cpus_per_run is None else float(cpus_per_run)
        gpus = 1.0 if gpus_per_run is None else float(gpus_per_run)
        if cpus < 0 or gpus <= 0:
            raise ExecutorError("cpus_per_run must be at least 0 and gpus_per_run above 0")
        if gpus > 1 and not gpus.is_integer():
            raise ExecutorError(f"gpus_per_run {gpus:g}: above 1 it must be a whole number of GPUs (Ray's rule)")
        self.ray, self._connected = connect(address)
        super().__init__(store, slots=slots or 1_000_000, **kwargs)
        self.cpus_per_run, self.gpus_per_run = cpus, gpus
        self.address = address or os.environ.get("RAY_ADDRESS") or self.ray.get_runtime_context().gcs_address
        self._task = self.ray.remote(perform_run)
        self.board = self.ray.remote(num_cpus=0)(_Board).remote()
        self._reports: dict[str, dict] = {}
        self._noted: dict[int, str] = {}

    def describe(self) -> str:
        """The cluster and what each run declares."""
        total = self.ray.cluster_resources()
        nodes = sum(1 for n in self.ray.nodes() if n.get("Alive"))
        cap = "" if self.slots >= 1_000_000 else f", at most {self.slots} at a time"
        return (f"Ray cluster at {self.address} ({nodes} node(s), {total.get('CPU', 0):g} CPUs, "
                f"{total.get('GPU', 0):g} GPUs); each run {self.cpus_per_run:g} CPU(s), a CUDA run also "
                f"{self.gpus_per_run:g} GPU(s){cap}")

    def close(self) -> None:
        """Stop the board actor; disconnect where this executor connected."""
        try:
            self.ray.kill(self.board)
        except Exception:  # the cluster is gone already
            pass
        if self._connected:
            self.ray.shutdown()
            self._connected = False

    # ------------------------------------------------------------------ resources
    def _demand(self, run: Run) -> tuple[float, float]:
        return self.cpus_per_run, (self.gpus_per_run if run.device.startswith("cuda") else 0.0)

    def _waiting_reason(self, total: dict[str, float], gpu: bool) -> str | None:
        """Why a run (on a CUDA device where `gpu`) can never be placed on this cluster, or None."""
        if self.cpus_per_run > total.get("CPU", 0) + _EPS:
            return (f"waiting: each run asks for {self.cpus_per_run:g} CPUs (--cpus-per-run) and the Ray cluster "
                    f"at {self.address} has {total.get('CPU', 0):g}")
        if gpu and self.gpus_per_run > total.get("GPU", 0) + _EPS:
            return (f"waiting: a run on a CUDA device asks for {self.gpus_per_run:g} GPU(s) (--gpus-per-run) and "
                    f"the Ray cluster at {self.address} has {total.get('GPU', 0):g}")
        return None

    def _queued_mine(self) -> list[Run]:
        runs, _ = self.store.list(status="queued", limit=1000)
        return [r for r in runs if self.device is None or r.device == self.device]

    def _note_waiting(self, total: dict[str, float]) -> None:
        """Put the reason on queued runs that this cluster can never hold (once per run and reason)."""
        for run in self._queued_mine():
            reason = self._waiting_reason(total, run.device.startswith("cuda"))
            if reason is not None and self._noted.get(run.id) != reason:
                if self.store.set_waiting(run.id, reason):
                    self._log(f"run {run.id} stays queued: {reason}")
                self._noted[run.id] = reason

    def _claim(self) -> Run | None:
        total = self.ray.cluster_resources()
        if self._waiting_reason(total, gpu=False) is not None or self._waiting_reason(total, gpu=True) is not None:
            self._note_waiting(total)
        used_cpu = sum(c.info["demand"][0] for c in self.children.values())
        used_gpu = sum(c.info["demand"][1] for c in self.children.values())
        if self._waiting_reason(total, gpu=False) is not None \
                or total.get("CPU", 0) - used_cpu < self.cpus_per_run - _EPS:
            return None
        gpu_fits = total.get("GPU", 0) - used_gpu >= self.gpus_per_run - _EPS
        return self.store.claim_next(self.name, device=self.device, owner=self.owner,
                                     gpu=None if gpu_fits else False)

    def _store_idle(self) -> bool:
        """As `Executor._store_idle`, less the queued runs this cluster can never hold."""
        if self.store.list(status="running", owner=self.owner, limit=1)[1]:
            return False
        total = self.ray.cluster_resources()
        queued, _ = self.store.list(status="queued", owner=self.owner, limit=1000)
        return all(r.in_foreground
                   or self.device in (None, r.device) and self._waiting_reason(total, r.device.startswith("cuda"))
                   for r in queued)

    # ------------------------------------------------------------------ one run
    def poll(self) -> None:
        """One round, with the latest reports of the runs' tasks."""
        if self.children:
            try:
                self._reports = self.ray.get(self.board.snapshot.remote(), timeout=30)
            except self.ray.exceptions.RayError as exc:  # no fresh progress this round; outcomes still come
                self._log(f"the runs' report board did not answer: {type(exc).__name__}: {exc}")
            for child in self.children.values():
                self._placed(child, self._reports.get(child.info["key"], {}))
        super().poll()

    def _placed(self, child: _Child, report: dict) -> None:
        """Record where the run's task runs, once it said so."""
        if child.info.get("placed") or "placement" not in report:
            return
        child.info["placed"] = True
        child.run_dir = Path(report["run_dir"])
        self.store.set_run_dir(child.run.id, report["run_dir"])
        self.store.set_placement(child.run.id, report["placement"])
        p = report["placement"]
        gpus = f", GPU {','.join(p['gpu_ids'])}" if p.get("gpu_ids") else ""
        self._log(f"run {child.run.id} ({child.run.name}) started on node {p['node']} ({p['hostname']}){gpus}, "
                  f"Ray worker pid {p['worker_pid']}, dir {report['run_dir']}")

    def _launch(self, run: Run) -> _Child:
        key = f"{run.id}:{run.attempts}"
        cpus, gpus = self._demand(run)
        spec = run_spec(self.store, run)
        ref = self._task.options(num_cpus=cpus, num_gpus=gpus, max_retries=0, name=f"racelab-run-{run.id}").remote(
            run, spec, str(self.workspace), self.store.url, key, self.board, self.heartbeat_s)
        self._log(f"run {run.id} ({run.name}) submitted to Ray ({cpus:g} CPU, {gpus:g} GPU)")
        return _Child(run=run, run_dir=None, handle=ref, info={"key": key, "demand": (cpus, gpus)})

    def _progress(self, child: _Child) -> dict | None:
        return self._reports.get(child.info["key"], {}).get("progress")

    def _outcome(self, child: _Child) -> Outcome | None:
        ray = self.ray
        ready, _ = ray.wait([child.handle], timeout=0)
        if not ready:
            return None
        self.board.drop.remote(child.info["key"])
        try:
            out = ray.get(child.handle)
        except ray.exceptions.RayTaskError as exc:  # the task's own code raised: the run's failure
            return Outcome("failed", error=f"the run's Ray task failed:\n{exc}")
        except ray.exceptions.RayError as exc:  # the worker process or its node died: another attempt
            where = (self._reports.get(child.info["key"], {}).get("placement") or {}).get("node", "?")
            first = (str(exc).strip().splitlines() or [""])[0]
            return Outcome("retry", error=f"Ray lost the run's task on node {where}: {type(exc).__name__}: {first}")
        if not child.info.get("placed"):
            self._placed(child, out)
        return Outcome(**out["outcome"])

    def _terminate(self, child: _Child) -> None:
        try:
            self.ray.cancel(child.handle, force=True)
            self.ray.wait([child.handle], timeout=10)  # the worker process (and with it the child) is gone
            self.board.drop.remote(child.info["key"])
        except Exception as exc:  # the cluster itself is gone: so are its tasks
            self._log(f"run {child.run.id}: cancelling its Ray task failed: {exc!r}")
