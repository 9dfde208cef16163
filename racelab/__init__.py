"""racelab: experiment management and reward search for reinforcement-learning drone racing."""

__version__ = "0.1.0"
