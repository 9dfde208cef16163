"""`platform search --study NAME --population K` at K = 3 on a tiny budget (CPU): Optuna's trials train as one
population of the store, pruned by successive halving on the intermediate value, told their results."""

from __future__ import annotations

import json
from pathlib import Path

import optuna
import pytest

from racelab.runs.store import RunStore
from racelab.search.population_search import run_population_search
from racelab.search.study import load_study

RACING = Path(__file__).resolve().parents[3] / "experiments" / "racing.yaml"
# 0.2 s episodes from gate starts and take-offs in the searched share p0: every iteration ends episodes,
# and the trials' gates per episode (the intermediate value) differ from the first rung on.
BASE = f"""base: {RACING}
env:
  num_envs: 64
  termination: {{episode_length_s: 0.2}}
  curriculum:
    stages: [{{until: 1.0, unlocked: 7, p0: 0.5}}]
    midloop: {{enabled: false}}
ppo: {{num_steps_per_env: 8, num_mini_batches: 2}}
train: {{iterations: 4, save_interval: 2}}
"""
STUDY = """name: tiny_population
base: {base}
space:
  env.reward.scales.gate: {{low: 10.0, high: 60.0}}
  env.curriculum.stages.0.p0: {{low: 0.0, high: 1.0}}
sampler: random
pruner: median
pruner_warmup: 0.25
trials: 3
evaluation: {{protocol: flying, num_envs: 1}}
"""


def test_a_population_search_asks_trains_prunes_and_tells_three_trials_at_once(tmp_path, one_thread, capsys):
    (tmp_path / "base.yaml").write_text(BASE)
    path = tmp_path / "tiny_population.yaml"
    path.write_text(STUDY.format(base=tmp_path / "base.yaml"))
    spec, _ = load_study(str(path))
    store = RunStore(f"sqlite:///{tmp_path / 'runs.db'}")
    best = run_population_search(spec, store=store, population=3, workspace=tmp_path / "ws",
                                 output=tmp_path / "best.yaml")
    study = optuna.load_study(study_name="tiny_population", storage=store.url)
    states = [t.state for t in study.trials]
    assert len(states) == 3 and set(states) <= {optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED}
    assert optuna.trial.TrialState.COMPLETE in states  # successive halving always lets the best go on
    assert optuna.trial.TrialState.PRUNED in states  # and stops the worse half at a rung
    assert all(t.intermediate_values for t in study.trials)  # reported every iteration with ended episodes
    runs, total = store.list(study="tiny_population")
    assert total == 3 and {r.group_id for r in runs} == {min(r.id for r in runs)}
    assert sorted(r.trial for r in runs) == [0, 1, 2]
    for t in study.trials:
        run = next(r for r in runs if r.trial == t.number)
        if t.state == optuna.trial.TrialState.PRUNED:
            assert run.status == "cancelled" and run.error.startswith("cancelled: its trial was pruned")
            pruned_at = max(t.intermediate_values)  # it stopped learning there: no later checkpoint
            assert (Path(run.run_dir) / "pruned.json").is_file() and not (Path(run.run_dir) / "model_3.pt").exists()
            assert pruned_at < 3
        else:
            assert run.status == "succeeded" and t.value is not None and "three_lap_time_s" in run.results
            assert run.config["env"]["reward"]["scales"]["gate"] == t.params["env.reward.scales.gate"]
    assert best["best"]["trial"] in [t.number for t in study.trials] and (tmp_path / "best.yaml").is_file()
    assert "population tiny_population-" in capsys.readouterr().out


def test_an_interrupted_round_goes_on_from_its_checkpoints(tmp_path, one_thread, monkeypatch, capsys):
    """Ctrl-C in the middle of a round: the trials stay RUNNING; the same search run again trains that
    population on from its members' checkpoints and tells its trials, asking no new ones."""
    import racelab.search.population_search as population_search

    (tmp_path / "base.yaml").write_text(BASE)
    path = tmp_path / "tiny_population.yaml"
    path.write_text(STUDY.format(base=tmp_path / "base.yaml").replace("pruner: median", "pruner: none"))
    spec, _ = load_study(str(path))
    store = RunStore(f"sqlite:///{tmp_path / 'runs.db'}")
    perform = population_search.perform_population_here

    def stopped_after_two_iterations(store_, folder, *, log, on_iteration):
        def hook(it, rows):
            if it == 1:
                raise KeyboardInterrupt
            return on_iteration(it, rows)
        return perform(store_, folder, log=log, on_iteration=hook)

    monkeypatch.setattr(population_search, "perform_population_here", stopped_after_two_iterations)
    with pytest.raises(KeyboardInterrupt):
        run_population_search(spec, store=store, population=3, workspace=tmp_path / "ws", output=tmp_path / "b.yaml")
    study = optuna.load_study(study_name="tiny_population", storage=store.url)
    assert [t.state for t in study.trials] == [optuna.trial.TrialState.RUNNING] * 3
    runs, _ = store.list(study="tiny_population")
    assert {r.status for r in runs} == {"queued"}  # handed back
    monkeypatch.setattr(population_search, "perform_population_here", perform)
    capsys.readouterr()
    run_population_search(spec, store=store, population=3, workspace=tmp_path / "ws", output=tmp_path / "b.yaml")
    assert "going on with trials 0, 1, 2" in capsys.readouterr().out
    study = optuna.load_study(study_name="tiny_population", storage=store.url)
    assert [t.state for t in study.trials] == [optuna.trial.TrialState.COMPLETE] * 3  # no new trial asked
    after, total = store.list(study="tiny_population")
    assert total == 3 and {r.id for r in after} == {r.id for r in runs}
    for run in after:
        assert run.status == "succeeded", run.error
        rows = (Path(run.run_dir) / "metrics.csv").read_text().splitlines()[1:]
        assert [row.split(",")[0] for row in rows] == ["0", "1", "2", "3"]
        # trained on from the checkpoint of iteration 0 (save_interval 2), not from the start
        assert json.loads((Path(run.run_dir) / "train.json").read_text())["start_iteration"] == 1


def test_a_search_goes_on_only_in_the_mode_its_open_trials_were_queued_in(tmp_path):
    """Trials left RUNNING as lone runs are not picked up by a population search, nor a population's trials by
    a search one run at a time: each says which command goes on with them (nothing hangs or is lost)."""
    from racelab.config import ConfigError
    from racelab.search.population_search import make_population_study
    from racelab.search.runner import run_search

    (tmp_path / "base.yaml").write_text(BASE)
    path = tmp_path / "tiny_population.yaml"
    path.write_text(STUDY.format(base=tmp_path / "base.yaml"))
    spec, _ = load_study(str(path))
    store = RunStore(f"sqlite:///{tmp_path / 'runs.db'}")
    study = make_population_study(spec, store.url, 4)
    lone = study.ask()
    store.create_run(name="lone", config={}, seed=0, study=spec.name, trial=lone.number, git_commit="t")
    with pytest.raises(ConfigError, match=r"trial\(s\) 0 were queued one run at a time; go on with `platform search` "
                                          "without --population"):
        run_population_search(spec, store=store, population=2, workspace=tmp_path / "ws")
    study.tell(lone, state=optuna.trial.TrialState.FAIL)
    together = study.ask()
    store.create_population(members=[{"name": "m", "config": {}, "seed": 0, "trial": together.number}],
                            study=spec.name, git_commit="t")
    with pytest.raises(ConfigError, match=r"trial\(s\) 1 train as a population; go on with `platform search "
                                          "--population K`"):
        run_search(spec, store=store, workspace=tmp_path / "ws", embedded_worker=False)
