"""/runs: queue, list, read, follow and cancel runs."""

from __future__ import annotations

import csv
import math
import re
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query, status
from fastapi import Path as PathParam

from racelab.api.deps import SettingsDep, StoreDep, TokenDep
from racelab.api.models import MetricsPublic, RunCreate, RunPublic, RunsPublic
from racelab.config import ConfigError, RaceConfig, load_config, resolve
from racelab.runs import STATUSES, Run
from racelab.sim.track import available_tracks
from racelab.train.recipe import plan_recipe

router = APIRouter(prefix="/runs", tags=["runs"])

_DEVICE = re.compile(r"^(cpu|cuda(:\d{1,2})?)$")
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


def validated_config(body: RunCreate, settings) -> dict:
    """The experiment (or recipe) with the overrides applied; only known fields within their ranges, plus the
    API's own limits (track names only, bounded budgets).
    """
    if body.recipe is not None:
        folder, name, field = settings.experiments_dir / "recipes", body.recipe, "recipe"
    else:
        folder, name, field = settings.experiments_dir, body.experiment, "experiment"
    path = folder / f"{name}.yaml"
    if not path.is_file():
        known = sorted(p.stem for p in folder.glob("*.yaml"))
        raise unprocessable([field], f"unknown {field} {name!r}; known: {', '.join(known)}")
    for key, value in body.overrides.items():
        if key == "env.reward.code":  # the API never runs code it received
            raise unprocessable(["overrides", key], "reward programs cannot be submitted through the API")
        if not re.fullmatch(r"[a-z_]+(\.[a-z0-9_]+){0,5}", key):
            raise unprocessable(["overrides", key], "keys are dotted config field names, e.g. env.reward.w_gate")
        if isinstance(value, float) and not math.isfinite(value):
            raise unprocessable(["overrides", key], "must be a finite number")
    try:
        cfg = resolve(dict(body.overrides), load_config(path))
    except ConfigError as exc:
        key = next((k for k in body.overrides if k in str(exc)), None)
        raise unprocessable(["overrides", *([key] if key else [])], str(exc)) from None
    if cfg.env.track not in available_tracks():
        raise unprocessable(["overrides", "env.track"], f"unknown track; available: {', '.join(available_tracks())}")
    if not _DEVICE.fullmatch(cfg.train.device):
        raise unprocessable(["overrides", "train.device"], "must be cpu, cuda or cuda:N")
    if cfg.env.num_envs > settings.max_envs:
        raise unprocessable(["overrides", "env.num_envs"], f"at most {settings.max_envs} through the API")
    if cfg.train.iterations > settings.max_iterations:
        raise unprocessable(["overrides", "train.iterations"], f"at most {settings.max_iterations} through the API")
    cfg.train.seed = body.seed
    try:
        for plan in plan_recipe(cfg, origin=f"{field} {name}"):
            if plan.config.env.num_envs > settings.max_envs:
                raise unprocessable([field], f"stage {plan.name!r}: at most {settings.max_envs} envs through the API")
    except ConfigError as exc:
        raise unprocessable([field], str(exc)) from None
    return cfg.model_dump(mode="json")


@router.post("", status_code=status.HTTP_201_CREATED, response_model=RunPublic)
def create_run(body: RunCreate, store: StoreDep, settings: SettingsDep, _: TokenDep) -> RunPublic:
    """Queue a run; it starts when a worker claims it. A recipe queues one run per stage and answers with the
    first (its `children` lead to the others).
    """
    config = validated_config(body, settings)
    device = config["train"]["device"].split(":")[0]
    if body.recipe is not None:
        plans = plan_recipe(RaceConfig.model_validate(config), origin=f"recipe {body.recipe}")
        runs = store.create_recipe(
            name=body.name or f"{body.recipe}-s{body.seed}", seed=body.seed,
            experiment=f"experiments/recipes/{body.recipe}.yaml", device=device,
            evaluation=body.evaluation.model_dump(),
            stages=[{"name": p.name, "config": p.config.model_dump(mode="json"), "stage": p.record()} for p in plans],
        )
        return to_public(runs[0], store.children_of(runs[0].id))
    run = store.create_run(
        name=body.name or f"{body.experiment}-s{body.seed}",
        config=config,
        seed=body.seed,
        experiment=f"experiments/{body.experiment}.yaml",
        device=device,
        evaluation=body.evaluation.model_dump(),
    )
    return to_public(run)


@router.get("", response_model=RunsPublic)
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


@router.get("/{run_id}", response_model=RunPublic)
def read_run(run_id: RunId, store: StoreDep) -> RunPublic:
    """Status, timestamps, results and error of one run, and its lineage (parent, children, stage)."""
    return to_public(_get(store, run_id), store.children_of(run_id))


@router.get("/{run_id}/metrics", response_model=MetricsPublic)
def read_metrics(run_id: RunId, store: StoreDep) -> MetricsPublic:
    """The training curve (metrics.csv of the run directory); empty while the run is queued."""
    run = _get(store, run_id)
    path = Path(run.run_dir) / "metrics.csv" if run.run_dir else None
    if path is None or not path.is_file():
        return MetricsPublic(run_id=run_id, columns=[], rows=[])
    with path.open() as f:
        reader = csv.DictReader(f)
        rows = []
        for row in reader:
            parsed = {}
            for k, v in row.items():
                try:
                    x = float(v) if v not in (None, "") else None
                except ValueError:
                    x = None
                parsed[k] = x if x is None or math.isfinite(x) else None
            rows.append(parsed)
        columns = list(reader.fieldnames or [])
    return MetricsPublic(run_id=run_id, columns=columns, rows=rows)


@router.post("/{run_id}/cancel", response_model=RunPublic)
def cancel_run(run_id: RunId, store: StoreDep, _: TokenDep) -> RunPublic:
    """Cancel: a queued run at once, a running one as soon as its worker sees the request."""
    _get(store, run_id)
    return to_public(store.request_cancel(run_id))
