"""The run store: one row per run in a SQL database (SQLAlchemy; SQLite by default, PostgreSQL to scale).

A run is one resolved configuration + seed. Its life: queued → running → succeeded | failed | cancelled.
A recipe (`train.stages`) is a chain of runs, one per stage: the first is queued, each later one waits
(`waiting`) for its parent and is queued when the parent succeeds; a stage that fails or is cancelled
cancels the stages after it, with the reason. Every stage row names its parent and its recipe's root.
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
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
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

STATUSES = ("waiting", "queued", "running", "succeeded", "failed", "cancelled")
FINAL = ("succeeded", "failed", "cancelled")
#: Owner prefix of the runs a `platform train` performs in its own process: no worker claims them.
FOREGROUND = "foreground:"
#: Not started yet: a cancel ends these at once.
PENDING = ("waiting", "queued")
#: The error of a run cancelled because the command that queued it was interrupted (Ctrl-C): running the
#: command again queues it again (`RunStore.requeue_interrupted`).
INTERRUPTED = "interrupted:"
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


def _current_commit() -> str:
    from racelab.provenance import git_commit

    return git_commit()


def _aware(value: dt.datetime | None) -> dt.datetime | None:
    """A timestamp with its zone (SQLite drops it; they are all UTC)."""
    return value.replace(tzinfo=dt.timezone.utc) if value is not None and value.tzinfo is None else value


def _later_stages(s: Session, row: RunRow, statuses: tuple[str, ...]) -> list[RunRow]:
    """The stages of `row`'s recipe after it whose status is one of `statuses`."""
    return list(s.scalars(select(RunRow).where(RunRow.root_id == row.root_id, RunRow.id > row.id,
                                               RunRow.status.in_(statuses))).all())


def _process_alive(worker: str | None) -> bool | None:
    """Whether the worker "host:pid:…" is a live process, where it ran on this host; None when unknown."""
    host, _, rest = (worker or "").partition(":")
    pid = rest.partition(":")[0]
    if host != socket.gethostname() or not pid.isdigit():
        return None
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class Base(DeclarativeBase):
    """Declarative base of racelab's tables."""


class RunRow(Base):
    """The table of the run record: one row per run, one column per field of `Run`."""

    @property
    def stage_name(self) -> str | None:
        """The recipe stage this row performs, if it is one."""
        return (self.stage or {}).get("name")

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
    #: Lineage of a recipe's stage runs: the run it goes on from and the recipe's first stage (its root;
    #: a root names itself). None for a run that is not part of a recipe.
    parent_id: Mapped[int | None] = mapped_column(Integer, nullable=True, index=True)
    root_id: Mapped[int | None] = mapped_column(Integer, nullable=True, index=True)
    #: The stage a run performs: {"name", "index", "count", "start_iteration", "end_iteration",
    #: "transition": {critic_warmup, critic_warmup_lr, learning_rate, action_std_scale, critic}}.
    stage: Mapped[dict | None] = mapped_column(JSON, nullable=True)
    #: Who queued the run ("study:NAME", "report:ablations", "train:<uuid>"): a command's embedded worker
    #: claims only its own runs; `platform worker` and `platform serve` claim any.
    owner: Mapped[str | None] = mapped_column(String(200), nullable=True, index=True)
    #: Identity across databases (`platform runs export/import`): a run imported twice is imported once, also
    #: by two imports at once (the second's transaction fails on the unique index and finds the rows there).
    uid: Mapped[str | None] = mapped_column(String(64), nullable=True, index=True, unique=True)
    #: Where the run was performed: {"executor": "local" | "ray", "node": …, "node_id": …, "gpu_ids": […]} (the
    #: last attempt's). Added after the first release: older databases get the column on open.
    placement: Mapped[dict | None] = mapped_column(JSON, nullable=True)
    #: The population a run was trained in (`racelab.train.population`): the id of the group's first member
    #: run (it names itself), None for a run trained alone. A column of its own, not the recipe lineage of
    #: parent_id/root_id: a recipe's stages follow each other (a stage waits for its parent, cancelling one
    #: cancels the later ones), while a population's members train side by side and each succeeds or fails
    #: on its own. Added after the first release: older databases get the column on open.
    group_id: Mapped[int | None] = mapped_column(Integer, nullable=True, index=True)


def _doc(description: str, **kwargs: Any) -> Any:
    """A field of the run record with what it holds (the API's schema shows it too)."""
    return field(metadata={"description": description}, **kwargs)


@dataclass(frozen=True)
class Run:
    """The run record: one resolved configuration + seed, as the store, the executors and the API see it (the
    API's RunPublic is made from these fields). A read-only snapshot of its row (`RunRow`, one column per
    field), safe to pass around after the session closed.
    """

    id: int = _doc("Run id.")
    name: str = _doc("Run name.")
    experiment: str = _doc("The experiment or recipe file the configuration came from.")
    study: str | None = _doc("The study that queued it.")
    trial: int | None = _doc("Its trial in the study (a reward-code search: the candidate's index).")
    config: dict = _doc("The fully resolved configuration.")
    evaluation: dict | None = _doc("The evaluation after training: protocol, num_envs (default flying, 1).")
    seed: int = _doc("Training seed.")
    status: str = _doc(f"One of {', '.join(STATUSES)}.")
    created_at: dt.datetime = _doc("When it was queued (UTC).")
    started_at: dt.datetime | None = _doc("When a worker claimed it.")
    finished_at: dt.datetime | None = _doc("When it ended.")
    heartbeat_at: dt.datetime | None = _doc("Its worker's last heartbeat.")
    worker: str | None = _doc("The worker performing it (host:pid:…).")
    device: str = _doc("The device it trains on (cpu, cuda).")
    git_commit: str = _doc("The commit of the code it was queued with.")
    host: str = _doc("The host that performs it.")
    run_dir: str = _doc("Its run directory (files: racelab.run_layout).")
    error: str | None = _doc("Why it failed or was cancelled (a traceback, a reason).")
    attempts: int = _doc("Attempts so far (a run whose worker died is tried again).")
    cancel_requested: bool = _doc("Cancelling was asked for; its worker stops it.")
    three_lap_time_s: float | None = _doc("Its evaluation's three flying laps [s] (mean over the envs that made it).")
    success_rate: float | None = _doc("Its evaluation's share of environments that flew the three laps.")
    gates_passed: float | None = _doc("Its evaluation's mean gates passed.")
    results: dict | None = _doc("The evaluation's results and training summary, and analyses added later.")
    progress: dict | None = _doc("The last training iteration's statistics while it runs, or why it waits.")
    origin: dict | None = _doc("What the search that made it recorded (a reward-code candidate's round, sample, "
                               "parents).")
    parent_id: int | None = _doc("The recipe stage this run goes on from.", default=None)
    root_id: int | None = _doc("The first stage of the run's recipe.", default=None)
    stage: dict | None = _doc("The recipe stage it performs: name, index, count, iterations, transition.",
                              default=None)
    owner: str | None = _doc("Who queued it (study:NAME, report:ablations, train:<uuid>).", default=None)
    uid: str | None = _doc("Its identity across databases (platform runs export/import).", default=None)
    placement: dict | None = _doc("Where its last attempt ran: executor, node, GPUs.", default=None)
    group_id: int | None = _doc("The population it was trained in: the id of the group's first member run.",
                                default=None)

    @property
    def stage_name(self) -> str | None:
        """The recipe stage this run performs, if it is one."""
        return (self.stage or {}).get("name")

    @property
    def in_foreground(self) -> bool:
        """Whether a `platform train` performs it in its own process (no worker claims it)."""
        return (self.owner or "").startswith(FOREGROUND)

    @classmethod
    def of(cls, row: RunRow) -> Run:
        """Snapshot a row."""
        values = {k: getattr(row, k) for k in cls.__dataclass_fields__}
        values["cancel_requested"] = bool(values["cancel_requested"])
        for k in ("created_at", "started_at", "finished_at", "heartbeat_at"):
            values[k] = _aware(values[k])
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
        self._add_unique_uid()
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

    def _add_unique_uid(self) -> None:
        """A database made when `uid` had a plain index gets the unique one (rows without a uid, NULL, do not
        collide in SQLite or PostgreSQL).
        """
        table = RunRow.__tablename__
        if any(ix.get("unique") and ix["column_names"] == ["uid"] for ix in inspect(self.engine).get_indexes(table)):
            return
        with self.engine.begin() as conn:
            conn.execute(text(f"CREATE UNIQUE INDEX IF NOT EXISTS ux_{table}_uid ON {table} (uid)"))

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
        owner: str | None = None,
        stage: dict | None = None,
    ) -> Run:
        """Queue a new run. `evaluation`: {"protocol": …, "num_envs": …} made after training (default flying).
        `origin`: what the search that made it records about it. `failed`: record the run as failed at once
        with this error (a candidate rejected before it could run), never queued. `owner`: who queued it
        (a command's embedded worker performs only its own runs).
        """
        git_commit = git_commit or _current_commit()
        with self.session() as s:
            now = utcnow()
            row = RunRow(name=name, config=config, seed=seed, experiment=experiment, study=study, trial=trial,
                         device=device, git_commit=git_commit, status="queued" if failed is None else "failed",
                         created_at=now, finished_at=None if failed is None else now, error=failed,
                         evaluation=evaluation, origin=origin, owner=owner, uid=uuid.uuid4().hex,
                         stage=stage)
            s.add(row)
            s.flush()
            return Run.of(row)

    def create_recipe(
        self,
        *,
        name: str,
        stages: list[dict],
        seed: int,
        experiment: str = "",
        study: str | None = None,
        trial: int | None = None,
        device: str = "cpu",
        git_commit: str = "",
        evaluation: dict | None = None,
        origin: dict | None = None,
        owner: str | None = None,
    ) -> list[Run]:
        """Queue a recipe: one run per stage, in order. `stages`: [{"name", "config", "stage"}] as
        `racelab.train.recipe.store_stages` makes them. The first stage is queued, the others wait for their
        parent; each row names its parent and the root (the first stage's run). A one-stage recipe is one
        run, its own root.
        """
        if not stages:
            raise ValueError("a recipe needs at least one stage")
        git_commit = git_commit or _current_commit()
        runs = []
        with self.session() as s:
            now = utcnow()
            parent: RunRow | None = None
            for i, stage in enumerate(stages):
                label = name if len(stages) == 1 else f"{name}-{stage['name']}"
                row = RunRow(name=label, config=stage["config"], seed=seed, experiment=experiment, study=study,
                             trial=trial, device=device, git_commit=git_commit,
                             status="queued" if i == 0 else "waiting", created_at=now, evaluation=evaluation,
                             origin=origin, owner=owner, uid=uuid.uuid4().hex, stage=stage["stage"],
                             parent_id=None if parent is None else parent.id,
                             root_id=None if parent is None else parent.root_id)
                s.add(row)
                s.flush()
                if parent is None:
                    row.root_id = row.id
                    s.flush()
                runs.append(Run.of(row))
                parent = row
        return runs

    def create_population(self, *, members: list[dict], experiment: str = "", study: str | None = None,
                          device: str = "cpu", git_commit: str = "", evaluation: dict | None = None,
                          owner: str | None = None) -> list[Run]:
        """Queue a population: one run per member (`members`: [{"name", "config", "seed"}, optional
        "trial", "origin"]), all of one group whose id is the first member's run id.
        """
        if not members:
            raise ValueError("a population needs at least one member")
        git_commit = git_commit or _current_commit()
        runs = []
        with self.session() as s:
            now = utcnow()
            group: int | None = None
            for m in members:
                row = RunRow(name=m["name"], config=m["config"], seed=m["seed"], experiment=experiment, study=study,
                             trial=m.get("trial"), device=device, git_commit=git_commit, status="queued",
                             created_at=now, evaluation=evaluation, origin=m.get("origin"), owner=owner,
                             uid=uuid.uuid4().hex, group_id=group)
                s.add(row)
                s.flush()
                if group is None:
                    group = row.group_id = row.id
                    s.flush()
                runs.append(Run.of(row))
        return runs

    def group_of(self, group_id: int) -> list[Run]:
        """The member runs of the population `group_id`, in member order."""
        with self.session() as s:
            rows = s.scalars(select(RunRow).where(RunRow.group_id == group_id).order_by(RunRow.id)).all()
            return [Run.of(r) for r in rows]

    def stages_of(self, root_id: int) -> list[Run]:
        """The runs of the recipe whose root is `root_id`, in stage order."""
        with self.session() as s:
            rows = s.scalars(select(RunRow).where(RunRow.root_id == root_id).order_by(RunRow.id)).all()
            return [Run.of(r) for r in rows]

    def children_of(self, run_id: int) -> list[int]:
        """Ids of the runs that go on from `run_id`."""
        with self.session() as s:
            return list(s.scalars(select(RunRow.id).where(RunRow.parent_id == run_id).order_by(RunRow.id)).all())

    def lineage(self, run_id: int) -> dict[str, Any]:
        """A run's place in its recipe: parent, children, stage name and the recipe's stages in order
        (id, stage, status), as `platform runs show` and GET /runs/{id} show it.
        """
        run = self.get(run_id)
        if run is None:
            raise ValueError(f"no run {run_id}")
        stages = self.stages_of(run.root_id) if run.root_id is not None else []
        return {
            "parent_id": run.parent_id,
            "children": self.children_of(run_id),
            "root_id": run.root_id,
            "stage": run.stage_name,
            "stages": [{"id": r.id, "stage": r.stage_name, "status": r.status,
                        "iterations": [(r.stage or {}).get("start_iteration"), (r.stage or {}).get("end_iteration")],
                        "three_lap_time_s": r.three_lap_time_s} for r in stages],
        }

    def _settle_lineage(self, s: Session, row: RunRow) -> None:
        """After `row` reached a final status: queue its child stage when it succeeded; otherwise cancel
        the stages after it that have not run, with the reason (nothing that finished is touched).
        """
        if row.status == "succeeded":
            s.execute(update(RunRow).where(RunRow.parent_id == row.id, RunRow.status == "waiting")
                      .values(status="queued"))
            return
        if row.root_id is None:
            return
        reason = (f"cancelled: stage {row.stage_name!r} (run {row.id}) {row.status}" if row.stage
                  else f"cancelled: run {row.id} {row.status}")
        for other in _later_stages(s, row, PENDING):
            other.status, other.finished_at, other.error = "cancelled", utcnow(), reason

    def get(self, run_id: int) -> Run | None:
        """One run by id."""
        with self.session() as s:
            row = s.get(RunRow, run_id)
            return Run.of(row) if row else None

    def list(
        self, *, status: str | None = None, study: str | None = None, limit: int = 100, offset: int = 0,
        owner: str | None = None,
    ) -> tuple[list[Run], int]:
        """Runs newest first, filtered (by status, study, owner); returns (page, total count)."""
        if status is not None and status not in STATUSES:
            raise ValueError(f"status must be one of {', '.join(STATUSES)} (got {status!r})")
        with self.session() as s:
            q = select(RunRow)
            c = select(func.count()).select_from(RunRow)
            if status:
                q, c = q.where(RunRow.status == status), c.where(RunRow.status == status)
            if study:
                q, c = q.where(RunRow.study == study), c.where(RunRow.study == study)
            if owner:
                q, c = q.where(RunRow.owner == owner), c.where(RunRow.owner == owner)
            rows = s.scalars(q.order_by(RunRow.id.desc()).limit(limit).offset(offset)).all()
            return [Run.of(r) for r in rows], int(s.scalar(c) or 0)

    # ------------------------------------------------------------------ state transitions
    def claim_next(self, worker: str, *, device: str | None = None, owner: str | None = None,
                   run_id: int | None = None, gpu: bool | None = None) -> Run | None:
        """Atomically move the oldest queued run (optionally of `device`, of `owner`, or the run `run_id`;
        with `gpu` False only runs not on a CUDA device, with True only runs on one) to running for `worker`.
        """
        now = utcnow()
        q = select(RunRow.id).where(RunRow.status == "queued")
        if device:
            q = q.where(RunRow.device == device)
        if owner:
            q = q.where(RunRow.owner == owner)
        if gpu is not None:
            q = q.where(RunRow.device.like("cuda%") if gpu else ~RunRow.device.like("cuda%"))
        if run_id is not None:
            q = q.where(RunRow.id == run_id)
        else:  # a foreground training's runs are its own (`platform train --resume` goes on with them), and a
            # population's members are trained together by the process that performs the population
            q = q.where((RunRow.owner.is_(None)) | (RunRow.owner.not_like(FOREGROUND + "%")))
            q = q.where(RunRow.group_id.is_(None))
        q = q.order_by(RunRow.id).limit(1)
        claimed = {"status": "running", "worker": worker, "started_at": now, "heartbeat_at": now,
                   "host": socket.gethostname(), "attempts": RunRow.attempts + 1, "cancel_requested": 0}
        if self.engine.dialect.name == "postgresql":
            with self.session() as s:
                found = s.scalar(q.with_for_update(skip_locked=True))
                if found is None:
                    return None
                s.execute(update(RunRow).where(RunRow.id == found).values(**claimed))
                return Run.of(s.get(RunRow, found))
        # SQLite (and others): try candidates; the conditional update is the lock.
        for _ in range(50):
            with self.session() as s:
                found = s.scalar(q)
                if found is None:
                    return None
                won = s.execute(update(RunRow).where(RunRow.id == found, RunRow.status == "queued")
                                .values(**claimed)).rowcount
                if won == 1:
                    return Run.of(s.get(RunRow, found))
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
            if n == 1:
                self._settle_lineage(s, s.get(RunRow, run_id))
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

    def retry(self, run_id: int, *, fresh_s: float = 15.0) -> Run:
        """Queue a run again that stopped without succeeding (failed, cancelled, or running with a heartbeat
        older than `fresh_s`: its process was killed); the stages after it that were cancelled with it wait
        again. Refused for a run another process is still performing (a fresh heartbeat, unless its worker
        was a process of this host that is gone).
        """
        with self.session() as s:
            row = s.get(RunRow, run_id)
            if row is None:
                raise ValueError(f"no run {run_id}")
            if row.status == "running":
                beat = _aware(row.heartbeat_at)
                age = (utcnow() - beat).total_seconds() if beat else float("inf")
                if age < fresh_s and _process_alive(row.worker) is not False:
                    raise RuntimeError(f"run {run_id} is being performed by {row.worker} (heartbeat {age:.0f} s ago)")
            if row.status in ("failed", "cancelled", "running"):
                row.status, row.worker, row.started_at, row.finished_at = "queued", None, None, None
                row.cancel_requested = 0
            if row.root_id is not None:
                for other in _later_stages(s, row, ("cancelled",)):
                    other.status, other.finished_at, other.error = "waiting", None, None
            s.flush()
            return Run.of(row)

    def request_cancel(self, run_id: int, reason: str = "cancelled on request") -> Run | None:
        """Cancel: a queued or waiting run becomes cancelled at once; a running one is flagged for its worker.
        A recipe's stage takes the stages after it along (cancelling the root cancels the whole recipe).
        """
        with self.session() as s:
            row = s.get(RunRow, run_id)
            if row is None:
                return None
            if row.status in PENDING:
                row.status, row.finished_at, row.error = "cancelled", utcnow(), reason
            elif row.status == "running":
                row.cancel_requested = 1
            if row.root_id is not None:
                for other in _later_stages(s, row, (*PENDING, "running")):
                    if other.status == "running":
                        other.cancel_requested = 1
                    else:
                        other.status, other.finished_at = "cancelled", utcnow()
                        other.error = f"cancelled with run {row.id} of its recipe"
            s.flush()
            return Run.of(row)

    def cancel_pending(self, *, owner: str | None = None, study: str | None = None,
                       run_ids: list[int] | None = None, reason: str = "cancelled on request") -> list[int]:
        """Cancel at once the runs that have not started (waiting, queued), of `owner`, of `study` and/or among
        `run_ids` (at least one filter); returns their ids.
        """
        if owner is None and study is None and run_ids is None:
            raise ValueError("cancel_pending needs an owner, a study or run ids")
        with self.session() as s:
            q = select(RunRow).where(RunRow.status.in_(PENDING))
            if owner is not None:
                q = q.where(RunRow.owner == owner)
            if study is not None:
                q = q.where(RunRow.study == study)
            if run_ids is not None:
                q = q.where(RunRow.id.in_(list(run_ids)))
            rows = s.scalars(q.order_by(RunRow.id)).all()
            now = utcnow()
            for row in rows:
                row.status, row.finished_at, row.error = "cancelled", now, reason
            return [row.id for row in rows]

    def requeue_interrupted(self, run_ids: list[int], owner: str | None = None) -> list[int]:
        """Queue again the runs among `run_ids` that were cancelled because their command was interrupted
        (error starting with INTERRUPTED), and give the runs among them that have not started and have no owner
        `owner` (a database of before owners), so that the command's worker performs them; returns the ids
        queued again.
        """
        if not run_ids:
            return []
        with self.session() as s:
            rows = s.scalars(select(RunRow).where(RunRow.id.in_(list(run_ids)))).all()
            again = []
            for row in rows:
                if row.status == "cancelled" and (row.error or "").startswith(INTERRUPTED):
                    # A recipe's later stage waits again for its parent, unless the parent has succeeded.
                    parent = s.get(RunRow, row.parent_id) if row.parent_id is not None else None
                    ready = parent is None or parent.status == "succeeded"
                    row.status, row.worker, row.started_at, row.finished_at = (
                        "queued" if ready else "waiting", None, None, None)
                    row.cancel_requested, row.error = 0, None
                    again.append(row.id)
                if owner is not None and row.owner is None and row.status in PENDING:
                    row.owner = owner
            return sorted(again)

    def delete(self, run_ids: list[int]) -> list[Run]:
        """Delete the rows of `run_ids` (not their files); returns the deleted runs. Refused (ValueError, nothing
        deleted) when one of them is running or does not exist.
        """
        with self.session() as s:
            rows = s.scalars(select(RunRow).where(RunRow.id.in_(list(run_ids)))).all()
            missing = sorted(set(run_ids) - {r.id for r in rows})
            if missing:
                raise ValueError(f"no run {', '.join(map(str, missing))}")
            running = [r.id for r in rows if r.status == "running"]
            if running:
                raise ValueError(f"run {', '.join(map(str, running))} is running: cancel it first "
                                 f"(`platform runs cancel {' '.join(map(str, running))}`)")
            out = [Run.of(r) for r in rows]
            for row in rows:
                s.delete(row)
            return sorted(out, key=lambda r: r.id)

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
                beat = _aware(row.heartbeat_at)
                if beat is None or beat < cutoff:
                    if row.attempts >= max_attempts:
                        row.status, row.finished_at = "failed", utcnow()
                        row.error = f"worker {row.worker} stopped sending heartbeats (after {row.attempts} attempts)"
                        self._settle_lineage(s, row)
                    else:
                        row.status, row.worker, row.started_at = "queued", None, None
                        row.error = f"requeued: worker stopped sending heartbeats ({timeout_s:.0f} s)"
                    touched.append(row.id)
        return touched

    def dumps(self, run: Run) -> str:
        """Pretty JSON of a run."""
        return json.dumps(run.to_dict(), indent=2, default=str)
