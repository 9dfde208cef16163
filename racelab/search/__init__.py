"""Optuna studies over reward weights and curricula, and the search that runs them through the run store."""

from racelab.search.study import StudySpec, available_studies, load_study, objective_value

__all__ = ["StudySpec", "available_studies", "load_study", "objective_value"]
