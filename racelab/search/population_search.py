"""`platform search --study NAME --population K`: an Optuna study whose trials train K at a time as one
population (`racelab.train.population`) in this process.

Each round asks Optuna for up to K trials (ask/tell), queues their runs (one per seed of a trial) as one
population of the run store (one group, the study's name and the trial number on every run), trains them
together, evaluates each run by the study's protocol and tells Optuna each trial's objective from its
runs' results, as `platform search` does for runs trained one by one.

Pruning is successive halving on the study's intermediate value (`intermediate_value` of the gates per
episode, reported every iteration): Optuna's `SuccessiveHalvingPruner` (asynchronous successive halving,
rungs at r·2^k iterations from r = `pruner_warmup` · train.iterations, the better half of the values seen
at a rung going on), over every trial of the study, this round's and the earlier ones. A pruned trial's
members stop learning at once, their runs end cancelled ("pruned") and the trial is told PRUNED. Its slot
is left idle until the round ends rather than refilled with a new trial: the members share one iteration
counter (the curriculum's ρ), so a trial started mid-round would train fewer iterations from a later
curriculum stage; a new round starts every trial from iteration 0 instead. A study with `pruner: none`
prunes nothing.

Resumable: a round stopped by Ctrl-C or `kill -9` leaves its trials RUNNING in Optuna and its runs in the
store; the same command run again trains that population on from every member's last checkpoint, tells
its trials, and then asks new ones.
"""

from __future__ import annotations

import datetime as dt
import statistics
from pathlib import Path
from typing import Any

import optuna

from racelab.config import ConfigError, resolve
from racelab.runs import RunStore
from racelab.runs.population import (
    PRUNED,
    perform_population_here,
    population_folder,
    queue_population,
    read_population_file,
    resume_population,
)
from racelab.search.runner import (
    NO_RUNS_GRACE_S,
    _format_row,
    _tell,
    make_study,
    study_budget,
    study_owner,
    write_best,
)
from racelab.search.study import (
    StudySpec,
    check_device,
    params_from_optuna,
    suggest,
)
from racelab.train.objective import intermediate_value, objective_value
from racelab.train.population.members import check_members, check_varied_keys

_DONE = (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED, optuna.trial.TrialState.FAIL)


def make_population_study(spec: StudySpec, url: str, iterations: int) -> optuna.Study:
    """The study of `spec` with the successive-halving pruner of a population search (the sampler as
    `platform search` makes it).
    """
    pruner = (optuna.pruners.SuccessiveHalvingPruner(min_resource=max(1, int(spec.pruner_warmup * iterations)),
                                                     reduction_factor=2)
              if spec.pruner != "none" else optuna.pruners.NopPruner())
    return make_study(spec, url, iterations, pruner=pruner)


def run_population_search(spec: StudySpec, *, store: RunStore, population: int, preset: str | None = None,
                          trials: int | None = None, device: str | None = None, workspace: Path | None = None,
                          output: Path | None = None) -> dict[str, Any]:
    """Run the study until it has `trials` finished trials, `population` trials at a time; returns the
    best trial as `racelab.search.runner.run_search` does. Training folders go to `workspace`
    (default runs/populations; a folder per population, `<study>-<8 hex digits>`).
    """
    if population < 1:
        raise ConfigError(f"--population must be at least 1 (got {population})")
    spec, preset_overrides, base, resolved = study_budget(spec, preset, trials, device)
    try:  # before any trial is asked: what could never train as one population
        check_members([resolved])
        check_varied_keys(list(spec.space), "its search space")
    except ConfigError as exc:
        raise ConfigError(f"study {spec.name} cannot train as populations: {exc}") from None
    check_device(resolved.train.device, "train.device")
    iterations = resolved.train.iterations
    study = make_population_study(spec, store.url, iterations)
    owner = study_owner(spec.name)
    workspace = workspace or Path("runs") / "populations"
    print(f"study {spec.name!r}: {spec.trials} trials × {spec.seeds_per_trial} seed(s), {population} trials per "
          f"population, preset {preset or 'none'}, database {store.url}", flush=True)

    def finished() -> int:
        return len(study.get_trials(deepcopy=False, states=_DONE))

    for folder, asked in _interrupted_rounds(study, spec, store, workspace):
        print(f"population {folder.name}: going on with trials {', '.join(str(t.number) for t, _ in asked)}",
              flush=True)
        resume_population(store, folder)
        _train_and_tell(study, store, folder, asked, iterations)

    while finished() < spec.trials:
        asked = []
        for _ in range(min(population, spec.trials - finished())):
            trial = study.ask()
            asked.append((trial, suggest(trial, spec)))
        members, owners = [], []  # owners[j]: the trial of member j
        for trial, params in asked:
            cfg = resolve({**params, **preset_overrides}, base)
            for s in range(spec.seeds_per_trial):
                member = resolve({"name": f"{spec.name}-t{trial.number}-s{s}", "train.seed": s}, cfg)
                members.append(member)
                owners.append(trial)
        try:
            check_members(members)
        except ConfigError as exc:
            for trial, _ in asked:
                study.tell(trial, state=optuna.trial.TrialState.FAIL)
            raise ConfigError(f"study {spec.name}: its trials cannot train as one population: {exc}") from None
        folder, runs = queue_population(
            store, workspace, spec.name,
            [{"name": m.name, "config": m.model_dump(mode="json"), "seed": m.train.seed, "trial": t.number}
             for m, t in zip(members, owners, strict=True)],
            experiment=spec.base, study=spec.name, device=resolved.train.device.split(":")[0],
            evaluation=spec.evaluation.model_dump(), owner=owner)
        print(f"population {folder.name}: trials {', '.join(str(t.number) for t, _ in asked)} "
              f"(runs {runs[0].id}–{runs[-1].id})", flush=True)
        _train_and_tell(study, store, folder, asked, iterations)

    return write_best(study, spec, output)


def _interrupted_rounds(study: optuna.Study, spec: StudySpec, store: RunStore,
                        workspace: Path) -> list[tuple[Path, list[tuple[optuna.trial.Trial, dict[str, Any]]]]]:
    """The populations of this study whose trials are still RUNNING in Optuna (a round stopped by Ctrl-C or a
    kill -9), each with its trials as (trial, params), oldest first.
    """
    running = {t.number: t for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.RUNNING,))}
    if not running:
        return []
    runs, _ = store.list(study=spec.name, limit=1_000_000)
    alone = sorted({r.trial for r in runs if r.trial in running and r.group_id is None})
    if alone:
        raise ConfigError(f"study {spec.name}: trial(s) {', '.join(map(str, alone))} were queued one run at a time; "
                          "go on with `platform search` without --population first")
    now = dt.datetime.now()  # Optuna's datetime_start is local and naive
    for number in sorted(set(running) - {r.trial for r in runs}):  # asked, but stopped before its runs were queued
        started = running[number].datetime_start
        if started is None or (now - started).total_seconds() >= NO_RUNS_GRACE_S:  # else: being queued right now
            _tell(study, number, state=optuna.trial.TrialState.FAIL)
    groups = sorted({r.group_id for r in runs if r.group_id is not None and r.trial in running})
    out = []
    for group in groups:
        members = store.group_of(group)
        folder = population_folder(store, members)
        numbers = sorted({r.trial for r in members if r.trial in running})
        asked = [(optuna.trial.Trial(study, running[n]._trial_id), params_from_optuna(spec, running[n].params))
                 for n in numbers]
        out.append((folder, asked))
    return out


def _train_and_tell(study: optuna.Study, store: RunStore, folder: Path,
                    asked: list[tuple[optuna.trial.Trial, dict[str, Any]]], iterations: int) -> None:
    """Train the population in `folder` (its trials `asked`), pruning by successive halving; tell each trial."""
    pruned: set[int] = set()
    record = read_population_file(folder)
    if record is None:
        numbers = ", ".join(str(t.number) for t, _ in asked)
        raise FileNotFoundError(f"{folder} holds no population (the training folder of trials {numbers})")
    trained = [r for r in (store.get(i) for i in record["runs"]) if r is not None and r.status == "queued"]

    def on_iteration(it: int, rows: list[dict]) -> list[int]:
        """Report each live trial's gates per episode at this iteration; prune by successive halving.
        `rows`: the members trained here (the queued ones), in member order.
        """
        stop = []
        for trial, _ in asked:
            if trial.number in pruned:
                continue
            mine = [j for j, r in enumerate(trained) if r.trial == trial.number]
            gates = [rows[j]["Episode/gates_passed"] for j in mine if rows[j].get("Episode/gates_passed")
                     not in (None, "")]
            if not mine or len(gates) < len(mine):
                continue  # a member without ended episodes this iteration (or failed): nothing to report
            trial.report(intermediate_value(statistics.mean(gates)), it)
            if it + 1 < iterations and trial.should_prune():  # after the last iteration: evaluate instead
                pruned.add(trial.number)
                stop.extend(mine)
        return stop

    done = perform_population_here(store, folder, log=lambda _line: None, on_iteration=on_iteration)
    for trial, params in asked:
        mine = [r for r in done if r.trial == trial.number]
        if trial.number in pruned or any((r.error or "").startswith(PRUNED) for r in mine):
            if _tell(study, trial, state=optuna.trial.TrialState.PRUNED):
                print(_format_row(trial.number, "pruned", None, mine, params), flush=True)
        elif all(r.status == "succeeded" and r.results for r in mine):
            value = objective_value([r.results for r in mine])
            if _tell(study, trial, values=value):
                print(_format_row(trial.number, "complete", value, mine, params), flush=True)
        else:
            errors = [((r.error or "").strip().splitlines() or [""])[-1] for r in mine if r.status != "succeeded"]
            if _tell(study, trial, state=optuna.trial.TrialState.FAIL):
                print(_format_row(trial.number, "failed", None, mine, params) + f" | {errors}", flush=True)
