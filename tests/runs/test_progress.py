"""Live progress of running runs (iteration, gates per episode, ETA) and the ablation report's "run k of n";
an interrupted ablation report cancels its runs and the next one goes on with them.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import types

import pytest

from racelab.runs import RunStore
from racelab.runs.progress import RunProgress, batch_eta_s, format_duration, progress_cells, run_eta_s
from racelab.runs.store import INTERRUPTED, Run

NOW = dt.datetime(2026, 1, 1, tzinfo=dt.timezone.utc)


def run(id_: int, status: str, progress: dict | None = None, took_s: float | None = None, iterations: int = 100) -> Run:
    started = NOW if status in ("running", "succeeded") else None
    finished = NOW + dt.timedelta(seconds=took_s) if took_s is not None else None
    return Run(id=id_, name=f"r{id_}", experiment="", study=None, trial=None,
               config={"train": {"iterations": iterations}}, evaluation=None, seed=0, status=status,
               created_at=NOW, started_at=started, finished_at=finished,
               heartbeat_at=started, worker=None, device="cpu", git_commit="", host="", run_dir="", error=None,
               attempts=0, cancel_requested=False, three_lap_time_s=None, success_rate=None, gates_passed=None,
               results=None, progress=progress, origin=None)


def test_a_running_runs_cells_and_eta():
    r = run(1, "running", {"iteration": 24, "wall_s": 50.0, "Episode/gates_passed": 3.456})
    assert progress_cells(r) == ("25/100", "3.46", "2m30s")  # 2 s per iteration, 75 to go
    assert run_eta_s(r) == pytest.approx(150.0)
    assert progress_cells(run(2, "queued")) == ("—", "—", "—")
    assert format_duration(3725) == "1h02m" and format_duration(42) == "42s" and format_duration(None) == "—"


def test_a_batch_eta_counts_the_running_and_the_runs_not_started():
    done = run(1, "succeeded", took_s=100.0)
    going = run(2, "running", {"iteration": 49, "wall_s": 50.0})  # 50 s to go
    waiting = run(3, "queued")
    assert batch_eta_s([done, going, waiting]) == pytest.approx(150.0)
    assert batch_eta_s([done, going, waiting], slots=2) == pytest.approx(75.0)
    assert batch_eta_s([going, waiting]) == pytest.approx(150.0)  # nothing finished: the running one's length
    assert batch_eta_s([waiting]) is None


def test_plain_progress_lines_are_throttled(capsys):
    r = run(7, "running", {"iteration": 9, "wall_s": 10.0, "Episode/gates_passed": 1.0})
    p = RunProgress("study s", interval_s=3600, live=False)
    with p:
        p.update([r], {7: "trial 0"}, header="run 1 of 3")
        p.update([dataclasses.replace(r, progress={"iteration": 10, "wall_s": 11.0})], {7: "trial 0"})
    lines = capsys.readouterr().out.splitlines()
    assert lines == ["trial 0: run 7 iteration 10/100, gates/episode 1.00, ETA 1m30s (run 1 of 3)"]
    # No episode ended in the last iteration (no gates in its row): the last value seen is shown.
    p = RunProgress("study s", interval_s=0, live=False)
    p.update([r], {7: "trial 0"})
    p.update([dataclasses.replace(r, progress={"iteration": 10, "wall_s": 11.0})], {7: "trial 0"})
    assert capsys.readouterr().out.splitlines()[-1] == "trial 0: run 7 iteration 11/100, gates/episode 1.00, ETA 1m29s"


def test_the_live_table_shows_each_running_run():
    from rich.console import Console

    p = RunProgress("study s", live=False)
    table = p._table([run(7, "running", {"iteration": 9, "wall_s": 10.0, "Episode/gates_passed": 1.0})],
                     {7: "trial 0"}, "0 of 2 trials finished")
    console = Console(record=True, width=100)
    console.print(table)
    text = console.export_text()
    assert "trial 0" in text and "10/100" in text and "1.00" in text and "1m30s" in text
    assert "0 of 2 trials finished" in text


def test_the_ablation_header_says_run_k_of_n():
    from racelab.search.ablations import ablation_header

    runs = [run(1, "succeeded", took_s=60.0), run(2, "running", {"iteration": 49, "wall_s": 30.0}), run(3, "queued")]
    assert ablation_header(runs) == "run 2 of 3, ETA 1m30s"


@pytest.mark.slow
def test_an_interrupted_ablation_report_cancels_its_runs_and_goes_on_with_them(tmp_path, monkeypatch, capsys,
                                                                             sleeping_children):
    from racelab.search import ablations, driver

    store = RunStore(f"sqlite:///{tmp_path / 'db.sqlite'}")
    other = store.create_run(name="someone-elses", config={}, seed=0, owner="study:x", git_commit="x")

    def sleep(_s):
        raise KeyboardInterrupt

    monkeypatch.setattr(driver, "time", types.SimpleNamespace(sleep=sleep))  # the run-driving loop's sleep
    tiny = {"env.num_envs": 4, "ppo.num_steps_per_env": 4, "ppo.num_mini_batches": 1, "train.iterations": 2}
    with pytest.raises(KeyboardInterrupt):
        ablations.ablation_runs(store, preset="quick", seeds=1, workspace=tmp_path / "ws", overrides=tiny)
    mine, total = store.list(owner=ablations.OWNER)
    assert total == len(ablations.ablation_variants()) and len(sleeping_children) == 1
    assert all(r.status == "cancelled" and r.error.startswith(INTERRUPTED) for r in mine)
    assert store.get(other.id).status == "queued"
    assert f"cancelled {total} ablation run(s)" in capsys.readouterr().err
    with pytest.raises(KeyboardInterrupt):  # the same command again: the same runs, queued again
        ablations.ablation_runs(store, preset="quick", seeds=1, workspace=tmp_path / "ws", overrides=tiny)
    assert store.list(owner=ablations.OWNER)[1] == total
