"""The run record store (SQLAlchemy) and the executors that perform queued runs."""

from racelab.runs.executor import Executor, Worker, run_directory
from racelab.runs.executors import make_executor
from racelab.runs.store import FINAL, STATUSES, Run, RunStore, default_db_url, default_workspace

__all__ = ["FINAL", "STATUSES", "Executor", "Run", "RunStore", "Worker", "default_db_url", "default_workspace",
           "make_executor", "run_directory"]
