from __future__ import annotations

from racelab.config import RaceConfig, resolve


def tiny_member(name: str, seed: int, iterations: int = 3, **overrides) -> RaceConfig:
    """A member small enough for a CPU test: 16 envs, 8-step rollouts, 2 mini-batches."""
    base = {"name": name, "env.num_envs": 16, "ppo.num_steps_per_env": 8, "ppo.num_mini_batches": 2,
            "train.iterations": iterations, "train.save_interval": 1, "train.seed": seed,
            # deaths (too low) from 0.1 s on: episodes end within the first rollouts, so their statistics exist
            "env.termination.z_min_after_s": 0.1}
    return resolve({**base, **overrides}, RaceConfig())

