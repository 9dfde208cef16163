"""/studies: the search studies, their trials and best results; queue more trials."""

from __future__ import annotations

import re

import optuna
from fastapi import APIRouter, HTTPException, Path, status
from sqlalchemy import inspect

from racelab.api.deps import SettingsDep, StoreDep, TokenDep
from racelab.api.errors import READ_ERRORS, WRITE_ERRORS, responses
from racelab.api.limits import COST_KEYS, QUEUE_LOCK, LimitError, check_config, check_plans, check_quota
from racelab.api.models import StudiesPublic, StudyPublic, StudySummary, TrialPublic, TrialsCreate, TrialsQueued
from racelab.config import ConfigError, resolve
from racelab.search.runner import make_study, optuna_storage, queue_trial
from racelab.search.study import apply_preset, available_studies, base_config, load_study, params_from_optuna
from racelab.train.recipe import plan_recipe

router = APIRouter(prefix="/studies", tags=["studies"])
NamePath = Path(pattern=r"^[A-Za-z0-9_-]{1,64}$")
_STORAGES: dict[str, optuna.storages.RDBStorage] = {}


def _spec(name: str):
    if name not in available_studies():
        raise HTTPException(status_code=status.HTTP_404_NOT_FOUND,
                            detail=f"no study {name!r}; studies: {', '.join(available_studies())}")
    return load_study(name)[0]


def _optuna(store, name: str) -> optuna.Study | None:
    """The Optuna study, or None. Reads create nothing: without Optuna's tables there is no study (opening
    Optuna's storage would create them).
    """
    if not inspect(store.engine).has_table("studies"):
        return None
    if store.url not in _STORAGES:  # one storage (one engine) per database, not one per request
        _STORAGES[store.url] = optuna_storage(store.url)
    try:
        return optuna.load_study(study_name=name, storage=_STORAGES[store.url])
    except KeyError:
        return None


def _trials(store, spec, study: optuna.Study | None) -> list[TrialPublic]:
    if study is None:
        return []
    runs, _ = store.list(study=spec.name, limit=100000)
    out = []
    for t in study.get_trials(deepcopy=False):
        out.append(TrialPublic(number=t.number, state=t.state.name.lower(), value=t.value,
                               params=params_from_optuna(spec, t.params),
                               run_ids=sorted(r.id for r in runs if r.trial == t.number)))
    return out


@router.get("", response_model=StudiesPublic, responses=READ_ERRORS)
def list_studies(store: StoreDep) -> StudiesPublic:
    """The study files and how far each has got."""
    data = []
    for name in available_studies():
        spec, _ = load_study(name)
        study = _optuna(store, name)
        complete = [t for t in study.get_trials(deepcopy=False) if t.value is not None] if study else []
        data.append(StudySummary(name=name, description=spec.description,
                                 trials=len(study.get_trials(deepcopy=False)) if study else 0,
                                 best_value=min((t.value for t in complete), default=None)))
    return StudiesPublic(data=data, count=len(data))


@router.get("/{name}", response_model=StudyPublic, responses={**READ_ERRORS, **responses(404)})
def read_study(store: StoreDep, name: str = NamePath) -> StudyPublic:
    """Trials (with their runs) and the best trial."""
    spec = _spec(name)
    trials = _trials(store, spec, _optuna(store, name))
    done = [t for t in trials if t.state == "complete" and t.value is not None]
    best = min(done, key=lambda t: t.value) if done else None
    return StudyPublic(name=spec.name, description=spec.description,
                       space={k: v.model_dump(exclude_defaults=True) for k, v in spec.space.items()},
                       trials=trials, best=best)


#: A recipe stage's own cost keys in a search space: its length, and the cost keys among its overrides.
_STAGE_COST = re.compile(r"^train\.stages\.\d+\.(iterations|overrides\.(" + "|".join(map(re.escape, COST_KEYS)) + "))$")


def _costliest(spec, base, overrides: dict):
    """The trial configuration at the top of the search space's cost keys (what one trial may cost), a
    recipe's stage lengths and the cost keys of its stages' overrides included; an optional parameter's
    `off_value` is one of the values it may take.
    """
    top = {}
    for key, p in spec.space.items():
        if key in COST_KEYS or _STAGE_COST.match(key):
            values = [v for v in [*(p.choices or [p.high]), *([p.off_value] if p.optional else [])]
                      if isinstance(v, (int, float)) and not isinstance(v, bool)]
            if values:
                top[key] = int(max(values))
    return resolve({**top, **overrides}, base)


@router.post("/{name}/trials", status_code=status.HTTP_201_CREATED, response_model=TrialsQueued,
             responses={**WRITE_ERRORS, **responses(404, 429)})
def queue_trials(body: TrialsCreate, store: StoreDep, settings: SettingsDep, _: TokenDep,
                 name: str = NamePath) -> TrialsQueued:
    """Ask the study for `n` more trials and queue their runs; workers perform them, the server tells
    Optuna the results as they finish. 404: unknown study or preset; 422: the preset's runs, or the runs of a
    trial's point of the space (that trial is failed), are beyond the API's limits; 429: the queue quota is
    reached.
    """
    spec = _spec(name)
    if body.preset is not None and body.preset not in spec.presets:
        raise HTTPException(status_code=status.HTTP_404_NOT_FOUND,
                            detail=f"study {spec.name!r} has no preset {body.preset!r}; presets: "
                                   f"{', '.join(spec.presets) or 'none'}")
    try:
        spec, overrides = apply_preset(spec, body.preset)
        base = base_config(spec)
        top = _costliest(spec, base, overrides)
        check_config(top, settings)
        # the runs of one trial's seed at the top of the space: a plain run, or a recipe's stages
        stages = plan_recipe(top, origin="the study's base")
        trial_steps = check_plans(stages, settings)
    except ConfigError as exc:
        raise HTTPException(status_code=status.HTTP_422_UNPROCESSABLE_CONTENT,
                            detail=[{"loc": ["body", "preset"], "msg": str(exc), "type": "value_error"}]) from None
    except LimitError as exc:
        raise HTTPException(status_code=status.HTTP_422_UNPROCESSABLE_CONTENT,
                            detail=[{"loc": ["body", "preset"], "msg": f"the study's runs: {exc.message}",
                                     "type": "value_error"}]) from None

    def within_limits(plans) -> None:  # a trial's own point of the space, every key the bounds name
        try:
            check_plans(plans, settings)
        except LimitError as exc:
            raise ConfigError(f"the study's runs: {exc.message}") from None

    trials = body.n * spec.seeds_per_trial  # each a run, or a recipe's stages
    with QUEUE_LOCK:
        check_quota(store, settings, trials * len(stages), trials * trial_steps)
        study = make_study(spec, store.url, resolve(overrides, base).train.iterations)
        queued = []
        for _i in range(body.n):
            try:
                p = queue_trial(study, spec, base, overrides, store, check=within_limits)
            except ConfigError as exc:  # a point of the space the configuration or the bounds refuse (failed)
                raise HTTPException(status_code=status.HTTP_422_UNPROCESSABLE_CONTENT, detail=[
                    {"loc": ["body", "n"], "msg": f"trial {len(queued) + 1} of {body.n}: {exc}",
                     "type": "value_error"}]) from None
            queued.append(TrialPublic(number=p.trial.number, state="running", value=None, params=p.params,
                                      run_ids=p.run_ids))
    return TrialsQueued(study=spec.name, trials=queued)
