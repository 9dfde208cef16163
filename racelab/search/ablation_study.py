"""The ablations' definition: a study file of `kind: ablations` (experiments/studies/ablations.yaml).

Each variant is a name, what it changes (in words, for the report), the dotted config overrides that make it
and, but for the baseline, the claim of the seed paper the report holds against the measured runs. The
first variant is the baseline (no overrides) every other is compared with. The file is found like any
study (`racelab.search.study.find_study`: $RACELAB_STUDIES, ./experiments/studies, the repository's).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from racelab.config import ConfigError, resolve
from racelab.search.study import find_study, study_kind, validate_study_file

#: The study file `platform report ablations` runs.
ABLATION_STUDY = "ablations"


class Ablation(BaseModel):
    """One variant of the ablations."""

    model_config = ConfigDict(extra="forbid")

    name: str = Field(pattern=r"^[a-z0-9][a-z0-9 _-]{0,39}$",
                      description="Variant name (lower case, digits, space, - and _): run names and report rows.")
    change: str = Field(min_length=1, description="What the variant changes, in words (the report's column).")
    overrides: dict[str, Any] = Field(
        default_factory=dict, description="Dotted config keys and values applied to the base experiment, "
        "validated as `--set` is, e.g. {env.reward.scales.speed: 1.0}."
    )
    claim: str | None = Field(
        None, description="What the seed paper says of the variant; the report compares it with the runs "
        "(None: the baseline)."
    )


class AblationStudySpec(BaseModel):
    """An ablations study file (`kind: ablations`)."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["ablations"] = Field(description="Marks the file as ablations (not an Optuna study).")
    name: str = Field(min_length=1, description="Study name.")
    description: str = Field("", description="One line on what the variants test.")
    variants: list[Ablation] = Field(min_length=1, description="The variants; the first is the baseline.")

    @model_validator(mode="after")
    def _baseline_first_names_unique(self) -> AblationStudySpec:
        if self.variants[0].overrides:
            raise ValueError(f"variants.0 ({self.variants[0].name}): the first variant is the baseline, with no "
                             "overrides")
        names = [v.name for v in self.variants]
        if len(set(names)) != len(names):
            raise ValueError(f"variants: names must differ (got {', '.join(names)})")
        return self


def load_ablation_study(name_or_path: str = ABLATION_STUDY) -> tuple[AblationStudySpec, Path]:
    """An ablations study by name or path, each variant's overrides checked against the configuration;
    errors name the file, the variant and the key.
    """
    path = find_study(name_or_path)
    if (kind := study_kind(path)) != "ablations":
        raise ConfigError(f"{path}: a {kind} study, not ablations (kind: ablations)")
    spec = validate_study_file(path, AblationStudySpec)
    for k, variant in enumerate(spec.variants):
        try:
            resolve(variant.overrides)
        except ConfigError as exc:
            raise ConfigError(f"{path}: variants.{k} ({variant.name}): {exc}") from None
    return spec, path


def ablation_variants(name_or_path: str = ABLATION_STUDY) -> list[Ablation]:
    """The variants of the ablations study, the baseline first."""
    return load_ablation_study(name_or_path)[0].variants
