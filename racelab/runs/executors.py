"""The executors by name: `make_executor` builds the one a command asks for (`--executor local|ray`)."""

from __future__ import annotations

from typing import Any

from racelab.runs.executor import Executor, ExecutorError, Worker
from racelab.runs.store import RunStore

EXECUTORS = ("local", "ray")


def make_executor(store: RunStore, *, executor: str = "local", address: str | None = None,
                  cpus_per_run: float | None = None, gpus_per_run: float | None = None, **kwargs: Any) -> Executor:
    """The executor named `executor` ("local" or "ray"); `kwargs` go to its constructor (slots, workspace, …).
    `address`, `cpus_per_run` and `gpus_per_run` are the Ray executor's (the Ray cluster; resources of each run).
    Raises ExecutorError for an unknown name or options the local executor does not take, and its subclass
    `racelab.runs.ray_executor.RayUnavailable` where Ray is missing or the cluster cannot be reached.
    """
    if executor == "local":
        given = [n for n, v in (("address", address), ("cpus_per_run", cpus_per_run),
                                ("gpus_per_run", gpus_per_run)) if v is not None]
        if given:
            raise ExecutorError(f"{', '.join(given)}: only the Ray executor takes it (--executor ray)")
        return Worker(store, **kwargs)
    if executor == "ray":
        from racelab.runs.ray_executor import RayExecutor

        return RayExecutor(store, address=address, cpus_per_run=cpus_per_run, gpus_per_run=gpus_per_run, **kwargs)
    raise ExecutorError(f"unknown executor {executor!r}: choose one of {', '.join(EXECUTORS)}")
