"""Moving runs between machines and run stores (`platform runs export` / `platform runs import`): a tar file
with the store rows and the run directories, e.g. from a GPU node's PostgreSQL to a laptop's SQLite.

The tar holds
    manifest.json         {"format", "kind", "exported_at", "checkpoints", "runs": [row, ...]}: every column of
                          each run's row (datetimes as ISO text), its source id, uid, parent and root, and
                          `files` (its directory's path in the tar, or null) and `folder` (the training folder
                          the run's directory sat in, when `platform train` or a population made one)
    runs/<uid>/...        each run's directory: everything but the lock file and, by `checkpoints`, all, the
                          last or none of its model_<k>.pt
Runs are identified by their uid across stores: a row without one gets one at export, written back to the
source store, so exporting it again gives the same uid. An import adds the rows whose uid the target does not
have yet, with new ids (parent_id, root_id and group_id remapped to them), and unpacks their directories under
the target workspace at paths no other folder has; a run the target already holds is left as it is (but for
its links to runs of its recipe or population that come later), so importing the same file twice changes nothing.

The tar comes from another machine: an import refuses, before it adds a row or a folder, a member that is not
a plain file or folder at a relative path, a manifest over MAX_MANIFEST_BYTES, a row with a value its column
could not hold (an error naming the file, the run and the key) and a truncated or damaged tar. A row's run_dir
and a population member's training folder (origin's population_folder) are what the import made, never paths
of the manifest. The rows are added in one transaction; where it fails, the folders made for it are removed.
"""

from __future__ import annotations

import datetime as dt
import gzip
import io
import json
import lzma
import os
import re
import shutil
import tarfile
import tempfile
import uuid
import zlib
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path, PurePosixPath
from typing import Any

from sqlalchemy import JSON, DateTime, Float, Integer, String, or_, select, update
from sqlalchemy.exc import IntegrityError

from racelab.run_layout import (
    LOCK,
    OWNER_MARKER,
    POPULATION_RECORD,
    RECIPE_RECORD,
    checkpoint_iteration,
)
from racelab.runs.population import FOLDER_KEY, write_population_file
from racelab.runs.store import FINAL, FOREGROUND, STATUSES, Run, RunRow, RunStore, default_workspace, utcnow

MANIFEST = "manifest.json"
FORMAT = 1
KIND = "racelab-runs"
CHECKPOINTS = ("last", "all", "none")
#: Files of a run directory that stay behind: the executor's lock and ownership marker (about this machine).
SKIPPED_FILES = (LOCK, OWNER_MARKER)
_COLUMNS = [c.name for c in RunRow.__table__.columns]
_DATETIMES = {c.name for c in RunRow.__table__.columns if isinstance(c.type, DateTime)}
#: The largest manifest an import reads (a manifest is the rows only; the files are members of their own).
MAX_MANIFEST_BYTES = 256 * 2**20
#: A run's uid as a manifest may give it: it becomes part of folder names.
_UID = re.compile(r"[0-9A-Za-z_-]{1,64}")
_LINKS = ("parent_id", "root_id", "group_id")


class UnsafeArchive(ValueError):
    """The tar holds a member that could write outside the workspace (absolute path, `..`, a link)."""


# ---------------------------------------------------------------------------------------------- export
def select_runs(store: RunStore, ids: Sequence[int] = (), *, all_runs: bool = False, study: str | None = None,
                with_lineage: bool = True) -> list[int]:
    """The ids of the runs to export, in id order: `ids`, every run (`all_runs`) or a study's; with
    `with_lineage`, each run's whole recipe (the runs of its root), the runs it goes on from and the
    members of its population (the runs of its group).
    """
    with store.session() as s:
        q = select(RunRow.id)
        if not all_runs:
            conditions = []
            if ids:
                conditions.append(RunRow.id.in_(list(ids)))
            if study:
                conditions.append(RunRow.study == study)
            if not conditions:
                raise ValueError("nothing selected: give run ids, --all or --study NAME")
            q = q.where(or_(*conditions))
        chosen = set(s.scalars(q).all())
        missing = sorted(set(ids) - chosen)
        if missing:
            raise ValueError(f"no run {', '.join(map(str, missing))} in {store.url}")
        if with_lineage:
            frontier = set(chosen)
            while frontier:
                rows = s.scalars(select(RunRow).where(RunRow.id.in_(list(frontier)))).all()
                roots = {r.root_id for r in rows if r.root_id is not None}
                parents = {r.parent_id for r in rows if r.parent_id is not None}
                groups = {r.group_id for r in rows if r.group_id is not None}
                more: set[int] = set()
                if roots:
                    more |= set(s.scalars(select(RunRow.id).where(RunRow.root_id.in_(list(roots)))).all())
                if groups:
                    more |= set(s.scalars(select(RunRow.id).where(RunRow.group_id.in_(list(groups)))).all())
                if parents:
                    more |= set(s.scalars(select(RunRow.id).where(RunRow.id.in_(list(parents)))).all())
                frontier = more - chosen
                chosen |= frontier
        return sorted(chosen)


def ensure_uids(store: RunStore, ids: Iterable[int]) -> dict[int, str]:
    """The uid of each run; a run without one gets a new one, stored, so that a later export gives the same."""
    ids = list(ids)
    with store.session() as s:
        rows = s.scalars(select(RunRow).where(RunRow.id.in_(ids))).all()
        for row in rows:
            if not row.uid:
                # only where it is still empty: two exports at once agree on the one written first
                s.execute(update(RunRow).where(RunRow.id == row.id, RunRow.uid.is_(None))
                          .values(uid=uuid.uuid4().hex))
    with store.session() as s:
        return dict(s.execute(select(RunRow.id, RunRow.uid).where(RunRow.id.in_(ids))).all())


def _row_record(row: RunRow) -> dict[str, Any]:
    record = {}
    for name in _COLUMNS:
        value = getattr(row, name)
        if isinstance(value, dt.datetime):
            if value.tzinfo is None:  # SQLite drops the zone; the store writes UTC
                value = value.replace(tzinfo=dt.timezone.utc)
            value = value.isoformat()
        record[name] = value
    return record


def run_files(run_dir: Path, checkpoints: str = "last") -> list[Path]:
    """The files of `run_dir` an export takes (relative paths): regular files only, no lock or owner marker,
    the checkpoints `checkpoints` says (all, the last model_<k>.pt, none).
    """
    if checkpoints not in CHECKPOINTS:
        raise ValueError(f"checkpoints must be one of {', '.join(CHECKPOINTS)} (got {checkpoints!r})")
    files: list[Path] = []
    found: list[tuple[int, Path]] = []
    for path in sorted(run_dir.rglob("*")):
        if path.is_symlink() or not path.is_file():
            continue
        rel = path.relative_to(run_dir)
        if rel.name in SKIPPED_FILES or rel.name.endswith((".tmp", ".corrupt")):
            continue
        k = checkpoint_iteration(rel.name) if len(rel.parts) == 1 else None
        if k is not None:
            found.append((k, rel))
            continue
        files.append(rel)
    found.sort()
    if checkpoints == "all":
        files += [rel for _, rel in found]
    elif checkpoints == "last" and found:
        files.append(found[-1][1])
    return sorted(files)


def _training_folder(run_dir: Path, run_id: int) -> str | None:
    """The name of the training folder a recipe's stage or a population's member has its directory in
    (`platform train --run-dir`, with recipe.json; a population's, with population.json), where it is in one.
    """
    for name in (RECIPE_RECORD, POPULATION_RECORD):
        try:
            record = json.loads((run_dir.parent / name).read_text())
        except (OSError, json.JSONDecodeError):
            continue
        if isinstance(record, dict) and run_id in record.get("runs", []):
            return run_dir.parent.name
    return None


@dataclass
class ExportSummary:
    """What an export wrote."""

    path: Path
    runs: list[int]
    files: int
    missing_dirs: list[int] = field(default_factory=list)
    bytes: int = 0


def export_runs(store: RunStore, out: str | Path, ids: Sequence[int] = (), *, all_runs: bool = False,
                study: str | None = None, with_lineage: bool = True, checkpoints: str = "last") -> ExportSummary:
    """Write the selected runs (`select_runs`) with their directories to the tar `out` (gzipped when its
    name ends .gz or .tgz).
    """
    if checkpoints not in CHECKPOINTS:
        raise ValueError(f"--checkpoints must be one of {', '.join(CHECKPOINTS)} (got {checkpoints!r})")
    chosen = select_runs(store, ids, all_runs=all_runs, study=study, with_lineage=with_lineage)
    if not chosen:
        raise ValueError(f"no runs selected in {store.url}")
    ensure_uids(store, chosen)
    with store.session() as s:
        rows = s.scalars(select(RunRow).where(RunRow.id.in_(chosen)).order_by(RunRow.id)).all()
        records = [_row_record(r) for r in rows]
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    mode = "w:gz" if out.name.endswith((".gz", ".tgz")) else "w"
    summary = ExportSummary(path=out, runs=[r["id"] for r in records], files=0)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    planned: list[tuple[str, Path, list[Path]]] = []
    for record in records:
        run_dir = Path(record["run_dir"]) if record["run_dir"] else None
        record["files"] = None
        record["folder"] = None
        if run_dir is None:
            continue
        if not run_dir.is_dir():
            summary.missing_dirs.append(record["id"])
            continue
        arc = f"runs/{record['uid']}"
        record["files"] = arc
        record["folder"] = _training_folder(run_dir, record["id"])
        planned.append((arc, run_dir, run_files(run_dir, checkpoints)))
    manifest = {"format": FORMAT, "kind": KIND, "exported_at": utcnow().isoformat(), "checkpoints": checkpoints,
                "source": {"dialect": store.engine.dialect.name}, "runs": records}
    try:
        with tarfile.open(tmp, mode) as tar:
            data = json.dumps(manifest, indent=2, default=str).encode()
            info = tarfile.TarInfo(MANIFEST)
            info.size, info.mtime, info.mode = len(data), int(utcnow().timestamp()), 0o644
            tar.addfile(info, io.BytesIO(data))
            for arc, run_dir, files in planned:
                for rel in files:
                    member = tar.gettarinfo(str(run_dir / rel), arcname=f"{arc}/{rel.as_posix()}")
                    member.uid = member.gid = 0
                    member.uname = member.gname = ""
                    with open(run_dir / rel, "rb") as f:
                        tar.addfile(member, f)
                    summary.files += 1
        tmp.replace(out)
    finally:
        tmp.unlink(missing_ok=True)
    summary.bytes = out.stat().st_size
    return summary


# ---------------------------------------------------------------------------------------------- import
def check_members(tar: tarfile.TarFile) -> list[tarfile.TarInfo]:
    """Every member, refusing the whole archive if one is not a plain file or folder at a relative path
    without `..` (links, devices, absolute paths).
    """
    members = tar.getmembers()
    for m in members:
        name = PurePosixPath(m.name.replace("\\", "/"))
        if m.name.startswith(("/", "\\")) or name.is_absolute() or ".." in name.parts or re.match(r"^[A-Za-z]:",
                                                                                                  m.name):
            raise UnsafeArchive(f"unsafe member {m.name!r}: an absolute path or one with '..'")
        if m.issym() or m.islnk():
            raise UnsafeArchive(f"unsafe member {m.name!r}: a link")
        if not (m.isfile() or m.isdir()):
            raise UnsafeArchive(f"unsafe member {m.name!r}: not a regular file or folder")
    return members


def _open(path: str | Path) -> tarfile.TarFile:
    try:
        return tarfile.open(path, "r:*")
    except tarfile.TarError as exc:
        raise ValueError(f"{path}: not a tar file of `platform runs export` ({exc})") from None


#: What reading a truncated or damaged tar (or its compression) raises.
_READ_ERRORS = (tarfile.TarError, EOFError, zlib.error, lzma.LZMAError, gzip.BadGzipFile)


@contextmanager
def _reading(path: str | Path) -> Iterator[None]:
    try:
        yield
    except _READ_ERRORS as exc:
        raise ValueError(f"{path}: a truncated or damaged tar file ({type(exc).__name__}: {exc})") from None


def read_manifest(path: str | Path) -> dict[str, Any]:
    """The manifest of an export file (after checking its members and its rows)."""
    with _open(path) as tar, _reading(path):
        check_members(tar)
        return _manifest(tar, path)


def _manifest(tar: tarfile.TarFile, path: str | Path) -> dict[str, Any]:
    try:
        info = tar.getmember(MANIFEST)
    except KeyError:
        info = None
    if info is None or not info.isfile():
        raise ValueError(f"{path}: no {MANIFEST}; not a file of `platform runs export`")
    if info.size > MAX_MANIFEST_BYTES:
        raise ValueError(f"{path}: {MANIFEST} is {info.size} bytes; an import reads at most {MAX_MANIFEST_BYTES}")
    try:
        manifest = json.loads(tar.extractfile(info).read())
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise ValueError(f"{path}: {MANIFEST} is not JSON ({exc})") from None
    if not isinstance(manifest, dict):
        raise ValueError(f"{path}: {MANIFEST} is not a JSON object")
    if manifest.get("kind") != KIND or manifest.get("format") != FORMAT:
        raise ValueError(f"{path}: a manifest of kind {manifest.get('kind')!r} format {manifest.get('format')!r}; "
                         f"expected {KIND!r} format {FORMAT}")
    if not isinstance(manifest.get("runs"), list):
        raise ValueError(f"{path}: {MANIFEST}: 'runs' must be a list of runs (got {_shown(manifest.get('runs'))})")
    seen: dict[str, set] = {"id": set(), "uid": set()}
    for k, record in enumerate(manifest["runs"]):
        _check_record(path, k, record)
        for key, values in seen.items():
            if record[key] in values:
                raise ValueError(f"{path}: {_where(k, record)}: another run of the file has the {key!r} "
                                 f"{record[key]!r}")
            values.add(record[key])
    return manifest


def _shown(value: Any) -> str:
    return "nothing" if value is None else repr(value) if len(repr(value)) <= 60 else repr(value)[:57] + "..."


def _where(k: int, record: Any) -> str:
    run_id = record.get("id") if isinstance(record, dict) else None
    return f"run {run_id} ({MANIFEST} runs[{k}])" if _is_int(run_id) else f"{MANIFEST} runs[{k}]"


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_datetime(value: Any) -> bool:
    try:
        dt.datetime.fromisoformat(value)
    except (TypeError, ValueError):
        return False
    return True


def _column_check(column: Any) -> tuple[str, Callable[[Any], bool]]:
    """What a manifest's value of `column` must be, and its test."""
    kind = column.type
    if isinstance(kind, Integer):
        return "an integer", _is_int
    if isinstance(kind, Float):
        return "a number", lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)
    if isinstance(kind, DateTime):
        return "an ISO date and time", _is_datetime
    if isinstance(kind, String):
        if kind.length is None:
            return "text", lambda v: isinstance(v, str)
        return f"text of at most {kind.length} characters", lambda v: isinstance(v, str) and len(v) <= kind.length
    if isinstance(kind, JSON):
        return "JSON", lambda v: True
    raise TypeError(f"no manifest check for the column {column.name} ({kind})")


_CHECKS: dict[str, tuple[str, Callable[[Any], bool]]] = {
    **{c.name: _column_check(c) for c in RunRow.__table__.columns},
    "uid": ("1 to 64 letters, digits, '-' or '_'", lambda v: isinstance(v, str) and _UID.fullmatch(v) is not None),
    "status": (f"one of {', '.join(STATUSES)}", lambda v: v in STATUSES),
    "config": ("a JSON object", lambda v: isinstance(v, dict)),
    "stage": ("a JSON object with an integer count", lambda v: isinstance(v, dict) and _is_int(v.get("count", 1))),
    "files": ("the folder runs/<uid> of the tar", lambda v: isinstance(v, str)
              and re.fullmatch(r"runs/[0-9A-Za-z_-]+", v) is not None),
    "folder": ("a folder name", lambda v: isinstance(v, str) and len(v) <= 1000),
}
#: Keys a manifest's record must give a value (the others may be missing or null where their column may).
_REQUIRED = ("id", "uid", *(c.name for c in RunRow.__table__.columns
                            if not c.nullable and c.default is None and not c.primary_key))
_NULLABLE = {*(c.name for c in RunRow.__table__.columns if c.nullable), "files", "folder"}


def _check_record(path: str | Path, k: int, record: Any) -> None:
    """A manifest's run record as an import may take it: every value of the type of its column, so that a
    broken or crafted file is an error naming the key, not a traceback or a row no store could have made.
    """
    if not isinstance(record, dict):
        raise ValueError(f"{path}: {MANIFEST} runs[{k}] must be a JSON object (got {_shown(record)})")
    for key in _REQUIRED:
        if record.get(key) is None:
            what = _CHECKS[key][0]
            raise ValueError(f"{path}: {_where(k, record)}: {key!r} must be {what} (got nothing)")
    for key, (what, ok) in _CHECKS.items():
        if key not in record or (record[key] is None and key in _NULLABLE):
            continue
        if not ok(record[key]):
            error = UnsafeArchive if key in ("uid", "files") else ValueError  # they name folders
            raise error(f"{path}: {_where(k, record)}: {key!r} must be {what} (got {_shown(record[key])})")


def _safe_name(name: str) -> str:
    cleaned = "".join(c if c.isalnum() or c in "-_." else "_" for c in name).strip(".")[:100]
    return cleaned or "run"


def _free_path(parent: Path, name: str, uid: str, taken: set[Path]) -> Path:
    """parent/name, else parent/name-<uid8>, else with a counter: a path no folder has (nor one planned)."""
    candidates = [parent / name, parent / f"{name}-{uid[:8]}"]
    candidates += [parent / f"{name}-{uid[:8]}-{k}" for k in range(2, 1000)]
    for path in candidates:
        if path not in taken and not path.exists() and not path.is_symlink():
            taken.add(path)
            return path
    raise FileExistsError(f"no free folder for {name} in {parent}")


def _parse_row(record: dict[str, Any]) -> dict[str, Any]:
    values = {k: record.get(k) for k in _COLUMNS if k in record and k not in ("id", *_LINKS)}
    for k in _DATETIMES:
        if isinstance(values.get(k), str):  # the instant in UTC, as the store writes it (SQLite keeps no zone)
            when = dt.datetime.fromisoformat(values[k])
            values[k] = (when.replace(tzinfo=dt.timezone.utc) if when.tzinfo is None
                         else when.astimezone(dt.timezone.utc))
    if values.get("status") == "running":
        # Its training goes on where it was exported; here no worker holds it, so it must not look running
        # (nor be requeued by the stale-heartbeat rule and trained a second time).
        where = values.get("host") or values.get("worker") or "another machine"
        values.update(status="cancelled", finished_at=utcnow(), cancel_requested=0,
                      error=f"{EXPORTED_RUNNING} on {where}; its results come with an export taken after it "
                            "finished")
    return values


#: The error of a run imported from an export taken while it trained (it arrives cancelled).
EXPORTED_RUNNING = "cancelled: exported while it trained"


@dataclass
class ImportSummary:
    """What an import added: source id → target id of the new rows, and the uids the target had already;
    `behind`: of those, the runs the target holds unfinished (queued, or cancelled as `EXPORTED_RUNNING`) that
    the file has finished, source id → (target id, status here, status in the file). An import never
    overwrites: they stay as they are here.
    """

    imported: dict[int, int]
    skipped: dict[int, int]
    dirs: dict[int, str]
    behind: dict[int, tuple[int, str, str]] = field(default_factory=dict)


def import_runs(store: RunStore, path: str | Path, *, workspace: str | Path | None = None) -> ImportSummary:
    """Add the runs of the export file `path` that `store` does not hold yet (by uid), their directories
    unpacked under `workspace` (default $RACELAB_WORKSPACE or ./runs) at free paths: a recipe's stages
    together in a training folder with a recipe.json for this store, a population's members in one with a
    population.json, a single run in its own folder.
    """
    workspace = Path(workspace).resolve() if workspace is not None else default_workspace()
    path = Path(path)
    with _open(path) as tar:
        with _reading(path):
            members = check_members(tar)
            manifest = _manifest(tar, path)
        records = sorted(manifest["runs"], key=lambda r: r["id"])
        try:
            return _import_new(store, tar, members, records, path, workspace)
        except IntegrityError:
            # Another import added some of these uids between our look and our rows (the unique index refused
            # ours, and nothing of this one was kept): this time they are known and left as they are.
            return _import_new(store, tar, members, records, path, workspace)


def _import_new(store: RunStore, tar: tarfile.TarFile, members: list[tarfile.TarInfo], records: list[dict],
                path: Path, workspace: Path) -> ImportSummary:
    """Add the rows (and unpack the directories) of the records whose uid `store` does not hold yet."""
    uids = [r["uid"] for r in records]
    with store.session() as s:
        held = {uid: (run_id, status, error or "") for uid, run_id, status, error in s.execute(
            select(RunRow.uid, RunRow.id, RunRow.status, RunRow.error).where(RunRow.uid.in_(uids))).all()}
    known = {uid: run_id for uid, (run_id, _, _) in held.items()}
    new = [r for r in records if r["uid"] not in known]
    skipped = {r["id"]: known[r["uid"]] for r in records if r["uid"] in known}
    behind = {r["id"]: (run_id, status, r["status"]) for r in records if r["uid"] in held
              for run_id, status, error in [held[r["uid"]]]
              if r.get("status") in FINAL and (status not in FINAL or error.startswith(EXPORTED_RUNNING))
              and r.get("error", "") != error}
    if not new:
        return ImportSummary(imported={}, skipped=skipped, dirs={}, behind=behind)
    workspace.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=".import-", dir=workspace))
    try:
        wanted = {r["files"] for r in new if r.get("files")}
        chosen = [m for m in members if "/".join(m.name.split("/")[:2]) in wanted]
        with _reading(path):
            tar.extractall(staging, members=chosen, filter="data")
        return replace(_add_rows(store, new, skipped, staging, workspace, records), behind=behind)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def _dir_name(record: dict[str, Any], new_id: int) -> str:
    """The folder name of an imported run: its source folder's, with the new id where a worker had named it
    <id>-<name> (racelab.runs.executor.run_directory), so that it does not carry another store's id.
    """
    source = PurePosixPath(str(record.get("run_dir") or "").replace("\\", "/")).name
    worker = re.fullmatch(rf"{record['id']:06d}-(.+)", source)
    if worker or not source:
        return _safe_name(f"{new_id:06d}-{worker.group(1) if worker else record.get('name') or 'run'}")
    return _safe_name(source)


def _add_rows(store: RunStore, new: list[dict], skipped: dict[int, int], staging: Path, workspace: Path,
              records: list[dict]) -> ImportSummary:
    by_id = {r["id"]: r for r in new}
    every = {r["id"]: r for r in records}
    taken: set[Path] = set()
    moved: list[Path] = []
    try:
        with store.session() as s:
            rows: dict[int, RunRow] = {}
            for r in new:
                row = RunRow(**_parse_row(r))
                row.run_dir = ""
                s.add(row)
                rows[r["id"]] = row
            s.flush()
            ids = {**skipped, **{sid: row.id for sid, row in rows.items()}}
            for sid, row in rows.items():
                r = by_id[sid]
                row.parent_id = ids.get(r["parent_id"]) if r.get("parent_id") is not None else None
                row.root_id = ids.get(r["root_id"]) if r.get("root_id") is not None else None
                row.group_id = ids.get(r["group_id"]) if r.get("group_id") is not None else None  # a population
            # A run imported before without the runs it goes on from or its population's first member
            # (--no-with-lineage) gets its links now.
            joined: dict[int, RunRow] = {}  # source id → a run of the target that joins its population now
            for r in records:
                if r["id"] in skipped and any(r.get(link) in rows for link in _LINKS):
                    held = s.get(RunRow, skipped[r["id"]])
                    for link in _LINKS:
                        if getattr(held, link) is None and r.get(link) in rows:
                            setattr(held, link, rows[r[link]].id)
                            if link == "group_id":
                                joined[r["id"]] = held
            # Where each directory goes: a recipe's stages (their training folder in the source) together, and
            # a population's members (where its first member is here too).
            folders: dict[tuple[str, str, int], Path] = {}
            targets: dict[int, Path] = {}
            placed: dict[int, tuple[str, str, int]] = {}
            for sid, row in rows.items():
                r = by_id[sid]
                if not r.get("files") or not (staging / r["files"]).is_dir():
                    continue
                group = r.get("folder")
                key = (("recipe", group, r["root_id"]) if group and r.get("root_id") is not None else
                       ("population", group, r["group_id"]) if group and row.group_id is not None else None)
                if key is not None:
                    if key not in folders:
                        uid = by_id.get(key[2], r)["uid"]
                        folders[key] = _free_path(workspace, _safe_name(group), uid, taken)
                        folders[key].mkdir(parents=True)
                        moved.append(folders[key])
                    targets[sid] = _free_path(folders[key], _dir_name(r, row.id), r["uid"], taken)
                    placed[sid] = key
                else:
                    targets[sid] = _free_path(workspace, _dir_name(r, row.id), r["uid"], taken)
                shutil.move(str(staging / r["files"]), str(targets[sid]))
                if key is None:
                    moved.append(targets[sid])
                row.run_dir = str(targets[sid])
                if (row.owner or "").startswith(FOREGROUND):  # a training folder's: this machine's path
                    row.owner = f"{FOREGROUND}{targets[sid].parent if key else targets[sid]}"[:200]
            # A population's members that name its training folder name the one here, or none where it is not
            # here (never the source machine's path).
            here = {key[2]: folder for key, folder in folders.items() if key[0] == "population"}
            for sid, row in [*rows.items(), *joined.items()]:
                r = every[sid]
                if isinstance(r.get("origin"), dict) and FOLDER_KEY in r["origin"]:
                    origin = {k: v for k, v in (row.origin or {}).items() if k != FOLDER_KEY}
                    if r.get("group_id") in here:
                        origin[FOLDER_KEY] = str(here[r["group_id"]])
                    row.origin = origin
            # A training folder that holds the whole recipe gets the recipe.json `platform train` writes; a
            # population's, the population.json where every member has its directory; a single run's training
            # folder is its own directory.
            for key, folder in folders.items():
                kind, _, lineage = key
                inside = sorted(sid for sid in targets if placed.get(sid) == key)
                if kind == "recipe":
                    count = max(int((by_id[sid].get("stage") or {}).get("count", 1)) for sid in inside)
                    if len(inside) == count:
                        _write_recipe(folder, store, [(rows[sid].id, targets[sid]) for sid in inside])
                    continue
                group_id = ids[lineage]
                s.flush()
                members = s.scalars(select(RunRow).where(RunRow.group_id == group_id).order_by(RunRow.id)).all()
                if all(m.run_dir for m in members):
                    write_population_file(folder, store, folder.name, [Run.of(m) for m in members],
                                          dirs={m.id: m.run_dir for m in members})
            for sid, target in targets.items():
                if sid not in placed and (target / RECIPE_RECORD).is_file():
                    _write_recipe(target, store, [(rows[sid].id, target)])
            s.flush()
            result = ImportSummary(imported={sid: row.id for sid, row in rows.items()}, skipped=skipped,
                                   dirs={rows[sid].id: str(t) for sid, t in targets.items()})
    except BaseException:
        for folder in moved:
            shutil.rmtree(folder, ignore_errors=True)
        raise
    return result


def _write_recipe(folder: Path, store: RunStore, runs: list[tuple[int, Path]]) -> None:
    record = {"db": store.url, "runs": [i for i, _ in runs], "dirs": {str(i): str(d) for i, d in runs}}
    (folder / RECIPE_RECORD).write_text(json.dumps(record, indent=2))
