"""Study definitions (YAML in `experiments/studies/`) and the Optuna search that runs them.

A study file names the base experiment, the search space (dotted config keys → a float range, optionally
log-scaled or switchable off, an integer range, or a list of choices), the sampler and pruner, the
number of trials, seeds per trial, the evaluation, and budget presets (`quick`, `full`) that override any
of these plus config keys.

The objective a trial minimises is `racelab.train.objective.objective_value` over the trial's seeds.
"""

from __future__ import annotations

import os
import time
import warnings
from pathlib import Path
from typing import Any, Literal, TypeVar

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from racelab.config import (
    ConfigError,
    DeprecatedKeyWarning,
    EvalProtocol,
    RaceConfig,
    canonical_key,
    dump_config,
    load_config,
    rename_legacy_overrides,
    resolve,
)

_REPO = Path(__file__).resolve().parents[2]


class Param(BaseModel):
    """One dimension of the search space."""

    model_config = ConfigDict(extra="forbid")

    low: float | None = Field(None, description="Lower bound (float or int range).")
    high: float | None = Field(None, description="Upper bound.")
    log: bool = Field(False, description="Sample on a log scale (bounds of one sign, not 0).")
    integer: bool = Field(False, description="Integer range.")
    choices: list[Any] | None = Field(None, description="Categorical choices instead of a range.")
    optional: bool = Field(False, description="First choose whether the term is on; off sets `off_value`.")
    off_value: Any = Field(0.0, description="Value when an optional parameter is off.")

    @model_validator(mode="after")
    def _kind(self) -> Param:
        if self.choices is not None:
            if self.low is not None or self.high is not None or not self.choices:
                raise ValueError("give either non-empty 'choices' or 'low' and 'high'")
        elif self.low is None or self.high is None or self.low > self.high:
            raise ValueError("a range needs 'low' ≤ 'high'")
        elif self.log and (self.low * self.high <= 0):
            raise ValueError("a log range needs bounds of one sign, not 0")
        return self


class Evaluation(BaseModel):
    """How each run of the study is evaluated after training."""

    model_config = ConfigDict(extra="forbid")

    protocol: EvalProtocol = "flying"
    num_envs: int = Field(16, ge=1, description="Race starts (random, seed 42) flown per run.")


class PresetBase(BaseModel):
    """A budget: fields that replace the study's own (those left None keep them) and config overrides."""

    model_config = ConfigDict(extra="forbid")

    evaluation: Evaluation | None = None
    overrides: dict[str, Any] = Field(default_factory=dict, description="Dotted config keys → values.")


class Preset(PresetBase):
    """A budget of an Optuna study."""

    trials: int | None = Field(None, ge=1)
    seeds_per_trial: int | None = Field(None, ge=1)


class StudySpec(BaseModel):
    """A study file."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["optuna"] = Field("optuna", description="An Optuna study (reward_code: racelab.search.code_search).")
    name: str = Field(min_length=1)
    description: str = ""
    base: str = Field("experiments/racing.yaml", description="Base experiment YAML (relative to the repo).")
    space: dict[str, Param] = Field(min_length=1)
    sampler: Literal["tpe", "random"] = "tpe"
    sampler_seed: int = 0
    pruner: Literal["median", "none"] = "median"
    pruner_startup_trials: int = Field(2, ge=0, description="Trials that finish before any is pruned.")
    pruner_warmup: float = Field(
        0.25, ge=0, le=1, description="No pruning before this fraction of train.iterations (early curves are noise)."
    )
    trials: int = Field(20, ge=1)
    seeds_per_trial: int = Field(1, ge=1)
    evaluation: Evaluation = Field(default_factory=Evaluation)
    presets: dict[str, Preset] = Field(default_factory=dict)


def study_search_path() -> list[Path]:
    """Folders with study files: $RACELAB_STUDIES, ./experiments/studies, the repository's."""
    extra = [Path(p) for p in os.environ.get("RACELAB_STUDIES", "").split(os.pathsep) if p]
    return [*extra, Path.cwd() / "experiments" / "studies", _REPO / "experiments" / "studies"]


def available_studies(kind: str | None = "optuna") -> list[str]:
    """Names of the study files found, of one kind ("optuna", "reward_code"; None: all)."""
    found = {}
    for d in reversed(study_search_path()):  # earlier folders of the path win
        if d.is_dir():
            found.update({p.stem: p for p in d.glob("*.yaml")})
    return sorted(name for name, path in found.items() if kind is None or study_kind(path) == kind)


def find_study(name_or_path: str) -> Path:
    """The file of a study given by name (searched on `study_search_path()`) or path."""
    path = Path(name_or_path)
    if path.is_file():
        return path
    for folder in study_search_path():
        if (folder / f"{name_or_path}.yaml").is_file():
            return folder / f"{name_or_path}.yaml"
    raise ConfigError(f"unknown study {name_or_path!r}; available: {', '.join(available_studies(None)) or 'none'}")


def study_kind(path: Path) -> str:
    """The `kind` of a study file: "optuna" (the default), "reward_code" or "ablations"; unreadable files count
    as optuna (loading them reports the error).
    """
    try:
        raw = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError):
        return "optuna"
    return str(raw.get("kind", "optuna")) if isinstance(raw, dict) else "optuna"


def _rename_legacy_keys(raw: Any, path: Path) -> Any:
    """A study file's dotted config keys (its space, its presets' and variants' overrides) with deprecated keys
    read as their new names (racelab.config.canonical_key), one DeprecatedKeyWarning naming the file each.
    """
    if not isinstance(raw, dict):
        return raw
    raw = dict(raw)

    def renamed(keys: Any, where: str) -> Any:
        if not isinstance(keys, dict):
            return keys
        out, messages = rename_legacy_overrides(keys, where=f"{path}: {where}")
        for message in messages:
            warnings.warn(message, DeprecatedKeyWarning, stacklevel=4)
        return out

    if "space" in raw:
        raw["space"] = renamed(raw["space"], "space")
    for group in ("presets", "variants"):
        entries = raw.get(group)
        items = entries.items() if isinstance(entries, dict) else enumerate(entries) if isinstance(entries, list) \
            else ()
        for key, entry in items:
            if isinstance(entry, dict) and "overrides" in entry:
                entries[key] = {**entry, "overrides": renamed(entry["overrides"], f"{group}.{key} overrides")}
    return raw


def validate_study_file(path: Path, model: type[BaseModel]) -> BaseModel:
    """Parse and validate a study file with `model`; errors name the file and the key."""
    try:
        raw = _rename_legacy_keys(yaml.safe_load(path.read_text()), path)
        return model.model_validate(raw)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from exc
    except ValidationError as exc:
        msg = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors())
        raise ConfigError(f"{path}: {msg}") from exc


def load_study(name_or_path: str) -> tuple[StudySpec, Path]:
    """An Optuna study by name or path; errors name the file and the key."""
    path = find_study(name_or_path)
    if (kind := study_kind(path)) != "optuna":
        raise ConfigError(f"{path}: a {kind} study, not an Optuna study (reward_code: racelab.search.code_search; "
                          "ablations: platform report ablations)")
    return validate_study_file(path, StudySpec), path


SpecT = TypeVar("SpecT", bound=BaseModel)


def apply_preset(spec: SpecT, preset: str | None) -> tuple[SpecT, dict[str, Any]]:
    """The study (an Optuna or a reward-code study) with the preset's settings, and its config overrides."""
    if preset is None:
        return spec, {}
    if preset not in spec.presets:
        raise ConfigError(f"study {spec.name!r} has no preset {preset!r}; presets: {', '.join(spec.presets) or 'none'}")
    p = spec.presets[preset]
    updated = spec.model_copy(deep=True)
    for key in type(p).model_fields:
        if key != "overrides" and getattr(p, key) is not None:
            setattr(updated, key, getattr(p, key))
    return updated, dict(p.overrides)


def base_config(spec: StudySpec) -> RaceConfig:
    """The study's base experiment."""
    path = Path(spec.base)
    if not path.is_absolute() and not path.exists():
        path = _REPO / spec.base
    return load_config(path)


#: Largest population a `full` preset trains by default on cuda (16 members × 4096 envs fit one 80 GB card).
DEFAULT_POPULATION = 16


def populations_by_default(preset: str | None, cfg: RaceConfig) -> bool:
    """Whether a command trains runs of `cfg` (the base with the preset) as populations unless told: for a
    preset named `full` on cuda, where one full-budget run leaves most of the card idle, unless the runs are
    recipes (a population trains one stage).
    """
    return preset == "full" and cfg.train.device.startswith("cuda") and not cfg.train.stages


def default_population(preset: str | None, cfg: RaceConfig, batch: int) -> int:
    """Members per population when the command does not say: `batch` (a round, or the trials; at most
    DEFAULT_POPULATION) where `populations_by_default`, else 0 (one run at a time).
    """
    return min(batch, DEFAULT_POPULATION) if populations_by_default(preset, cfg) else 0


def check_device(device: str, key: str = "--device") -> None:
    """Refuse up front a device this machine cannot run (a ConfigError naming `key`): cuda without a CUDA
    device visible to torch, or a name that is neither cpu nor cuda[:N].
    """
    kind, _, index = device.partition(":")
    if kind not in ("cpu", "cuda") or (index and (kind != "cuda" or not index.isdigit())):
        raise ConfigError(f"{key}: {device!r} is not a device (cpu, cuda or cuda:N)")
    if kind == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise ConfigError(f"{key}: {device!r} was asked for but torch sees no CUDA device on this machine "
                              "(use --device cpu)")


def suggest(trial, spec: StudySpec) -> dict[str, Any]:
    """Draw one point of the search space through an Optuna trial; returns dotted key → value."""
    params: dict[str, Any] = {}
    for key, p in spec.space.items():
        if p.optional and not trial.suggest_categorical(f"{key}:on", [True, False]):
            params[key] = p.off_value
            continue
        if p.choices is not None:
            params[key] = trial.suggest_categorical(key, p.choices)
        elif p.integer:
            params[key] = trial.suggest_int(key, int(p.low), int(p.high), log=p.log)
        else:
            params[key] = trial.suggest_float(key, p.low, p.high, log=p.log)
    return params


def params_from_optuna(spec: StudySpec, optuna_params: dict[str, Any]) -> dict[str, Any]:
    """Optuna's stored params (with the ":on" switches) → dotted config keys → values. Params stored under a
    deprecated key (a trial of an older study file) are read as their new key.
    """
    optuna_params = {canonical_key(k.removesuffix(":on")) + (":on" if k.endswith(":on") else ""): v
                     for k, v in optuna_params.items()}
    out = {}
    for key, p in spec.space.items():
        if p.optional and not optuna_params.get(f"{key}:on", True):
            out[key] = p.off_value
        elif key in optuna_params:
            out[key] = optuna_params[key]
    return out


def write_best_config(spec: StudySpec, params: dict[str, Any], out: Path) -> Path:
    """The base experiment with the best parameters (not the preset's budget) as a new experiment YAML."""
    cfg = resolve(params, base_config(spec))
    cfg.name = f"{spec.name}-best"
    out.parent.mkdir(parents=True, exist_ok=True)
    dump_config(cfg, out)
    header = (f"# Best configuration of study {spec.name!r}, written {time.strftime('%Y-%m-%d %H:%M:%S')}.\n"
              f"# Searched parameters: {params}\n")
    out.write_text(header + out.read_text())
    return out
