"""The run store: one row per run in a SQL database (SQLAlchemy; SQLite by default, PostgreSQL to scale).

A run is one resolved configuration + seed. Its life: queued → running → succeeded | failed | cancelled.
Claiming is atomic: on PostgreSQL `SELECT … FOR UPDATE SKIP LOCKED`, elsewhere (SQLite) a conditional
`UPDATE … WHERE status = 'queued'` whose row count says who won. Workers send heartbeats; a running row
whose heartbeat is older than a timeout is requeued (or failed once it has used its attempts), so a dead
worker never leaves a run "running" forever.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import socket
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sqlalchemy import (
    JSON,
    DateTime,
    Float,
    Integer,
    String,
    Text,
    create_engine,
    event,
    func,
    inspect,
    select,
    text,
    update,
)
from sqlalchemy.engine import Engine
from sqlalchemy.exc import DBAPIError
from sqlalchemy.orm import DeclarativeBase, Mapped, Session, mapped_column, sessionmaker

STATUSES = ("queued", "running", "succeeded", "failed", "cancelled")
FINAL = ("succeeded", "failed", "cancelled")
DEFAULT_DB_ENV = "RACELAB_DB_URL"


def default_workspace() -> Path:
    """Where runs and the default database live: $RACELAB_WORKSPACE or ./runs."""
    return Path(os.environ.get("RACELAB_WORKSPACE", "runs")).resolve()


def default_db_url() -> str:
    """$RACELAB_DB_URL, else a SQLite file in the workspace."""
    if url := os.environ.get(DEFAULT_DB_ENV):
        return url
    ws = default_workspace()
    ws.mkdir(parents=True, exist_ok=True)
    return f"sqlite:///{ws / 'racelab.db'}"


def utcnow() -> dt.datetime:
    """Timezone-aware now (UTC)."""
    return dt.datetime.now(dt.timezone.utc)


class Base(DeclarativeBase):
    """Declarative base of racelab's tables."""


class RunRow(Base):
    """One run."""

    __tablename__ = "racelab_runs"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    name: Mapped[str] = mapped_column(String(200))
    experiment: Mapped[str] = mapped_column(String(500), default="")
    study: Mapped[str | None] = mapped_column(String(200), nullable=True, index=True)
    trial: Mapped[int | None] = mapped_column(Integer, nullable=True)
    config: Mapped[dict] = mapped_column(JSON)
    evaluation: Mapped[dict | None] = mapped_column(JSON, nullable=True)
    seed: Mapped[int] = mapped_column(Integer, default=0)
    status: Mapped[str] = mapped_column(String(16), default="queued", index=True)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    started_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    finished_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    heartbeat_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    worker: Mapped[str | None] = mapped_column(String(200), nullable=True)
    device: Mapped[str] = mapped_column(String(32), default="cpu")
    git_commit: Mapped[str] = mapped_column(String(64), default="")
    host: Mapped[str] = mapped_column(String(200), default="")
    run_dir: Mapped[str] = mapped_column(String(1000), default="")
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    cancel_requested: Mapped[int] = mapped_column(Integer, default=0)
    three_lap_time_s: Mapped[float | None] = mapped_column(Float, nullable=True)
    success_rate: Mapped[float | None] = mapped_column(Float, nullable=True)
    gates_passed: Mapped[float | None] = mapped_column(Float, nullable=True)
    results: Mapped[dict | None] = mapped_column(JSON, nullable=True)
    progress: Mapped[dict | None] = mapped_column(JSON, nullable=True)
    #: What the search that made the run recorded about it (a reward-code candidate: round, sample, parents,
    #: how it was made). Added after the first release: older databases get the column on open.
    origin: Mapped[dict | None] = mapped_column(JSON, nullable=True)
    #: Where the run was performed: {"executor": "local" | "ray", "node": …, "node_id": …, "gpu_ids": […]} (the
    #: last attempt's). Added after the first release: older databases get the column on open.
    placement: Mapped[dict | None] = mapped_column(JSON, nullable=True)


@dataclass(frozen=True)
class Run:
    """A read-only snapshot of a run row (safe to pass around after the session closed)."""

    id: int
    name: str
    experiment: str
    study: str | None
    trial: int | None
    config: dict
    evaluation: dict | None
    seed: int
    status: str
    created_at: dt.datetime
    started_at: dt.datetime | None
    finished_at: dt.datetime | None
    heartbeat_at: dt.datetime | None
    worker: str | None
    device: str
    git_commit: str
    host: str
    run_dir: str
    error: str | None
    attempts: int
    cancel_requested: bool
    three_lap_time_s: float | None
    success_rate: float | None
    gates_passed: float | None
    results: dict | None
    progress: dict | None
    origin: dict | None
    placement: dict | None = None

    @classmethod
    def of(cls, row: RunRow) -> Run:
        """Snapshot a row."""
        values = {k: getattr(row, k) for k in cls.__dataclass_fields__}
        values["cancel_requested"] = bool(values["cancel_requested"])
        for k in ("created_at", "started_at", "finished_at", "heartbeat_at"):
            if values[k] is not None and values[k].tzinfo is None:  # SQLite drops the zone
                values[k] = values[k].replace(tzinfo=dt.timezone.utc)
        return cls(**values)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict."""
        out = dict(self.__dict__)
        for k, v in out.items():
            if isinstance(v, dt.datetime):
                out[k] = v.isoformat()
        return out


class RunStore:
    """Access to the runs table of one database.

    Args:
        url: SQLAlchemy URL (`sqlite:///path.db`, `postgresql+psycopg://…`); default `default_db_url()`.
    """

    def __init__(self, url: str | None = None) -> None:
        self.url = url or default_db_url()
        self.engine: Engine = create_engine(self.url, future=True, pool_pre_ping=True)
        if self.engine.dialect.name == "sqlite":
            self._configure_sqlite()
        Base.metadata.create_all(self.engine)
        self._add_missing_columns()
        self._session = sessionmaker(self.engine, expire_on_commit=False, future=True)

    def _configure_sqlite(self) -> None:
        @event.listens_for(self.engine, "connect")
        def _pragmas(dbapi_conn, _record) -> None:  # concurrent writers: WAL + wait for the lock
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA busy_timeout=30000")
            cur.close()

    def _add_missing_columns(self) -> None:
        """Columns added to `RunRow` since a database was created (all nullable): ALTER TABLE adds them, so an
        existing run store keeps its runs.
        """
        table = RunRow.__tablename__

        def present() -> set[str]:
            return {c["name"] for c in inspect(self.engine).get_columns(table)}

        for col in RunRow.__table__.columns:
            if col.name in present() or not col.nullable:
                continue
            kind = col.type.compile(dialect=self.engine.dialect)
            try:
                with self.engine.begin() as conn:
                    conn.execute(text(f"ALTER TABLE {table} ADD COLUMN {col.name} {kind}"))
            except DBAPIError:
                if col.name not in present():  # not another process opening the same database at once
                    raise

    @contextmanager
    def session(self) -> Iterator[Session]:
        """A transaction: committed on success, rolled back on error."""
        with self._session() as s, s.begin():
            yield s

    # ------------------------------------------------------------------ create / read
    def create_run(
        self,
        *,
        name: str,
        config: dict,
        seed: int,
        experiment: str = "",
        study: str | None = None,
        trial: int | None = None,
        device: str = "cpu",
        git_commit: str = "",
        evaluation: dict | None = None,
        origin: dict | None = None,
        failed: str | None = None,
    ) -> Run:
        """Queue a new run. `evaluation`: {"protocol": …, "num_envs": …} made after training (default flying).
        `origin`: what the search that made it records about it. `failed`: record the run as failed at once
        with this error (a candidate rejected before it could run), never queued.
        """
        if not git_commit:
            from racelab.provenance import git_commit as current_commit

            git_commit = current_commit()
        with self.session() as s:
            now = utcnow()
            row = RunRow(name=name, config=config, seed=seed, experiment=experiment, study=study, trial=trial,
                         device=device, git_commit=git_commit, status="queued" if failed is None else "failed",
                         created_at=now, finished_at=None if failed is None else now, error=failed,
                         evaluation=evaluation, origin=origin)
            s.add(row)
            s.flush()
            return Run.of(row)

    def get(self, run_id: int) -> Run | None:
        """One run by id."""
        with self.session() as s:
            row = s.get(RunRow, run_id)
            return Run.of(row) if row else None

    def list(
        self, *, status: str | None = None, study: str | None = None, limit: int = 100, offset: int = 0
    ) -> tuple[list[Run], int]:
        """Runs newest first, filtered; returns (page, total count)."""
        if status is not None and status not in STATUSES:
            raise ValueError(f"status must be one of {', '.join(STATUSES)} (got {status!r})")
        with self.session() as s:
            q = select(RunRow)
            c = select(func.count()).select_from(RunRow)
            if status:
                q, c = q.where(RunRow.status == status), c.where(RunRow.status == status)
            if study:
                q, c = q.where(RunRow.study == study), c.where(RunRow.study == study)
            rows = s.scalars(q.order_by(RunRow.id.desc()).limit(limit).offset(offset)).all()
            return [Run.of(r) for r in rows], int(s.scalar(c) or 0)

    # ------------------------------------------------------------------ state transitions
    def claim_next(self, worker: str, *, device: str | None = None, gpu: bool | None = None) -> Run | None:
        """Atomically move the oldest queued run (optionally of `device`; with `gpu` False only runs not on a
        CUDA device, with True only runs on one) to running for `worker`.
        """
        now = utcnow()
        with self.session() as s:
            q = select(RunRow.id).where(RunRow.status == "queued")
            if device:
                q = q.where(RunRow.device == device)
            if gpu is not None:
                q = q.where(RunRow.device.like("cuda%") if gpu else ~RunRow.device.like("cuda%"))
            q = q.order_by(RunRow.id).limit(1)
            if self.engine.dialect.name == "postgresql":
                run_id = s.scalar(q.with_for_update(skip_locked=True))
                if run_id is None:
                    return None
                s.execute(update(RunRow).where(RunRow.id == run_id).values(
                    status="running", worker=worker, started_at=now, heartbeat_at=now, host=socket.gethostname(),
                    attempts=RunRow.attempts + 1))
                return Run.of(s.get(RunRow, run_id))
        # SQLite (and others): try candidates; the conditional update is the lock.
        for _ in range(50):
            with self.session() as s:
                run_id = s.scalar(q)
                if run_id is None:
                    return None
                won = s.execute(update(RunRow).where(RunRow.id == run_id, RunRow.status == "queued").values(
                    status="running", worker=worker, started_at=now, heartbeat_at=now, host=socket.gethostname(),
                    attempts=RunRow.attempts + 1)).rowcount
                if won == 1:
                    return Run.of(s.get(RunRow, run_id))
        return None

    def heartbeat(self, run_id: int, worker: str, progress: dict | None = None) -> bool:
        """Refresh the heartbeat; False if the run is no longer this worker's running run."""
        values: dict[str, Any] = {"heartbeat_at": utcnow()}
        if progress is not None:
            values["progress"] = progress
        with self.session() as s:
            n = s.execute(update(RunRow).where(RunRow.id == run_id, RunRow.worker == worker,
                                               RunRow.status == "running").values(**values)).rowcount
            return n == 1

    def set_run_dir(self, run_id: int, run_dir: str) -> None:
        """Record where the run writes its files."""
        with self.session() as s:
            s.execute(update(RunRow).where(RunRow.id == run_id).values(run_dir=run_dir))

    def set_placement(self, run_id: int, placement: dict) -> None:
        """Record where (executor, node, GPUs) the run is performed."""
        with self.session() as s:
            s.execute(update(RunRow).where(RunRow.id == run_id).values(placement=placement))

    def set_waiting(self, run_id: int, reason: str | None) -> bool:
        """Note on a queued run why no executor takes it (`progress["waiting"]`, shown by `runs show`); None
        clears the note. False if the run is not queued (a note is only for runs waiting to start).
        """
        with self.session() as s:
            row = s.get(RunRow, run_id)
            if row is None or (reason is not None and row.status != "queued"):
                return False
            progress = {k: v for k, v in (row.progress or {}).items() if k != "waiting"}
            if reason is not None:
                progress["waiting"] = reason
            row.progress = progress or None  # a new dict: JSON columns track assignment only
            return True

    def finish(self, run_id: int, worker: str, *, status: str, error: str | None = None,
               results: dict | None = None) -> bool:
        """Running → succeeded | failed | cancelled (only by the worker that holds it)."""
        if status not in FINAL:
            raise ValueError(f"final status must be one of {', '.join(FINAL)}")
        values: dict[str, Any] = {"status": status, "finished_at": utcnow(), "error": error}
        if results is not None:
            values.update(results=results, three_lap_time_s=results.get("three_lap_time_s"),
                          success_rate=results.get("success_rate"), gates_passed=results.get("gates_passed_mean"))
        with self.session() as s:
            n = s.execute(update(RunRow).where(RunRow.id == run_id, RunRow.worker == worker,
                                               RunRow.status == "running").values(**values)).rowcount
            return n == 1

    def add_results(self, run_id: int, extra: dict) -> Run | None:
        """Merge `extra` into a finished run's results (analyses made after the run, e.g. reward reflection)."""
        with self.session() as s:
            row = s.get(RunRow, run_id)
            if row is None:
                return None
            row.results = {**(row.results or {}), **extra}  # a new dict: JSON columns track assignment only
            s.flush()
            return Run.of(row)

    def requeue(self, run_id: int, worker: str, reason: str) -> bool:
        """Running → queued (a worker shutting down hands its run back)."""
        with self.session() as s:
            n = s.execute(update(RunRow).where(RunRow.id == run_id, RunRow.worker == worker,
                                               RunRow.status == "running").values(
                status="queued", worker=None, started_at=None, error=reason)).rowcount
            return n == 1

    def request_cancel(self, run_id: int) -> Run | None:
        """Cancel: a queued run becomes cancelled at once; a running one is flagged for its worker."""
        with self.session() as s:
            row = s.get(RunRow, run_id)
            if row is None:
                return None
            if row.status == "queued":
                row.status, row.finished_at = "cancelled", utcnow()
            elif row.status == "running":
                row.cancel_requested = 1
            s.flush()
            return Run.of(row)

    def cancel_requested(self, run_id: int) -> bool:
        """Whether someone asked to cancel this run."""
        with self.session() as s:
            return bool(s.scalar(select(RunRow.cancel_requested).where(RunRow.id == run_id)))

    def reap_stale(self, *, timeout_s: float, max_attempts: int = 2) -> list[int]:
        """Running runs whose heartbeat is older than `timeout_s`: requeued, or failed after `max_attempts`."""
        cutoff = utcnow() - dt.timedelta(seconds=timeout_s)
        touched = []
        with self.session() as s:
            rows = s.scalars(select(RunRow).where(RunRow.status == "running")).all()
            for row in rows:
                beat = row.heartbeat_at
                if beat is not None and beat.tzinfo is None:
                    beat = beat.replace(tzinfo=dt.timezone.utc)
                if beat is None or beat < cutoff:
                    if row.attempts >= max_attempts:
                        row.status, row.finished_at = "failed", utcnow()
                        row.error = f"worker {row.worker} stopped sending heartbeats (after {row.attempts} attempts)"
                    else:
                        row.status, row.worker, row.started_at = "queued", None, None
                        row.error = f"requeued: worker stopped sending heartbeats ({timeout_s:.0f} s)"
                    touched.append(row.id)
        return touched

    def dumps(self, run: Run) -> str:
        """Pretty JSON of a run."""
        return json.dumps(run.to_dict(), indent=2, default=str)
