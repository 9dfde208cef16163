"""`platform runs export/import`: a tiny recipe's runs from one SQLite store into another (and PostgreSQL
where its server is installed): rows, lineage (remapped), results and files; idempotent; clashing ids."""

from __future__ import annotations

import io
import json
import tarfile
from pathlib import Path

import pytest
from sqlalchemy import create_engine, select, text, update

from racelab.runs import RunStore
from racelab.runs.store import RunRow
from racelab.runs.transfer import MANIFEST, UnsafeArchive, export_runs, import_runs, read_manifest, run_files

from .conftest import cli

KEPT_AS_IS = ("name", "experiment", "study", "trial", "config", "evaluation", "seed", "status", "device",
              "git_commit", "host", "error", "attempts", "three_lap_time_s", "success_rate", "gates_passed",
              "results", "progress", "origin", "stage", "uid", "created_at", "started_at", "finished_at")


@pytest.fixture(scope="module")
def archive(trained_recipe, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("transfer") / "runs.tar"
    # the root alone: --with-lineage (the default) brings the whole recipe
    result = cli("runs", "export", str(trained_recipe.ids[0]), "--to", str(out), "--db", trained_recipe.db)
    assert result.exit_code == 0, result.output
    return out


@pytest.fixture(params=["sqlite", pytest.param("postgresql", marks=pytest.mark.slow)])  # a PostgreSQL server
def target_url(request, tmp_path):
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'laptop.db'}"
    url = request.getfixturevalue("postgres_url")
    with create_engine(url).begin() as conn:
        conn.execute(text("DROP TABLE IF EXISTS racelab_runs"))
    return url


def _tree(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_round_trip_keeps_rows_lineage_results_and_files(archive, trained_recipe, target_url, tmp_path):
    source, target = RunStore(trained_recipe.db), RunStore(target_url)
    done = import_runs(target, archive, workspace=tmp_path / "ws")
    assert sorted(done.imported) == trained_recipe.ids and not done.skipped
    before = {r: source.get(r) for r in trained_recipe.ids}
    after = {r: target.get(done.imported[r]) for r in trained_recipe.ids}
    for sid in trained_recipe.ids:
        a, b = before[sid], after[sid]
        for key in KEPT_AS_IS:
            assert getattr(a, key) == getattr(b, key), key
        assert b.run_dir != a.run_dir and Path(b.run_dir).is_dir()
        assert Path(b.run_dir).is_relative_to(tmp_path / "ws")
        files = _tree(Path(a.run_dir))
        expected = {k: v for k, v in files.items() if k in {f.as_posix() for f in run_files(Path(a.run_dir))}}
        assert _tree(Path(b.run_dir)) == expected
        checkpoints = sorted(k for k in expected if k.startswith("model_"))
        assert len(checkpoints) == 1 and len([k for k in files if k.startswith("model_")]) == 2
    root, child = (after[r] for r in trained_recipe.ids)
    assert root.root_id == root.id and root.parent_id is None
    assert child.parent_id == root.id and child.root_id == root.id
    lineage = target.lineage(child.id)
    assert [s["stage"] for s in lineage["stages"]] == ["explore", "polish"] and lineage["parent_id"] == root.id
    folder = Path(root.run_dir).parent
    assert Path(child.run_dir).parent == folder and folder.name == trained_recipe.folder.name
    recipe = json.loads((folder / "recipe.json").read_text())
    assert recipe == {"db": target.url, "runs": [root.id, child.id],
                      "dirs": {str(root.id): root.run_dir, str(child.id): child.run_dir}}


def test_importing_twice_changes_nothing(archive, trained_recipe, tmp_path):
    target = RunStore(f"sqlite:///{tmp_path / 'laptop.db'}")
    first = import_runs(target, archive, workspace=tmp_path / "ws")
    rows, tree = target.list(limit=100), _tree(tmp_path / "ws")
    again = import_runs(target, archive, workspace=tmp_path / "ws")
    assert not again.imported and again.skipped == first.imported
    assert target.list(limit=100) == rows and _tree(tmp_path / "ws") == tree
    assert [p.name for p in (tmp_path / "ws").iterdir()] == [trained_recipe.folder.name]  # no staging left


def test_a_store_with_clashing_ids_gives_new_ids_and_new_folders(archive, trained_recipe, tmp_path):
    target = RunStore(f"sqlite:///{tmp_path / 'busy.db'}")
    existing = [target.create_run(name=f"mine-{k}", config={}, seed=k) for k in range(3)]
    workspace = tmp_path / "ws"
    (workspace / trained_recipe.folder.name).mkdir(parents=True)  # a folder of that name is taken
    (workspace / trained_recipe.folder.name / "keep.txt").write_text("mine")
    done = import_runs(target, archive, workspace=workspace)
    new = [done.imported[r] for r in trained_recipe.ids]
    assert set(new).isdisjoint(r.id for r in existing) and new == [4, 5]
    root, child = (target.get(i) for i in new)
    assert child.parent_id == root.id == child.root_id == root.root_id
    assert [target.get(r.id) for r in existing] == existing  # untouched
    assert (workspace / trained_recipe.folder.name / "keep.txt").read_text() == "mine"
    assert Path(root.run_dir).parent.name.startswith(trained_recipe.folder.name + "-")


def test_the_cli_round_trip_and_checkpoint_options(trained_recipe, tmp_path, monkeypatch):
    names = {}
    for option in ("none", "all"):
        out = tmp_path / f"{option}.tar.gz"
        result = cli("runs", "export", str(trained_recipe.ids[-1]), "--to", str(out), "--db", trained_recipe.db,
                     "--checkpoints", option)
        assert result.exit_code == 0, result.output
        with tarfile.open(out) as tar:
            names[option] = sorted(n.rsplit("/", 1)[-1] for n in tar.getnames() if "/model_" in n)
        assert len(read_manifest(out)["runs"]) == 2  # a stage brings its whole recipe
    assert names == {"none": [], "all": ["model_0.pt", "model_2.pt", "model_2.pt", "model_4.pt"]}
    alone = tmp_path / "alone.tar"
    assert cli("runs", "export", str(trained_recipe.ids[-1]), "--no-with-lineage", "--to", str(alone),
               "--db", trained_recipe.db).exit_code == 0
    assert [r["id"] for r in read_manifest(alone)["runs"]] == [trained_recipe.ids[-1]]
    monkeypatch.setenv("RACELAB_WORKSPACE", str(tmp_path / "laptop"))
    db = f"sqlite:///{tmp_path / 'laptop' / 'racelab.db'}"
    result = cli("runs", "import", str(alone), "--db", db)  # the last stage alone: no parent to point at
    assert result.exit_code == 0 and "imported 1 run(s), skipped 0" in result.output, result.output
    assert RunStore(db).get(1).parent_id is None
    assert (tmp_path / "laptop" / trained_recipe.folder.name / "2-polish" / "policy.pt").is_file()
    result = cli("runs", "import", str(tmp_path / "none.tar.gz"), "--db", db)
    assert result.exit_code == 0, result.output
    assert "imported 1 run(s), skipped 1" in result.output  # the stage is there; its parent comes now
    store = RunStore(db)
    assert store.get(2).stage_name == "explore" and store.get(1).parent_id == 2 == store.get(1).root_id
    assert sorted(s["id"] for s in store.lineage(1)["stages"]) == [1, 2]


def test_a_run_without_uid_gets_one_that_the_next_export_repeats(tmp_path):
    store = RunStore(f"sqlite:///{tmp_path / 'old.db'}")
    run = store.create_run(name="old", config={"x": 1}, seed=1)
    with store.session() as s:
        s.execute(update(RunRow).where(RunRow.id == run.id).values(uid=None))
    export_runs(store, tmp_path / "a.tar", [run.id])
    uid = store.get(run.id).uid
    export_runs(store, tmp_path / "b.tar", [run.id])
    assert uid and [r["uid"] for r in read_manifest(tmp_path / "a.tar")["runs"]] == [uid]
    assert [r["uid"] for r in read_manifest(tmp_path / "b.tar")["runs"]] == [uid]
    target = RunStore(f"sqlite:///{tmp_path / 'new.db'}")
    done = import_runs(target, tmp_path / "b.tar", workspace=tmp_path / "ws")
    imported = target.get(done.imported[run.id])
    assert imported.run_dir == "" and imported.config == {"x": 1} and imported.status == "queued"


def _tar_with(tmp_path: Path, name: str, member: tarfile.TarInfo, data: bytes = b"") -> Path:
    manifest = {"format": 1, "kind": "racelab-runs", "checkpoints": "last",
                "runs": [{"id": 1, "uid": "u1", "name": "x", "config": {}, "seed": 0, "files": "runs/u1"}]}
    path = tmp_path / name
    with tarfile.open(path, "w") as tar:
        raw = json.dumps(manifest).encode()
        info = tarfile.TarInfo(MANIFEST)
        info.size = len(raw)
        tar.addfile(info, io.BytesIO(raw))
        member.size = len(data) if member.isfile() else 0
        tar.addfile(member, io.BytesIO(data) if member.isfile() else None)
    return path


@pytest.mark.parametrize("kind", ["dotdot", "absolute", "symlink", "hardlink"])
def test_unsafe_members_refuse_the_archive(tmp_path, kind):
    member = tarfile.TarInfo({"dotdot": "runs/u1/../../evil.txt", "absolute": "/tmp/racelab-evil.txt",
                              "symlink": "runs/u1/link", "hardlink": "runs/u1/hard"}[kind])
    if kind == "symlink":
        member.type, member.linkname = tarfile.SYMTYPE, "/etc/passwd"
    elif kind == "hardlink":
        member.type, member.linkname = tarfile.LNKTYPE, "manifest.json"
    archive = _tar_with(tmp_path, f"{kind}.tar", member, b"evil")
    target = RunStore(f"sqlite:///{tmp_path / 't.db'}")
    with pytest.raises(UnsafeArchive):
        import_runs(target, archive, workspace=tmp_path / "ws")
    with target.session() as s:
        assert s.scalars(select(RunRow)).all() == []
    assert not (tmp_path / "ws").exists() and not (tmp_path / "evil.txt").exists()


def test_a_workers_run_directory_is_named_by_its_new_id(tmp_path):
    source = RunStore(f"sqlite:///{tmp_path / 'gpu.db'}")
    run = source.create_run(name="racing", config={}, seed=0)
    run_dir = tmp_path / "gpu-runs" / f"{run.id:06d}-racing"  # as racelab.runs.executor.run_directory names it
    run_dir.mkdir(parents=True)
    (run_dir / "metrics.csv").write_text("iteration\n0\n")
    (run_dir / ".lock").write_text("")
    source.set_run_dir(run.id, str(run_dir))
    export_runs(source, tmp_path / "gpu.tar", [run.id])
    target = RunStore(f"sqlite:///{tmp_path / 'laptop.db'}")
    for k in range(6):
        target.create_run(name=f"mine-{k}", config={}, seed=k)
    done = import_runs(target, tmp_path / "gpu.tar", workspace=tmp_path / "ws")
    imported = target.get(done.imported[run.id])
    assert imported.id == 7 and Path(imported.run_dir) == tmp_path / "ws" / "000007-racing"
    assert sorted(p.name for p in Path(imported.run_dir).iterdir()) == ["metrics.csv"]  # no lock file


def test_selection_by_study_all_and_lineage(tmp_path):
    from racelab.runs.transfer import select_runs

    store = RunStore(f"sqlite:///{tmp_path / 's.db'}")
    a = store.create_run(name="a", config={}, seed=0, study="weights", trial=0)
    store.create_run(name="b", config={}, seed=0)
    recipe = store.create_recipe(name="r", seed=0, stages=[{"name": n, "config": {}, "stage": {"name": n}}
                                                         for n in ("explore", "settle", "polish")])
    assert select_runs(store, study="weights") == [a.id]
    assert select_runs(store, all_runs=True) == list(range(1, 6))
    assert select_runs(store, [recipe[1].id]) == [r.id for r in recipe]  # a stage brings its whole recipe
    assert select_runs(store, [recipe[1].id], with_lineage=False) == [recipe[1].id]
    assert select_runs(store, [a.id], study="weights") == [a.id]
    with pytest.raises(ValueError, match="no run 99"):
        select_runs(store, [99])
    with pytest.raises(ValueError, match="nothing selected"):
        select_runs(store)
