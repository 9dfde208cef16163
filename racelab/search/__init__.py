"""Optuna studies over reward weights and curricula, the search that runs them through the run store, and the
Eureka-style reward-code search (racelab.search.code_search: templated programs, reflection, proposers).

The names below load `racelab.search.study` (Optuna, the config) on first use, so that the reward-code
checker and its check process (racelab.tasks.reward_check, racelab.search.reward_sandbox) import light.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from racelab.search.study import StudySpec, available_studies, load_study
    from racelab.train.objective import objective_value

__all__ = ["StudySpec", "available_studies", "load_study", "objective_value"]
_HOMES = {"objective_value": "racelab.train.objective"}


def __getattr__(name: str):
    if name in __all__:
        return getattr(importlib.import_module(_HOMES.get(name, "racelab.search.study")), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
