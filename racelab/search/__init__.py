"""Optuna studies over reward weights and curricula, the search that runs them through the run store, and the
Eureka-style reward-code search (racelab.search.code_search: templated programs, reflection, proposers).
"""

from racelab.search.study import StudySpec, available_studies, load_study, objective_value

__all__ = ["StudySpec", "available_studies", "load_study", "objective_value"]
