"""`platform runs import` of files that come from another machine: crafted, broken or oversized tars and
manifests are refused with an error naming the file and the key (nothing written, no row added), an import
that fails halfway leaves nothing, a population travels as a group. Real SQLite stores and real tar files,
no training.
"""

from __future__ import annotations

import datetime as dt
import io
import json
import tarfile
from pathlib import Path

import pytest
from sqlalchemy import select

from racelab.run_layout import POPULATION_RECORD
from racelab.runs import RunStore
from racelab.runs.population import FOLDER_KEY, member_dir, population_folder, write_population_file
from racelab.runs.store import RunRow
from racelab.runs.transfer import (
    EXPORTED_RUNNING,
    MANIFEST,
    UnsafeArchive,
    export_runs,
    import_runs,
    read_manifest,
)

from .conftest import cli


def _record(run_id: int, uid: str, **values) -> dict:
    return {"id": run_id, "uid": uid, "name": f"run-{run_id}", "config": {}, "seed": 0, "files": None, **values}


def _archive(path: Path, runs: list[dict] | None = None, files: dict[str, bytes] | None = None, *,
             manifest: bytes | None = None) -> Path:
    """A tar as `platform runs export` writes it: manifest.json (`manifest`, else one of `runs`), then `files`."""
    if manifest is None:
        manifest = json.dumps({"format": 1, "kind": "racelab-runs", "checkpoints": "last", "runs": runs}).encode()
    with tarfile.open(path, "w") as tar:
        info = tarfile.TarInfo(MANIFEST)
        info.size = len(manifest)
        tar.addfile(info, io.BytesIO(manifest))
        for name, data in (files or {}).items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    return path


def _rows(store: RunStore) -> list[RunRow]:
    with store.session() as s:
        return list(s.scalars(select(RunRow)).all())


def _tree(folder: Path) -> list[str]:
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*"))


def test_a_uid_that_is_a_path_cannot_place_a_directory_outside_the_workspace(tmp_path):
    # "a" is taken by run 2, so run 3 would go to a-<uid[:8]>, i.e. a-/../../x: the parent of the workspace
    base = tmp_path / "base"
    runs = [_record(1, "aaaa", run_dir="/gpu/a-", files="runs/aaaa"),
            _record(2, "cccc", run_dir="/gpu/a", files="runs/cccc"),
            _record(3, "/../../x", run_dir="/gpu/a", files="runs/bbbb")]
    archive = _archive(tmp_path / "uid.tar", runs, {"runs/aaaa/f": b"a", "runs/cccc/f": b"c",
                                                    "runs/bbbb/evil": b"evil"})
    target = RunStore(f"sqlite:///{tmp_path / 't.db'}")
    with pytest.raises(UnsafeArchive, match=r"uid.tar: run 3 .*uid"):
        import_runs(target, archive, workspace=base / "ws")
    assert _rows(target) == [] and not base.exists() and not (tmp_path / "x").exists()


BROKEN = {  # what the manifest says → a piece of the error
    "not JSON": (b"{", "not JSON"),
    "nested too deep": (b'{"runs": ' + b"[" * 100_000 + b"]" * 100_000 + b"}", "not JSON"),
    "not an object": (b"[]", "not a JSON object"),
    "no runs": (json.dumps({"format": 1, "kind": "racelab-runs"}).encode(), "'runs'"),
    "runs not a list": (json.dumps({"format": 1, "kind": "racelab-runs", "runs": {"a": 1}}).encode(), "'runs'"),
}
BAD_RECORDS = {  # a record of runs → a piece of the error
    "a record that is text": ("x", "runs[0]"),
    "no id": ({"uid": "u1", "name": "x", "config": {}}, "'id'"),
    "an id that is text": (_record("1", "u1", run_dir="/gpu/000001-x", files="runs/u1"), "'id'"),
    "no uid": (_record(1, None), "'uid'"),
    "a uid too long": (_record(1, "u" * 65), "'uid'"),
    "no name": ({"id": 1, "uid": "u1", "config": {}}, "'name'"),
    "a name too long": (_record(1, "u1", name="n" * 201), "'name'"),
    "a seed that is text": (_record(1, "u1", seed="abc"), "'seed'"),
    "a config that is a list": (_record(1, "u1", config=[1]), "'config'"),
    "an unknown status": (_record(1, "u1", status="hacked"), "'status'"),
    "a date that is no date": (_record(1, "u1", created_at="yesterday"), "'created_at'"),
    "a parent that is text": (_record(1, "u1", parent_id="zz"), "'parent_id'"),
    "a stage that is text": (_record(1, "u1", stage="x", folder="r", root_id=1, run_dir="/gpu/r/1-x",
                                     files="runs/u1"), "'stage'"),
    "a stage count that is text": (_record(1, "u1", stage={"count": "many"}, folder="r", root_id=1,
                                           run_dir="/gpu/r/1-x", files="runs/u1"), "'stage'"),
    "a folder that is a number": (_record(1, "u1", folder=7, files="runs/u1"), "'folder'"),
}


@pytest.mark.parametrize("case", [*BROKEN, *BAD_RECORDS, "two runs of one id", "two runs of one uid"])
def test_a_malformed_manifest_is_an_error_naming_the_file_and_the_key(tmp_path, case):
    if case in BROKEN:
        raw, expected = BROKEN[case]
        archive = _archive(tmp_path / "bad.tar", manifest=raw)
    else:
        if case in BAD_RECORDS:
            runs, expected = [BAD_RECORDS[case][0]], BAD_RECORDS[case][1]
        elif case == "two runs of one id":
            runs, expected = [_record(1, "u1"), _record(1, "u2")], "'id'"
        else:
            runs, expected = [_record(1, "u1"), _record(2, "u1")], "'uid'"
        archive = _archive(tmp_path / "bad.tar", runs, {"runs/u1/f": b"x"})
    target = RunStore(f"sqlite:///{tmp_path / 't.db'}")
    for read in (read_manifest, lambda p: import_runs(target, p, workspace=tmp_path / "ws")):
        with pytest.raises(ValueError) as exc:
            read(archive)
        assert str(exc.value).startswith(f"{archive}: ") and expected in str(exc.value), str(exc.value)
    assert _rows(target) == [] and not (tmp_path / "ws").exists()
    # the command says so in one line (an exception would escape CliRunner here, with catch_exceptions off)
    result = cli("runs", "import", str(archive), "--db", f"sqlite:///{tmp_path / 'cli.db'}",
                 "--workspace", str(tmp_path / "ws"))
    assert result.exit_code == 2 and expected in result.output, result.output


def test_an_oversized_manifest_is_refused_before_it_is_read(tmp_path):
    from racelab.runs.transfer import MAX_MANIFEST_BYTES

    archive = tmp_path / "huge.tar"
    info = tarfile.TarInfo(MANIFEST)
    info.size = MAX_MANIFEST_BYTES + 1
    with open(archive, "wb") as f:  # a real tar whose manifest is all zeros, sparse on disk
        f.write(info.tobuf(tarfile.DEFAULT_FORMAT, tarfile.ENCODING, "surrogateescape"))
        f.seek(-(-info.size // 512) * 512 + 2 * 512, io.SEEK_CUR)
        f.truncate()
    with tarfile.open(archive) as tar:
        assert tar.getmember(MANIFEST).size == MAX_MANIFEST_BYTES + 1
    target = RunStore(f"sqlite:///{tmp_path / 't.db'}")
    with pytest.raises(ValueError, match=rf"huge.tar: {MANIFEST} is {MAX_MANIFEST_BYTES + 1} bytes"):
        import_runs(target, archive, workspace=tmp_path / "ws")
    assert _rows(target) == []


@pytest.mark.parametrize("name", ["cut.tar", "cut.tar.gz"])
def test_a_truncated_archive_is_an_error_naming_the_file(tmp_path, name):
    source = RunStore(f"sqlite:///{tmp_path / 'gpu.db'}")
    run = source.create_run(name="big", config={}, seed=0)
    run_dir = tmp_path / "gpu" / f"{run.id:06d}-big"
    run_dir.mkdir(parents=True)
    (run_dir / "a.txt").write_text("a")
    (run_dir / "model_1.pt").write_bytes(bytes(range(256)) * 1200)
    source.set_run_dir(run.id, str(run_dir))
    full = tmp_path / f"full-{name}"
    export_runs(source, full, [run.id])
    data = full.read_bytes()
    archive = tmp_path / name
    archive.write_bytes(data[: len(data) * 2 // 3])
    target = RunStore(f"sqlite:///{tmp_path / 't.db'}")
    with pytest.raises(ValueError, match=rf"^{archive}: "):
        import_runs(target, archive, workspace=tmp_path / "ws")
    assert _rows(target) == [] and _tree(tmp_path / "ws") == []  # no staging folder left
    result = cli("runs", "import", str(archive), "--db", f"sqlite:///{tmp_path / 'cli.db'}",
                 "--workspace", str(tmp_path / "ws"))
    assert result.exit_code == 2 and f"error: {archive}: " in result.output, result.output


@pytest.mark.parametrize("kind", ["chardev", "blockdev", "fifo"])
def test_a_device_or_fifo_member_refuses_the_archive(tmp_path, kind):
    archive = _archive(tmp_path / f"{kind}.tar", [_record(1, "u1", files="runs/u1")])
    member = tarfile.TarInfo("runs/u1/dev")
    member.type = {"chardev": tarfile.CHRTYPE, "blockdev": tarfile.BLKTYPE, "fifo": tarfile.FIFOTYPE}[kind]
    member.devmajor, member.devminor = 1, 3
    with tarfile.open(archive, "a") as tar:
        tar.addfile(member)
    target = RunStore(f"sqlite:///{tmp_path / 't.db'}")
    with pytest.raises(UnsafeArchive, match="not a regular file or folder"):
        import_runs(target, archive, workspace=tmp_path / "ws")
    assert _rows(target) == [] and not (tmp_path / "ws").exists()


def test_a_run_dir_outside_the_workspace_is_not_where_the_run_lands(tmp_path):
    outside = tmp_path / "outside"
    outside.mkdir()
    runs = [_record(1, "u1", run_dir=str(outside), files="runs/u1"),
            _record(2, "u2", run_dir="../../../etc", files="runs/u2"),
            _record(3, "u3", run_dir=str(outside / "gone"))]  # no files: no directory here
    archive = _archive(tmp_path / "dirs.tar", runs, {"runs/u1/f": b"1", "runs/u2/f": b"2"})
    target = RunStore(f"sqlite:///{tmp_path / 't.db'}")
    done = import_runs(target, archive, workspace=tmp_path / "ws")
    assert [target.get(done.imported[k]).run_dir for k in (1, 2, 3)] == [
        str(tmp_path / "ws" / "outside"), str(tmp_path / "ws" / "etc"), ""]
    assert list(outside.iterdir()) == []


def test_timestamps_with_a_zone_are_stored_as_the_same_instant(tmp_path):
    # a PostgreSQL session in another zone gives its timestamps with that offset
    archive = _archive(tmp_path / "tz.tar", [_record(1, "u1", created_at="2024-01-01T12:00:00+02:00",
                                                     finished_at="2024-01-01T13:00:00")])
    target = RunStore(f"sqlite:///{tmp_path / 't.db'}")
    run = target.get(import_runs(target, archive, workspace=tmp_path / "ws").imported[1])
    assert run.created_at == dt.datetime(2024, 1, 1, 10, tzinfo=dt.timezone.utc)
    assert run.finished_at == dt.datetime(2024, 1, 1, 13, tzinfo=dt.timezone.utc)  # no zone: UTC


def test_two_stages_that_name_one_directory_get_one_each(tmp_path):
    stage = {"name": "x", "count": 2}
    runs = [_record(1, "u1", run_dir="/gpu/r/1-x", files="runs/u1", folder="r", root_id=1, stage=stage),
            _record(2, "u2", run_dir="/gpu/r/1-x", files="runs/u2", folder="r", root_id=1, parent_id=1,
                    stage=stage)]
    archive = _archive(tmp_path / "stages.tar", runs, {"runs/u1/a": b"1", "runs/u2/b": b"2"})
    target = RunStore(f"sqlite:///{tmp_path / 't.db'}")
    done = import_runs(target, archive, workspace=tmp_path / "ws")
    first, second = (Path(target.get(done.imported[k]).run_dir) for k in (1, 2))
    assert first != second and first.parent == second.parent == tmp_path / "ws" / "r"
    assert _tree(first) == ["a"] and _tree(second) == ["b"]


def test_an_import_that_fails_halfway_adds_no_row_and_leaves_no_folder(tmp_path):
    runs = [_record(1, "u1", run_dir="/gpu/first", files="runs/u1"),
            _record(2, "u2", run_dir="/gpu/second", files="runs/u2")]
    archive = _archive(tmp_path / "two.tar", runs, {"runs/u1/f": b"1", "runs/u2/f": b"2"})
    target = RunStore(f"sqlite:///{tmp_path / 't.db'}")
    mine = target.create_run(name="mine", config={}, seed=0)
    workspace = tmp_path / "ws"
    # every folder the second run could take is taken: it fails after the first run's folder is in place
    for name in ["second", "second-u2", *(f"second-u2-{k}" for k in range(2, 1000))]:
        (workspace / name).mkdir(parents=True)
    before = _tree(workspace)
    with pytest.raises(FileExistsError, match="no free folder for second"):
        import_runs(target, archive, workspace=workspace)
    assert [r.id for r in _rows(target)] == [mine.id] and _tree(workspace) == before
    (workspace / "second").rmdir()
    done = import_runs(target, archive, workspace=workspace)  # and it goes through once the way is free
    assert sorted(done.imported) == [1, 2] and not done.skipped


def test_ids_outside_the_file_never_point_at_a_targets_unrelated_runs(tmp_path):
    target = RunStore(f"sqlite:///{tmp_path / 't.db'}")
    mine = [target.create_run(name=f"mine-{k}", config={}, seed=k) for k in range(3)]
    # a stage and a member whose parent, root and group are runs 1 and 2 of the source, not in the file
    runs = [_record(3, "u3", parent_id=2, root_id=1, stage={"name": "polish", "count": 2}),
            _record(4, "u4", group_id=1)]
    done = import_runs(target, _archive(tmp_path / "orphans.tar", runs), workspace=tmp_path / "ws")
    for sid in (3, 4):
        run = target.get(done.imported[sid])
        assert (run.parent_id, run.root_id, run.group_id) == (None, None, None)
    assert [target.get(r.id) for r in mine] == mine and target.children_of(mine[1].id) == []


def _population(tmp_path: Path, store: RunStore, size: int = 3):
    """A population's training folder as `platform train --population-config` leaves it."""
    folder = (tmp_path / "gpu" / "populations" / "swarm-1234abcd").resolve()
    runs = store.create_population(members=[{"name": f"m{k}", "config": {"k": k}, "seed": k,
                                             "origin": {FOLDER_KEY: str(folder)}} for k in range(size)],
                                   owner="report:ablations")
    write_population_file(folder, store, folder.name, runs)
    for k, run in enumerate(runs):
        member_dir(folder, k, run).mkdir(parents=True)
        (member_dir(folder, k, run) / "metrics.csv").write_text(f"iteration\n{k}\n")
        store.set_run_dir(run.id, str(member_dir(folder, k, run)))
    return folder, runs


def test_a_population_member_brings_its_group_into_one_folder_of_the_target(tmp_path):
    source = RunStore(f"sqlite:///{tmp_path / 'gpu.db'}")
    folder, members = _population(tmp_path, source)
    export_runs(source, tmp_path / "pop.tar", [members[1].id])  # one member: --with-lineage brings the group
    assert [r["id"] for r in read_manifest(tmp_path / "pop.tar")["runs"]] == [m.id for m in members]
    target = RunStore(f"sqlite:///{tmp_path / 'laptop.db'}")
    for k in range(5):
        target.create_run(name=f"mine-{k}", config={}, seed=k)
    workspace = tmp_path / "ws"
    done = import_runs(target, tmp_path / "pop.tar", workspace=workspace)
    new = [target.get(done.imported[m.id]) for m in members]
    assert [r.group_id for r in new] == [new[0].id] * 3
    here = workspace / folder.name
    assert [Path(r.run_dir) for r in new] == [here / f"{k + 1}-m{k}" for k in range(3)]
    assert all(r.origin == {FOLDER_KEY: str(here)} for r in new)  # not the GPU node's path
    record = json.loads((here / POPULATION_RECORD).read_text())
    assert record == {"db": target.url, "name": folder.name, "group_id": new[0].id, "runs": [r.id for r in new],
                      "dirs": {str(r.id): r.run_dir for r in new}}
    assert population_folder(target, target.group_of(new[0].id)) == here
    rows, tree = target.list(limit=100), _tree(workspace)
    again = import_runs(target, tmp_path / "pop.tar", workspace=workspace)
    assert not again.imported and target.list(limit=100) == rows and _tree(workspace) == tree


def test_a_member_imported_alone_joins_its_group_when_the_group_comes(tmp_path):
    source = RunStore(f"sqlite:///{tmp_path / 'gpu.db'}")
    folder, members = _population(tmp_path, source)
    export_runs(source, tmp_path / "one.tar", [members[2].id], with_lineage=False)
    export_runs(source, tmp_path / "all.tar", [members[0].id])
    target = RunStore(f"sqlite:///{tmp_path / 'laptop.db'}")
    alone = import_runs(target, tmp_path / "one.tar", workspace=tmp_path / "ws").imported[members[2].id]
    assert target.get(alone).group_id is None
    assert FOLDER_KEY not in (target.get(alone).origin or {})  # its population's folder is not here
    done = import_runs(target, tmp_path / "all.tar", workspace=tmp_path / "ws")
    assert done.skipped == {members[2].id: alone}
    head = done.imported[members[0].id]
    group = target.group_of(head)
    assert sorted(r.id for r in group) == sorted([head, done.imported[members[1].id], alone])
    here = tmp_path / "ws" / folder.name
    assert all(r.origin == {FOLDER_KEY: str(here)} for r in group) and population_folder(target, group) == here
    record = json.loads((here / POPULATION_RECORD).read_text())  # the member that came first, where it is
    assert record["dirs"] == {str(r.id): r.run_dir for r in group} and Path(record["dirs"][str(alone)]).is_dir()


def test_a_database_with_the_plain_uid_index_gets_the_unique_one(tmp_path):
    import sqlite3

    db = tmp_path / "old.db"
    RunStore(f"sqlite:///{db}")
    with sqlite3.connect(db) as conn:  # as a store made when uid had a plain index
        names = [n for (n,) in conn.execute("SELECT name FROM sqlite_master WHERE type='index' AND sql LIKE '%uid%'")]
        for name in names:
            conn.execute(f"DROP INDEX {name}")
        conn.execute("CREATE INDEX ix_racelab_runs_uid ON racelab_runs (uid)")
    store = RunStore(f"sqlite:///{db}")
    store.create_run(name="a", config={}, seed=0)
    store.create_run(name="b", config={}, seed=0)  # rows of their own uid each
    with store.session() as s:
        uid = s.scalars(select(RunRow.uid)).first()
    with pytest.raises(Exception, match="UNIQUE"), store.session() as s:
        s.add(RunRow(name="c", config={}, seed=0, status="queued", uid=uid))


def test_imports_of_one_file_at_once_add_its_runs_once(tmp_path):
    import subprocess
    import sys

    runs = [_record(k, f"u{k}", run_dir=f"/gpu/00000{k}-run-{k}", files=f"runs/u{k}", status="succeeded")
            for k in range(1, 9)]
    archive = _archive(tmp_path / "runs.tar", runs, {f"runs/u{k}/metrics.csv": b"iteration\n0\n" for k in range(1, 9)})
    db = f"sqlite:///{tmp_path / 't.db'}"
    RunStore(db)
    script = ("import sys; from racelab.runs import RunStore; from racelab.runs.transfer import import_runs; "
              "print(len(import_runs(RunStore(sys.argv[1]), sys.argv[2], workspace=sys.argv[3]).imported))")
    procs = [subprocess.Popen([sys.executable, "-c", script, db, str(archive), str(tmp_path / "ws")],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(4)]
    outs = [p.communicate(timeout=120) for p in procs]
    assert all(p.returncode == 0 for p in procs), [err for _, err in outs]
    assert sorted(int(out) for out, _ in outs) == [0, 0, 0, 8]  # one import added them, the others found them
    rows = _rows(RunStore(db))
    assert sorted(r.uid for r in rows) == [f"u{k}" for k in range(1, 9)]
    assert sorted(p.name for p in (tmp_path / "ws").iterdir()) == sorted(Path(r.run_dir).name for r in rows)


def test_a_run_imported_while_it_trained_is_named_when_a_later_file_has_it_finished(tmp_path):
    """An import never overwrites: the finished run of a later export is not taken, and the import says so
    and how to take it; after `runs delete --files` the same file brings it."""
    db, ws = f"sqlite:///{tmp_path / 't.db'}", str(tmp_path / "ws")
    running = _archive(tmp_path / "early.tar", [_record(7, "u7", run_dir="/gpu/000007-r", files="runs/u7",
                                                        status="running")], {"runs/u7/metrics.csv": b"iteration\n0\n"})
    finished = _archive(tmp_path / "late.tar", [_record(7, "u7", run_dir="/gpu/000007-r", files="runs/u7",
                                                        status="succeeded", three_lap_time_s=15.0)],
                        {"runs/u7/metrics.csv": b"iteration\n0\n1\n"})
    assert cli("runs", "import", str(running), "--db", db, "--workspace", ws).exit_code == 0
    (held,) = _rows(RunStore(db))
    # No worker here trains it (its training goes on where it was exported), so it is not left running.
    assert held.status == "cancelled" and held.error.startswith(f"{EXPORTED_RUNNING} on ")
    assert RunStore(db).reap_stale(timeout_s=0.0) == []
    out = cli("runs", "import", str(finished), "--db", db, "--workspace", ws)
    assert out.exit_code == 0
    assert f"run 7 is succeeded in the file but cancelled here (as {held.id}): not updated" in out.output
    assert f"platform runs delete {held.id} --files" in out.output
    assert [(r.status, r.three_lap_time_s) for r in _rows(RunStore(db))] == [("cancelled", None)]
    assert "not updated" not in cli("runs", "import", str(running), "--db", db, "--workspace", ws).output

    assert cli("runs", "delete", str(held.id), "--files", "--db", db).exit_code == 0
    assert cli("runs", "import", str(finished), "--db", db, "--workspace", ws).exit_code == 0
    (taken,) = _rows(RunStore(db))
    assert (taken.status, taken.three_lap_time_s) == ("succeeded", 15.0)
    assert (Path(taken.run_dir) / "metrics.csv").read_text() == "iteration\n0\n1\n"
