"""The racing task: observations, reward terms, curriculum and resets, randomisation; the rsl_rl VecEnv.

The names below load `racelab.tasks.racing_env` (and with it Warp) on first use, so that the light
modules of this package (`transition`, `reward_program`, `reward_check`) import without the simulator:
the reward-code check process (racelab.search.reward_sandbox) needs only torch.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from racelab.tasks.racing_env import RacingEnv, StepTransition, sample_env_params, tight_pairs

__all__ = ["RacingEnv", "StepTransition", "sample_env_params", "tight_pairs"]


def __getattr__(name: str):
    if name in __all__:
        return getattr(importlib.import_module("racelab.tasks.racing_env"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
