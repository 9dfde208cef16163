"""`platform report ablations` as one population (tiny budget, CPU): one group of the store with the runs the
one-by-one path makes, reused by the next report, and an interrupted population goes on from its members'
checkpoints instead of queueing new runs."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from racelab.cli import app
from racelab.config import load_config, resolve
from racelab.report import tables
from racelab.report.build import build_ablation_report
from racelab.runs import RunStore
from racelab.runs.population import FOLDER_KEY, POPULATION_RECORD
from racelab.runs.store import INTERRUPTED
from racelab.search.ablation_study import ablation_variants
from racelab.search.ablations import OWNER, ablation_runs
from racelab.search.study import populations_by_default as population_default


def _on(device):
    return resolve({"train.device": device})

# 8 envs, 8-step rollouts, a checkpoint every iteration; deaths from 0.1 s on end episodes within the
# first rollouts.
TINY = {"env.num_envs": 8, "ppo.num_steps_per_env": 8, "ppo.num_mini_batches": 1, "train.iterations": 3,
        "train.save_interval": 1, "env.termination.z_min_after_s": 0.1}
VARIANTS = [a.name for a in ablation_variants()]


def run_ids(runs: dict) -> dict[str, list[int]]:
    return {k: [r.id for r in v] for k, v in runs.items()}


def iterations(run) -> list[int]:
    return [int(row["iteration"]) for row in csv.DictReader((Path(run.run_dir) / "metrics.csv").open())]


def test_population_is_the_default_on_cuda_with_the_full_preset_only():
    assert population_default("full", _on("cuda")) and population_default("full", _on("cuda:1"))
    assert not population_default("full", _on("cpu")) and not population_default("quick", _on("cuda"))
    assert not population_default(None, _on("cuda"))
    recipe = resolve({"train.device": "cuda"}, load_config(Path(__file__).parents[2] / "experiments" / "recipes"
                                                          / "powerloop-short.yaml"))
    assert not population_default("full", recipe)  # a population trains one stage


def test_a_population_trains_in_one_process_so_slots_are_refused(tmp_path):
    out = CliRunner().invoke(app, ["report", "ablations", "--population", "--slots", "2",
                                   "--db", f"sqlite:///{tmp_path / 'db.sqlite'}"])
    assert out.exit_code == 2 and "--no-population" in out.output and "Traceback" not in out.output


def test_the_runs_train_as_one_population_and_the_next_report_reuses_them(tmp_path, one_thread):
    store = RunStore(f"sqlite:///{tmp_path / 'db.sqlite'}")
    lines: list[str] = []
    runs, evaluation = ablation_runs(store, preset="quick", seeds=2, workspace=tmp_path / "ws", overrides=TINY,
                                     population=True, log=lines.append)
    assert list(runs) == VARIANTS and all(len(v) == 2 for v in runs.values())
    every = [r for v in runs.values() for r in v]
    group = min(r.id for r in every)
    folder = Path(every[0].origin[FOLDER_KEY])
    assert folder.parent == (tmp_path / "ws" / "populations").resolve() and folder.name.startswith("ablations-")
    assert {r.group_id for r in every} == {group} and store.list(study="ablations")[1] == len(every)
    for variant, (s0, s1) in runs.items():
        for seed, run in enumerate((s0, s1)):
            assert run.status == "succeeded" and run.owner == OWNER and run.study == "ablations"
            assert run.name == f"ablation-{variant.replace(' ', '_')}-quick-s{seed}" and run.seed == seed
            assert run.config["train"]["seed"] == seed and run.config["name"] == run.name
            assert run.evaluation == evaluation and run.three_lap_time_s == run.results.get("three_lap_time_s")
            assert run.results["train"]["population"]["members"] == len(every)
            assert run.origin == {FOLDER_KEY: str(folder)}
            assert Path(run.run_dir).parent == folder and (Path(run.run_dir) / "eval.npz").is_file()
            assert iterations(run) == [0, 1, 2]
    assert runs["speed bonus"][0].config["env"]["reward"]["scales"]["speed"] == 1.0
    assert runs["projection progress"][1].config["env"]["reward"]["progress"] == "projection"
    assert any(line.startswith("it ") for line in lines)

    again, _ = ablation_runs(store, preset="quick", seeds=2, workspace=tmp_path / "ws", overrides=TINY,
                             population=True)
    assert run_ids(again) == run_ids(runs) and store.list(study="ablations")[1] == len(every)
    html = build_ablation_report(store, again, budget="tiny", out=tmp_path / "a.html",
                                 evaluation=evaluation).read_text()
    assert f"12 run(s) trained as one population (group {group}: 12 member(s) in one process) on cpu" in html
    assert "Each variant against the baseline" in html and "speed bonus − baseline" in html


def test_an_interrupted_population_goes_on_from_its_members_checkpoints(tmp_path, one_thread, capsys):
    store = RunStore(f"sqlite:///{tmp_path / 'db.sqlite'}")
    budget = {**TINY, "train.iterations": 4}

    def stop_after_the_second_iteration(line: str) -> None:
        if line.startswith("it     2/4"):
            raise KeyboardInterrupt  # as Ctrl-C would, in the training loop

    with pytest.raises(KeyboardInterrupt):
        ablation_runs(store, preset="quick", seeds=1, workspace=tmp_path / "ws", overrides=budget, population=True,
                      log=stop_after_the_second_iteration)
    first, total = store.list(study="ablations")
    assert total == len(VARIANTS)
    assert all(r.status == "cancelled" and r.error.startswith(INTERRUPTED) for r in first)
    assert "run the same command again to go on from the members' last checkpoints" in capsys.readouterr().err

    runs, _ = ablation_runs(store, preset="quick", seeds=1, workspace=tmp_path / "ws", overrides=budget,
                            population=True)
    every = [r for v in runs.values() for r in v]
    assert sorted(r.id for r in every) == sorted(r.id for r in first)  # the same runs, no new ones
    assert store.list(study="ablations")[1] == total
    for run in every:
        assert run.status == "succeeded" and run.results["train"]["start_iteration"] == 2
        assert iterations(run) == [0, 1, 2, 3]  # no iteration twice, none lost
    assert "going on with 6 of 6 runs" in capsys.readouterr().out
    metrics = tables.run_metrics(every)
    wall, before = tables.wall_time_s(every, metrics)
    trained_before = max(float(metrics[r.id].loc[metrics[r.id]["iteration"] == 1, "wall_s"].iloc[0]) for r in every)
    assert before == pytest.approx(trained_before) and before > 0.0
    resumed = (max(r.finished_at for r in every) - min(r.started_at for r in every)).total_seconds()
    assert wall == pytest.approx(resumed + before)


def test_a_report_stopped_before_writing_its_population_goes_on_with_the_same_runs(tmp_path, one_thread,
                                                                                   monkeypatch):
    import racelab.runs.population as population

    store = RunStore(f"sqlite:///{tmp_path / 'db.sqlite'}")
    write = population.write_population_file

    def stopped(*args, **kwargs):
        raise KeyboardInterrupt  # as a kill right after the runs were queued would leave them

    monkeypatch.setattr(population, "write_population_file", stopped)
    with pytest.raises(KeyboardInterrupt):
        ablation_runs(store, preset="quick", seeds=1, workspace=tmp_path / "ws", overrides=TINY, population=True)
    queued, total = store.list(study="ablations")
    folder = Path(queued[0].origin[FOLDER_KEY])
    assert {r.status for r in queued} == {"queued"} and not (folder / POPULATION_RECORD).exists()

    monkeypatch.setattr(population, "write_population_file", write)
    runs, _ = ablation_runs(store, preset="quick", seeds=1, workspace=tmp_path / "ws", overrides=TINY,
                            population=True)
    every = [r for v in runs.values() for r in v]
    assert sorted(r.id for r in every) == sorted(r.id for r in queued) and store.list(study="ablations")[1] == total
    assert all(r.status == "succeeded" and Path(r.run_dir).parent == folder for r in every)


@pytest.mark.slow
def test_a_population_killed_with_sigkill_is_picked_up_by_the_next_report(tmp_path, one_thread):
    db, ws = f"sqlite:///{tmp_path / 'db.sqlite'}", tmp_path / "ws"
    budget = {**TINY, "train.iterations": 6}
    script = ("from pathlib import Path; from racelab.runs import RunStore; "
              "from racelab.search.ablations import ablation_runs; "
              f"ablation_runs(RunStore({db!r}), preset='quick', seeds=1, workspace=Path({str(ws)!r}), "
              f"overrides={budget!r}, population=True)")
    log = (tmp_path / "first.log").open("w")
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=log, stderr=subprocess.STDOUT,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    store = RunStore(db)
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        dirs = [d for d in (ws / "populations").glob("ablations-*/*-ablation-*") if d.is_dir()]
        if len(dirs) == len(VARIANTS) and all((d / "model_2.pt").is_file() for d in dirs):
            break
        time.sleep(0.05)
    assert proc.poll() is None, (tmp_path / "first.log").read_text()  # killed mid-training, not after it
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    killed, total = store.list(study="ablations")
    assert total == len(VARIANTS) and {r.status for r in killed} == {"running"}

    runs, _ = ablation_runs(store, preset="quick", seeds=1, workspace=ws, overrides=budget, population=True)
    every = [r for v in runs.values() for r in v]
    assert sorted(r.id for r in every) == sorted(r.id for r in killed) and store.list(study="ablations")[1] == total
    starts = {run.results["train"]["start_iteration"] for run in every}
    # From the newest checkpoint every member has whole (the kill may have cut one being written).
    assert len(starts) == 1 and 1 <= starts.pop() <= 3
    for run in every:
        assert run.status == "succeeded" and iterations(run) == list(range(6))


@pytest.mark.slow
def test_the_population_gives_the_runs_the_one_by_one_path_gives(tmp_path, one_thread):
    results = {}
    for population in (False, True):
        store = RunStore(f"sqlite:///{tmp_path / f'{population}.sqlite'}")
        runs, evaluation = ablation_runs(store, preset="quick", seeds=1, workspace=tmp_path / f"ws-{population}",
                                         overrides=TINY, population=population, poll_s=0.2)
        html = build_ablation_report(store, runs, budget="tiny", out=tmp_path / f"{population}.html",
                                     evaluation=evaluation).read_text()
        assert ("as one population" in html) is population and ("one by one" in html) is not population
        results[population] = runs
    alone, together = results[False], results[True]
    assert list(alone) == list(together) == VARIANTS
    fields = ("name", "config", "seed", "study", "experiment", "owner", "evaluation", "device", "status", "git_commit")
    for variant in VARIANTS:
        (a,), (b,) = alone[variant], together[variant]
        assert {f: getattr(a, f) for f in fields} == {f: getattr(b, f) for f in fields}
        assert a.group_id is None and b.group_id is not None
        assert set(a.results) == set(b.results)
        assert set(a.results["train"]) | {"population"} == set(b.results["train"])
        # What the report and `platform export` read of a run directory; the worker adds its own files
        # (its log, locks, TensorBoard events).
        needed = {"run.json", "result.json", "train.json", "config.yaml", "metrics.csv", "policy.pt", "eval.npz",
                  "model_0.pt", "model_1.pt", "model_2.pt"}
        assert needed <= {p.name for p in Path(a.run_dir).iterdir()}
        assert needed <= {p.name for p in Path(b.run_dir).iterdir()}
        header = [(Path(r.run_dir) / "metrics.csv").open().readline().strip().split(",") for r in (a, b)]
        assert sorted(header[0]) == sorted(header[1])
