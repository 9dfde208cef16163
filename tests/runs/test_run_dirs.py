"""Two databases sharing one workspace never share a run directory."""

from __future__ import annotations

from racelab.runs import RunStore
from racelab.runs.executor import run_directory


def test_same_run_id_in_two_databases_gets_two_directories(tmp_path):
    ws = tmp_path / "ws"
    stores = [RunStore(f"sqlite:///{tmp_path}/{k}.db") for k in ("a", "b")]
    runs = [s.create_run(name="racing-s0", config={"name": "racing-s0"}, seed=0, experiment="racing") for s in stores]
    assert runs[0].id == runs[1].id == 1
    first_dir = run_directory(ws, runs[0], stores[0].url)
    first_dir.mkdir(parents=True)
    (first_dir / ".owner").write_text(f"{stores[0].url}|1|{runs[0].created_at.isoformat()}")
    (first_dir / "model_99.pt").write_text("another database's checkpoint")
    assert run_directory(ws, runs[0], stores[0].url) == first_dir  # its own folder again (a requeue)
    other = run_directory(ws, runs[1], stores[1].url)
    assert other != first_dir and other.name.startswith("000001-racing-s0-")
