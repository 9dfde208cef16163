"""The racing task: observations, reward terms, curriculum and resets, randomisation; the rsl_rl VecEnv."""

from racelab.tasks.racing_env import RacingEnv, StepTransition, sample_env_params, tight_pairs

__all__ = ["RacingEnv", "StepTransition", "sample_env_params", "tight_pairs"]
