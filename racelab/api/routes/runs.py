"""/runs: queue, list, read, follow and cancel runs."""

from __future__ import annotations

import math
import re
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query, Response, status
from fastapi import Path as PathParam

from racelab.api.deps import SettingsDep, StoreDep, TokenDep
from racelab.api.errors import READ_ERRORS, WRITE_ERRORS, responses
from racelab.api.limits import QUEUE_LOCK, LimitError, check_config, check_plans, check_quota
from racelab.api.models import MetricsPublic, RunCreate, RunPublic, RunsPublic
from racelab.config import ConfigError, canonical_key, load_config, rename_legacy_overrides, resolve
from racelab.run_layout import read_metrics as read_run_metrics
from racelab.runs import STATUSES, Run
from racelab.tasks.tracks import available_tracks
from racelab.train.recipe import StagePlan, plan_recipe, store_stages

router = APIRouter(prefix="/runs", tags=["runs"])

_DEVICE = re.compile(r"^(cpu|cuda(:\d{1,2})?)$")
#: A recipe stage's override: "train.stages.<i>.overrides.<key>" sets <key> of the stage's configuration.
_STAGE_OVERRIDE = re.compile(r"^train\.stages\.\d+\.overrides\.(.+)$")
#: Longest string an override may set (track, device and activation names are short).
MAX_STRING = 256
#: Integer fields hold 32-bit integers (the simulator's kernels and the seeds take no more).
MAX_INT = 2**31 - 1
#: Run ids are 64-bit database integers; larger numbers are a 422, not a database overflow.
RunId = Annotated[int, PathParam(ge=1, le=2**62, description="Run id.")]


def to_public(run: Run, children: list[int] | None = None) -> RunPublic:
    """The API view of a run (`children`: the runs that go on from it, where the caller looked them up)."""
    fields = {k: getattr(run, k) for k in RunPublic.model_fields if k != "children"}
    return RunPublic(**fields, children=children or [])


def unprocessable(field: list[Any], message: str) -> HTTPException:
    """A 422 shaped like FastAPI's own validation errors, naming the field."""
    return HTTPException(status_code=status.HTTP_422_UNPROCESSABLE_CONTENT,
                         detail=[{"loc": ["body", *field], "msg": message, "type": "value_error"}])


def _kind(value: Any) -> str:
    return "a boolean" if isinstance(value, bool) else "an integer" if isinstance(value, int) else \
        "a number" if isinstance(value, float) else "a string" if isinstance(value, str) else "a list or mapping"


def _field(key: str) -> str:
    """The configuration field an override key sets: itself, or for a recipe stage's override
    (train.stages.<i>.overrides.<key>) the <key> it sets in the stage's configuration.
    """
    stage = _STAGE_OVERRIDE.match(key)
    return canonical_key(stage.group(1)) if stage else key


def _check_type(key: str, value: Any, base: dict) -> None:
    """An override has the type of the field it sets: no `true` for an integer, no "8" for a number, no
    integer beyond 32 bits. A recipe stage's override is checked against the field it sets in the stage.
    """
    node: Any = base
    for part in _field(key).split("."):
        if isinstance(node, dict) and part in node:
            node = node[part]
        elif isinstance(node, list) and part.isdigit() and int(part) < len(node):
            node = node[int(part)]
        else:
            return  # not a field: resolve() names it
    if node is None or isinstance(node, (dict, list)):
        return
    if isinstance(node, bool):
        ok = isinstance(value, bool)
    elif isinstance(node, int):
        ok = isinstance(value, int) and not isinstance(value, bool) or isinstance(value, float) and value.is_integer()
    elif isinstance(node, float):
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    else:
        ok = isinstance(value, str)
    if not ok:
        raise unprocessable(["overrides", key], f"{key} expects {_kind(node)}, not {_kind(value)}")
    if isinstance(node, int) and not isinstance(node, bool) and abs(value) > MAX_INT:
        raise unprocessable(["overrides", key], f"{key} is {value:.4g}; integer fields hold 32-bit integers "
                                                f"(at most ±{MAX_INT:,})")


def validated_config(body: RunCreate, settings) -> tuple[dict, list[StagePlan], int, list[str]]:
    """The experiment (or recipe) with the overrides applied; only known fields of the right type within their
    ranges, plus the API's own limits (track names only, bounded cost multipliers and a budget over all the
    stages: racelab.api.limits), for every stage of a recipe; returns the configuration, its stages, their
    env steps in all and one message per deprecated override key (read as its new key,
    racelab.config.canonical_key).
    """
    if body.recipe is not None:
        folder, name, field = settings.experiments_dir / "recipes", body.recipe, "recipe"
    else:
        folder, name, field = settings.experiments_dir, body.experiment, "experiment"
    path = folder / f"{name}.yaml"
    if not path.is_file():
        known = sorted(p.stem for p in folder.glob("*.yaml"))
        raise HTTPException(status_code=status.HTTP_404_NOT_FOUND,
                            detail=f"unknown {field} {name!r}; known: {', '.join(known)}")
    try:
        overrides, deprecations = rename_legacy_overrides(dict(body.overrides), where="overrides")
    except ConfigError as exc:
        raise unprocessable(["overrides"], str(exc)) from None
    for key, value in overrides.items():
        if _field(key) == "env.reward.code":  # the API never runs code it received (nor has a stage run it)
            raise unprocessable(["overrides", key], "reward programs cannot be submitted through the API")
        if not re.fullmatch(r"[a-z_]+(\.[a-z0-9_]+){0,5}", key):
            raise unprocessable(["overrides", key], "keys are dotted config field names, e.g. env.reward.scales.gate")
        if isinstance(value, float) and not math.isfinite(value):
            raise unprocessable(["overrides", key], "must be a finite number")
        if isinstance(value, str) and len(value) > MAX_STRING:
            raise unprocessable(["overrides", key], f"a string of {len(value):,} characters; at most {MAX_STRING} "
                                                    "characters")
    try:
        base = load_config(path)
        raw = base.model_dump(mode="json")
        for key, value in overrides.items():
            _check_type(key, value, raw)
        cfg = resolve(overrides, base)
    except ConfigError as exc:
        key = next((k for k in overrides if k in str(exc)), None)
        raise unprocessable(["overrides", *([key] if key else [])], str(exc)) from None
    _check_names(cfg, ["overrides"], "")
    try:
        check_config(cfg, settings)
    except LimitError as exc:
        raise unprocessable(["overrides", exc.key], exc.message) from None
    cfg.train.seed = body.seed
    try:
        plans = plan_recipe(cfg, origin=f"{field} {name}")
    except ConfigError as exc:
        raise unprocessable([field], str(exc)) from None
    for plan in plans:
        if plan.config is not cfg:  # a plain run is its own one stage, checked above
            _check_names(plan.config, [field], f"stage {plan.name!r}: ")
    try:
        steps = check_plans(plans, settings)
    except LimitError as exc:
        raise unprocessable(["overrides", exc.key] if len(plans) == 1 else [field], exc.message) from None
    return cfg.model_dump(mode="json"), plans, steps, deprecations


def _check_names(cfg, loc: list[Any], stage: str) -> None:
    """The names a configuration gives the worker: a track of the track folders (never a path), a device."""
    if cfg.env.track not in available_tracks():
        raise unprocessable([*loc, "env.track"], f"{stage}env.track: unknown track; available: "
                                                 f"{', '.join(available_tracks())}")
    if not _DEVICE.fullmatch(cfg.train.device):
        raise unprocessable([*loc, "train.device"], f"{stage}train.device: must be cpu, cuda or cuda:N")


@router.post("", status_code=status.HTTP_201_CREATED, response_model=RunPublic,
             responses={**WRITE_ERRORS, **responses(404, 429)})
def create_run(body: RunCreate, response: Response, store: StoreDep, settings: SettingsDep,
               _: TokenDep) -> RunPublic:
    """Queue a run; it starts when a worker claims it. A recipe queues one run per stage and answers with the
    first (its `children` lead to the others). 404: unknown experiment or recipe; 422: an override that is
    not a known field of the right type within its range and the API's limits; 429: the queue quota is
    reached. An override under a deprecated key is read as its new key; a Warning header names both.
    """
    config, plans, steps, deprecations = validated_config(body, settings)
    for message in deprecations:  # HTTP's Warning field (RFC 7234 §5.5), 299: a persistent warning
        response.headers.append("Warning", f'299 racelab "{message}"')
    device = config["train"]["device"].split(":")[0]
    if body.recipe is not None:
        with QUEUE_LOCK:
            check_quota(store, settings, len(plans), steps)
            runs = store.create_recipe(
                name=body.name or f"{body.recipe}-s{body.seed}", seed=body.seed,
                experiment=f"experiments/recipes/{body.recipe}.yaml", device=device,
                evaluation=body.evaluation.model_dump(),
                stages=store_stages(plans),
            )
        return to_public(runs[0], store.children_of(runs[0].id))
    with QUEUE_LOCK:
        check_quota(store, settings, 1, steps)
        run = store.create_run(
            name=body.name or f"{body.experiment}-s{body.seed}",
            config=config,
            seed=body.seed,
            experiment=f"experiments/{body.experiment}.yaml",
            device=device,
            evaluation=body.evaluation.model_dump(),
        )
    return to_public(run)


@router.get("", response_model=RunsPublic, responses=READ_ERRORS)
def list_runs(
    store: StoreDep,
    status_: str | None = Query(None, alias="status", pattern="^(" + "|".join(STATUSES) + ")$"),
    study: str | None = Query(None, max_length=200),
    limit: int = Query(50, ge=1, le=500),
    offset: int = Query(0, ge=0, le=10**9),
) -> RunsPublic:
    """Runs newest first, filtered by status and study, paginated."""
    runs, count = store.list(status=status_, study=study, limit=limit, offset=offset)
    return RunsPublic(data=[to_public(r) for r in runs], count=count, limit=limit, offset=offset)


def _get(store, run_id: int) -> Run:
    run = store.get(run_id)
    if run is None:
        raise HTTPException(status_code=status.HTTP_404_NOT_FOUND, detail=f"no run {run_id}")
    return run


@router.get("/{run_id}", response_model=RunPublic, responses={**READ_ERRORS, **responses(404)})
def read_run(run_id: RunId, store: StoreDep) -> RunPublic:
    """Status, timestamps, results and error of one run, and its lineage (parent, children, stage)."""
    return to_public(_get(store, run_id), store.children_of(run_id))


@router.get("/{run_id}/metrics", response_model=MetricsPublic, responses={**READ_ERRORS, **responses(404)})
def read_metrics(run_id: RunId, store: StoreDep) -> MetricsPublic:
    """The training curve (metrics.csv of the run directory); empty while the run is queued."""
    run = _get(store, run_id)
    if not run.run_dir:
        return MetricsPublic(run_id=run_id, columns=[], rows=[])
    metrics = read_run_metrics(run.run_dir)  # no file yet: no columns, no rows
    rows = [{k: v if math.isfinite(v) else None for k, v in row.items()} for row in metrics.to_dict("records")]
    return MetricsPublic(run_id=run_id, columns=list(metrics.columns), rows=rows)


@router.post("/{run_id}/cancel", response_model=RunPublic, responses={**WRITE_ERRORS, **responses(404)})
def cancel_run(run_id: RunId, store: StoreDep, _: TokenDep) -> RunPublic:
    """Cancel: a queued run at once, a running one as soon as its worker sees the request."""
    _get(store, run_id)
    return to_public(store.request_cancel(run_id))
