"""`platform search`: an Optuna study whose trials are runs of the run store.

The Optuna study lives in the same database as the runs (so `optuna-dashboard <db-url>` opens it). Each
trial queues `seeds_per_trial` runs (study name and trial number recorded on them); a worker performs
them (embedded here, or separate `platform worker` processes on the same database). Trials finish when
their runs do; a trial whose training progress falls below the median of earlier trials at the same
iteration is pruned (its runs cancelled). The runs are owned by the study (`owner` "study:NAME"): the
embedded worker performs only them. Interrupted (Ctrl-C), the search cancels its runs that had not finished
(error "interrupted: …"); run again, it resumes: finished trials stay, trials that were in flight get their
interrupted runs queued again (training goes on from their last checkpoints), or are marked failed when
their runs are gone.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import optuna

from racelab.config import ConfigError, RaceConfig, resolve
from racelab.runs import FINAL, RunStore
from racelab.runs.progress import RunProgress, batch_eta_s, format_duration
from racelab.runs.store import INTERRUPTED
from racelab.search.driver import RunDriver
from racelab.search.study import (
    StudySpec,
    apply_preset,
    base_config,
    check_device,
    params_from_optuna,
    suggest,
    write_best_config,
)
from racelab.tasks.tracks import check_track
from racelab.train.objective import intermediate_value, objective_value
from racelab.train.recipe import StagePlan, is_recipe, plan_recipe, store_stages

optuna.logging.set_verbosity(optuna.logging.WARNING)


def optuna_storage(url: str) -> optuna.storages.RDBStorage:
    """Optuna's storage on the run store's database (SQLite waits for locks instead of failing)."""
    kwargs: dict[str, Any] = {}
    if url.startswith("sqlite"):
        kwargs["connect_args"] = {"timeout": 30}
    return optuna.storages.RDBStorage(url, engine_kwargs=kwargs)


def make_study(spec: StudySpec, url: str, iterations: int | None = None,
               pruner: optuna.pruners.BasePruner | None = None) -> optuna.Study:
    """Create or load the Optuna study of `spec` (`iterations`: the runs' training length, for the pruner's
    warm-up; `pruner`: instead of the study's median pruner).
    """
    sampler = (optuna.samplers.TPESampler(seed=spec.sampler_seed, n_startup_trials=max(2, spec.trials // 4))
               if spec.sampler == "tpe" else optuna.samplers.RandomSampler(seed=spec.sampler_seed))
    warmup = int(spec.pruner_warmup * iterations) if iterations else 0
    if pruner is None:
        pruner = (optuna.pruners.MedianPruner(n_startup_trials=spec.pruner_startup_trials, n_warmup_steps=warmup)
                  if spec.pruner == "median" else optuna.pruners.NopPruner())
    return optuna.create_study(study_name=spec.name, storage=optuna_storage(url), direction="minimize",
                               sampler=sampler, pruner=pruner, load_if_exists=True)


def study_budget(spec: StudySpec, preset: str | None, trials: int | None,
                 device: str | None) -> tuple[StudySpec, dict[str, Any], RaceConfig, RaceConfig]:
    """The study with its preset and the command's trials: (study, the runs' config overrides, the base
    experiment, the base with the overrides); the track is checked.
    """
    spec, overrides = apply_preset(spec, preset)
    if trials is not None:
        spec.trials = trials
    if device is not None:
        overrides["train.device"] = device
    base = base_config(spec)
    resolved = resolve(overrides, base)
    check_track(resolved)
    return spec, overrides, base, resolved


@dataclass
class _Pending:
    trial: optuna.trial.Trial
    #: Every run of the trial: one per seed, or each seed's recipe stages.
    run_ids: list[int]
    params: dict[str, Any]
    reported: set[int] = field(default_factory=set)
    #: When Optuna started the trial (UTC-naive, as Optuna stores it); None for a trial asked here.
    started: dt.datetime | None = None


def _num(value: float | None, fmt: str) -> str:
    return "—" if value is None else format(value, fmt)


def short_keys(keys: list[str]) -> dict[str, str]:
    """Each dotted key by its shortest ending that no other key of `keys` shares ("iterations" of one stage,
    "stages.0.iterations" beside another stage's).
    """
    out = {}
    for key in keys:
        parts = key.split(".")
        for n in range(1, len(parts) + 1):
            tail = ".".join(parts[-n:])
            if parts[-n].isdigit() and n < len(parts):
                continue  # a list index names nothing alone: "stages.0.iterations", not "0.iterations"
            if not any(other != key and (other == tail or other.endswith("." + tail)) for other in keys):
                break
        out[key] = tail
    return out


def _format_row(number: int, state: str, value: float | None, runs: list, params: dict[str, Any],
                scored: list | None = None) -> str:
    """One line of a trial: state, objective, gates and three laps of its `scored` runs (default all of `runs`:
    a recipe's last stages score it), its runs and its parameters.
    """
    scored = runs if scored is None else scored
    gates = [r.gates_passed for r in scored if r.gates_passed is not None]
    times = [r.three_lap_time_s for r in scored if r.three_lap_time_s is not None]
    names = short_keys(list(params))
    shown = ", ".join(f"{names[k]}={v:.4g}" if isinstance(v, float) else f"{names[k]}={v}" for k, v in params.items())
    mean_gates = sum(gates) / len(gates) if gates else None
    return (
        f"trial {number:3d} | {state:9s} | objective {_num(value, '.2f'):>8} | gates {_num(mean_gates, '.2f'):>5} | "
        f"3 laps {_num(min(times) if times else None, '.2f'):>6} s | runs {','.join(str(r.id) for r in runs)} | {shown}"
    )


def study_owner(name: str) -> str:
    """The `owner` of a study's runs in the run store."""
    return f"study:{name}"[:200]


def queue_trial(study: optuna.Study, spec: StudySpec, base, overrides: dict[str, Any], store: RunStore,
                owner: str | None = None, check: Callable[[list[StagePlan]], None] | None = None) -> _Pending:
    """Ask Optuna for a trial and queue its runs (one per seed), owned by `owner` (default the study's).
    `check` sees the trial's stages (a plain run: its one stage) before any is queued; a ConfigError it raises
    fails the trial, as one from the configuration does.
    """
    trial = study.ask()
    params = suggest(trial, spec)
    try:
        cfg = resolve({**params, **overrides, "name": f"{spec.name}-t{trial.number}"}, base)
        plans = plan_recipe(cfg, origin=f"study {spec.name}, trial {trial.number}")
        if check is not None:
            check(plans)
        stages = store_stages(plans)
    except ConfigError:
        study.tell(trial, state=optuna.trial.TrialState.FAIL)
        raise
    ids = []
    for k in range(spec.seeds_per_trial):
        common = {"seed": k, "experiment": spec.base, "study": spec.name, "trial": trial.number,
                  "device": cfg.train.device, "evaluation": spec.evaluation.model_dump(),
                  "owner": owner or study_owner(spec.name)}
        if is_recipe(cfg):  # each seed's stages, one run each; the last stage's results are the seed's
            runs = store.create_recipe(name=f"{cfg.name}-s{k}", stages=stages, **common)
        else:
            runs = [store.create_run(name=f"{cfg.name}-s{k}", config=cfg.model_dump(mode="json"), **common)]
        ids.extend(r.id for r in runs)
    return _Pending(trial, ids, params)


def scored_run_ids(runs: list) -> list[int]:
    """The runs whose results are a trial's: each seed's last recipe stage (a plain run is its own)."""
    return [r.id for r in runs if r.stage is None or int(r.stage.get("index", 0)) == int(r.stage.get("count", 1)) - 1]


def open_trials(study: optuna.Study, spec: StudySpec, store: RunStore) -> dict[int, _Pending]:
    """Trials Optuna still has running, attached to their runs (an interrupted search, or the API's)."""
    out = {}
    runs, _ = store.list(study=spec.name, limit=100000)
    for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.RUNNING,)):
        mine = [r for r in runs if r.trial == t.number]
        out[t.number] = _Pending(optuna.trial.Trial(study, t._trial_id), [r.id for r in mine],
                                 params_from_optuna(spec, t.params), started=t.datetime_start)
    return out


def _tell(study: optuna.Study, trial, **kwargs) -> bool:
    try:
        study.tell(trial, **kwargs)
        return True
    except (RuntimeError, ValueError):  # already told by another process (the API's reconciler, a search)
        return False


def _interrupted(run) -> bool:
    return run.status == "cancelled" and (run.error or "").startswith(INTERRUPTED)


def settle_trial(study: optuna.Study, number: int, p: _Pending, store: RunStore) -> str | None:
    """Report progress, prune, or tell the result of one trial; returns its final state or None."""
    if not p.run_ids:
        _tell(study, p.trial, state=optuna.trial.TrialState.FAIL)
        return "failed"
    runs = [store.get(i) for i in p.run_ids]
    # Pruning on training progress (gates per episode) of the trial's running runs, reported once per iteration
    # seen; a pruned trial's runs that have not finished are cancelled (the queued ones at once).
    # A recipe's stages count iterations over the whole recipe, so a later stage's progress goes on the same axis;
    # a stage that succeeded is not an end (its next stage waits), a failed or cancelled run is.
    scored = scored_run_ids(runs)
    final = [r for r in runs if r.id in scored]
    live = [r for r in runs if r.status == "running" and r.progress]
    its = [int(r.progress["iteration"]) for r in live if r.progress.get("iteration") is not None]
    gates = [g for r in live if (g := r.progress.get("Episode/gates_passed")) is not None]
    ended = any(r.status in FINAL for r in final) or any(r.status in ("failed", "cancelled") for r in runs)
    if its and gates and min(its) not in p.reported and not ended:
        step = min(its)
        p.trial.report(intermediate_value(sum(gates) / len(gates)), step)
        p.reported.add(step)
        if p.trial.should_prune():
            for r in runs:
                store.request_cancel(r.id, "cancelled: its trial was pruned")
            runs = [store.get(i) for i in p.run_ids]
            if _tell(study, p.trial, state=optuna.trial.TrialState.PRUNED):
                print(_format_row(number, "pruned", None, runs, p.params), flush=True)
            return "pruned"
    if not all(r.status in FINAL for r in runs) or any(_interrupted(r) for r in runs):
        return None  # an interrupted run waits for the search to resume (not a failed trial)
    ok = [r for r in final if r.status == "succeeded" and r.results]
    if len(ok) == len(final) and all(r.status == "succeeded" for r in runs):
        value = objective_value([r.results for r in ok])
        if _tell(study, p.trial, values=value):
            print(_format_row(number, "complete", value, runs, p.params, final), flush=True)
        return "complete"
    errs = [(r.error or "").strip().splitlines()[-1:] for r in runs if r.status != "succeeded"]
    if _tell(study, p.trial, state=optuna.trial.TrialState.FAIL):
        print(_format_row(number, "failed", None, runs, p.params, final) + f" | {errs}", flush=True)
    return "failed"


#: How long the API's reconciler leaves a running trial without runs alone: `queue_trial` asks Optuna for the
#: trial first and creates its runs after, so a trial seen between the two is being queued, not lost.
NO_RUNS_GRACE_S = 60.0


def reconcile(store: RunStore, spec: StudySpec, *, now: dt.datetime | None = None) -> None:
    """Settle every open trial of a study from its runs (used by the API server). A trial without runs fails
    only once it is older than NO_RUNS_GRACE_S (a request may be queueing its runs right now).
    """
    study = make_study(spec, store.url)
    now = now or dt.datetime.now()  # Optuna's datetime_start is local and naive
    for number, p in open_trials(study, spec, store).items():
        if not p.run_ids and p.started is not None and (now - p.started).total_seconds() < NO_RUNS_GRACE_S:
            continue
        if any((run := store.get(i)) is not None and run.group_id is not None for i in p.run_ids):
            continue  # a population's trials are reported, pruned and told by the process that trains it
        settle_trial(study, number, p, store)


def _show_progress(progress: RunProgress, store: RunStore, pending: dict[int, _Pending], finished: int,
                   trials: int, slots: int) -> None:
    """The running trials' iteration, gates per episode and ETA (from the runs' heartbeat progress)."""
    runs, labels = [], {}
    for number, p in pending.items():
        for rid in p.run_ids:
            if (run := store.get(rid)) is not None:
                runs.append(run)
                labels[rid] = f"trial {number}" + (f" s{run.seed}" if len(p.run_ids) > 1 else "")
    eta = batch_eta_s(runs, slots)
    progress.update(runs, labels, header=f"{finished} of {trials} trials finished"
                    + (f", these in {format_duration(eta)}" if eta is not None else ""))


def run_search(
    spec: StudySpec,
    *,
    store: RunStore,
    preset: str | None = None,
    trials: int | None = None,
    device: str | None = None,
    slots: int = 1,
    workspace: Path | None = None,
    embedded_worker: bool = True,
    output: Path | None = None,
    poll_s: float = 2.0,
    executor: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Run (or resume) the study until it has `trials` finished trials; returns the best trial.

    Interrupted (KeyboardInterrupt), the runs it queued that have not finished are cancelled (and queued
    again by the next run_search of the study) and the KeyboardInterrupt goes on to the caller.
    `executor`: the embedded executor's options (`racelab.runs.executors.make_executor`: {"executor": "ray",
    "address": …}).
    """
    spec, preset_overrides, base, resolved = study_budget(spec, preset, trials, device)
    if embedded_worker:
        check_device(resolved.train.device, "train.device")
    study = make_study(spec, store.url, resolved.train.iterations)
    owner = study_owner(spec.name)
    driver = RunDriver(store, owner=owner, name=f"search:{spec.name}", title=f"study {spec.name}", slots=slots,
                       workspace=workspace, embedded_worker=embedded_worker, executor=executor, poll_s=poll_s)

    # Resume: trials left RUNNING by an interrupted search are re-attached to their runs (or failed).
    pending = open_trials(study, spec, store)
    together = sorted(n for n, p in pending.items() if any(store.get(i).group_id is not None for i in p.run_ids))
    if together:
        raise ConfigError(f"study {spec.name}: trial(s) {', '.join(map(str, together))} train as a population; "
                          "go on with `platform search --population K` first")
    for p in pending.values():
        driver.requeue_orphans(store.get(rid) for rid in p.run_ids)
        again = store.requeue_interrupted(p.run_ids, owner)
        if again:
            print(f"trial {p.trial.number}: run {', '.join(map(str, again))} queued again (interrupted before)",
                  flush=True)
    shown = preset or f"none (--preset: {', '.join(spec.presets) or 'none'})"
    print(f"study {spec.name!r}: {spec.trials} trials × {spec.seeds_per_trial} seed(s), preset {shown}, "
          f"database {store.url}", flush=True)

    def finished() -> int:
        done = (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED, optuna.trial.TrialState.FAIL)
        return len(study.get_trials(deepcopy=False, states=done))

    def queue() -> None:  # a trial per free slot, up to the study's count
        while len(pending) < slots and finished() + len(pending) < spec.trials:
            p = queue_trial(study, spec, base, preset_overrides, store, owner)
            pending[p.trial.number] = p

    def settle() -> bool:
        for number, p in list(pending.items()):
            if settle_trial(study, number, p, store) is not None:
                del pending[number]
        return finished() >= spec.trials and not pending

    def show(progress: RunProgress) -> None:
        _show_progress(progress, store, pending, finished(), spec.trials, slots)

    with driver.running(what=f"run(s) of study {spec.name!r}", stopped="the search was stopped", again="resume"):
        driver.wait(settle, queue=queue, show=show)

    return write_best(study, spec, output)


def write_best(study: optuna.Study, spec: StudySpec, output: Path | None = None) -> dict[str, Any]:
    """Write the best completed trial's configuration (default experiments/generated/<study>_best.yaml), print
    it, and return the search's summary: {"study", "best": None or {trial, value, params, config}}.
    """
    complete = study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))
    if not complete:
        print("no trial completed", flush=True)
        return {"study": spec.name, "best": None}
    best = study.best_trial
    params = params_from_optuna(spec, best.params)
    out = output or Path("experiments") / "generated" / f"{spec.name}_best.yaml"
    write_best_config(spec, params, out)
    print(f"best: trial {best.number}, objective {best.value:.2f}", flush=True)
    for k, v in params.items():
        print(f"  {k} = {v}", flush=True)
    print(f"best configuration written to {out}", flush=True)
    return {"study": spec.name, "best": {"trial": best.number, "value": best.value, "params": params,
                                         "config": str(out)}}
