from __future__ import annotations

from collections.abc import Callable

import torch

from racelab.config import RaceConfig, resolve
from racelab.tasks import RacingEnv
from racelab.tasks.population_env import PopulationEnv


def tiny_member(name: str, seed: int, iterations: int = 3, **overrides) -> RaceConfig:
    """A member small enough for a CPU test: 16 envs, 8-step rollouts, 2 mini-batches."""
    base = {"name": name, "env.num_envs": 16, "ppo.num_steps_per_env": 8, "ppo.num_mini_batches": 2,
            "train.iterations": iterations, "train.save_interval": 1, "train.seed": seed,
            # deaths (too low) from 0.1 s on: episodes end within the first rollouts, so their statistics exist
            "env.termination.z_min_after_s": 0.1}
    return resolve({**base, **overrides}, RaceConfig())



def beside_a_good_member(**bad) -> tuple[list[RaceConfig], PopulationEnv, Callable[[], torch.Tensor]]:
    """A population of a good member (seed 0) and one with the overrides `bad` (seed 1), and a step of it
    under actions of 0.5 beside the good member's lone env: every step checks that the good member's rewards
    are the lone env's and returns the bad member's rewards.
    """
    members = [tiny_member("a", 0), tiny_member("bad", 1, **bad)]
    pop = PopulationEnv([m.env for m in members], seeds=[0, 1], total_iterations=2, num_steps_per_env=8)
    alone = RacingEnv(members[0].env, seed=0, total_iterations=2, num_steps_per_env=8)
    actions = torch.full((16, 4), 0.5)

    def step() -> torch.Tensor:
        _, rew, _, _ = pop.step(torch.cat([actions, actions]))
        _, r, _, _ = alone.step(actions)
        assert torch.equal(rew[:16], r)
        return rew[16:]

    return members, pop, step
