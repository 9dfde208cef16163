"""The API's reconciler against a trial that is being queued: Optuna has it running, its runs do not exist yet."""

from __future__ import annotations

import datetime as dt

import optuna

from racelab.runs import RunStore
from racelab.search.runner import NO_RUNS_GRACE_S, make_study, reconcile
from racelab.search.study import load_study


def test_a_trial_without_runs_fails_only_after_the_grace_period(tmp_path):
    store = RunStore(f"sqlite:///{tmp_path / 'db.sqlite'}")
    spec, _ = load_study("reward_weights")
    study = make_study(spec, store.url)
    trial = study.ask()  # what queue_trial does before it creates the runs
    started = study.trials[trial.number].datetime_start

    reconcile(store, spec, now=started + dt.timedelta(seconds=1))
    assert make_study(spec, store.url).trials[trial.number].state == optuna.trial.TrialState.RUNNING

    reconcile(store, spec, now=started + dt.timedelta(seconds=NO_RUNS_GRACE_S + 1))
    assert make_study(spec, store.url).trials[trial.number].state == optuna.trial.TrialState.FAIL
