"""Request and response models, one family per resource (RunCreate / RunPublic / RunsPublic, …)."""

from __future__ import annotations

import dataclasses
import math
import typing
from typing import Annotated, Any, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, create_model, field_validator

from racelab.config import EvalProtocol
from racelab.runs.store import Run

Scalar = float | int | bool | str
#: Request models: unknown fields, NaN and ±Infinity (and 1e400, which JSON parsing makes infinite) are 422s.
REQUEST = ConfigDict(extra="forbid", allow_inf_nan=False)


def _no_bool_or_str(value: Any) -> Any:
    if isinstance(value, (bool, str)):
        raise ValueError(f"must be an integer, not {'a boolean' if isinstance(value, bool) else 'a string'}")
    return value


#: An integer as JSON Schema has it: 3 or 3.0, never true, false or "3".
JsonInt = Annotated[int, BeforeValidator(_no_bool_or_str)]
NOT_FINITE = "must be a finite number (NaN, Infinity and numbers beyond ±1.8e308 such as 1e400 are not)"


class EvaluationIn(BaseModel):
    """Evaluation after training."""

    model_config = REQUEST

    protocol: EvalProtocol = "flying"
    num_envs: JsonInt = Field(1, ge=1, le=1000)


class RunCreate(BaseModel):
    """Queue a run: an experiment of experiments/, validated overrides and a seed."""

    model_config = REQUEST

    experiment: str = Field("racing", pattern=r"^[A-Za-z0-9_-]{1,64}$", description="experiments/<name>.yaml",
                            examples=["racing"])
    recipe: str | None = Field(
        None, pattern=r"^[A-Za-z0-9_-]{1,64}$",
        description="experiments/recipes/<name>.yaml instead of an experiment: one run per stage, each queued when "
        "the stage before it succeeds.",
    )
    overrides: dict[str, Scalar] = Field(
        default_factory=dict, max_length=64,
        description='Dotted config keys to values, e.g. {"env.reward.scales.gate": 40, "train.iterations": 200}. '
        "A deprecated key (env.reward.w_gate, ...) is read as its new one, named in a Warning header.",
    )
    seed: JsonInt = Field(0, ge=0, le=2**31 - 1)
    name: str | None = Field(None, pattern=r"^[A-Za-z0-9_.-]{1,80}$")
    evaluation: EvaluationIn = Field(default_factory=EvaluationIn)

    @field_validator("overrides", mode="before")
    @classmethod
    def _finite(cls, value: Any) -> Any:
        if isinstance(value, dict):
            for key, v in value.items():
                if isinstance(v, float) and not math.isfinite(v):
                    raise ValueError(f"{key}: {NOT_FINITE}")
        return value


#: Fields of the run record the API leaves out: the server's paths, who queued a run and where it ran, and the
#: executor's bookkeeping.
RUN_PRIVATE = ("evaluation", "run_dir", "attempts", "cancel_requested", "origin", "owner", "uid", "placement")


def _run_fields() -> dict[str, Any]:
    """The run record's public fields as pydantic fields: type, default, description."""
    hints = typing.get_type_hints(Run)
    out: dict[str, Any] = {}
    for f in dataclasses.fields(Run):
        if f.name not in RUN_PRIVATE:
            default = ... if f.default is dataclasses.MISSING else f.default
            out[f.name] = (hints[f.name], Field(default, description=f.metadata.get("description")))
    return out


RunPublic = create_model(
    "RunPublic",
    __doc__="A run as the API shows it: the run record (racelab.runs.store.Run) without its private fields, with the "
    "runs that go on from it.",
    **_run_fields(),
    children=(list[int], Field(default_factory=list, description="Runs that go on from this one.")),
)


class RunsPublic(BaseModel):
    """A page of runs."""

    data: list[RunPublic]
    count: int = Field(description="Runs matching the filter (all pages).")
    limit: int
    offset: int


class MetricsPublic(BaseModel):
    """A run's training curve: one row per iteration of metrics.csv (numbers; empty cells are null)."""

    run_id: int
    columns: list[str]
    rows: list[dict[str, float | None]]


class TrialPublic(BaseModel):
    """One trial of a study."""

    number: int
    state: str
    value: float | None
    params: dict[str, Any]
    run_ids: list[int]


class StudyPublic(BaseModel):
    """A study: its definition, its trials and the best one."""

    name: str
    description: str
    space: dict[str, Any]
    trials: list[TrialPublic]
    best: TrialPublic | None


class StudySummary(BaseModel):
    """A study in the list."""

    name: str
    description: str
    trials: int
    best_value: float | None


class StudiesPublic(BaseModel):
    """All studies."""

    data: list[StudySummary]
    count: int


class TrialsCreate(BaseModel):
    """Queue more trials of a study."""

    model_config = REQUEST

    n: JsonInt = Field(1, ge=1, le=50, description="Trials to queue.")
    preset: str | None = Field(None, pattern=r"^[A-Za-z0-9_-]{1,32}$", description="Budget preset of the study.")


class TrialsQueued(BaseModel):
    """What POST /studies/{name}/trials queued."""

    study: str
    trials: list[TrialPublic]


class Health(BaseModel):
    """Liveness and what the server runs on."""

    status: Literal["ok"]
    database: str
    embedded_workers: int
    version: str


class ErrorPublic(BaseModel):
    """An error other than a validation error: 400, 401, 404, 413, 429."""

    detail: str
