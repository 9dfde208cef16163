"""The reward-term registry against the env: the same terms, in the same order, reading what it says."""

from __future__ import annotations

import dataclasses

import torch

from racelab.config import EnvConfig, RewardConfig
from racelab.reward_terms import REWARD_TERMS, SUMMED_TERMS, TERMS
from racelab.tasks import RacingEnv, StepTransition
from racelab.tasks.racing_env import TERM_FUNCTIONS, weighted_terms

STEP_FIELDS = ("passed", "progress_delta", "tight_pair", "speed", "action_delta_sq", "crash", "entry")


def random_step(n: int, g: torch.Generator) -> StepTransition:
    def flag():
        return torch.rand(n, generator=g) < 0.5

    return StepTransition(passed=flag(), progress_delta=torch.randn(n, generator=g), tight_pair=flag(),
                          speed=5 * torch.rand(n, generator=g), action_delta_sq=torch.rand(n, generator=g),
                          crash=flag(), entry=flag())


def test_every_added_term_has_a_function_and_the_death_cost_replaces_the_reward():
    assert list(TERM_FUNCTIONS) == [t.name for t in SUMMED_TERMS]
    assert [t.name for t in REWARD_TERMS if t.replaces_reward] == ["death"]
    assert all(f in (*STEP_FIELDS, "died") for t in REWARD_TERMS for f in t.reads)


def test_each_term_reads_only_the_kernel_outputs_the_registry_names():
    g = torch.Generator().manual_seed(0)
    r = RewardConfig()
    for term in SUMMED_TERMS:
        step = random_step(64, g)
        before = TERM_FUNCTIONS[term.name](step, r)
        other = random_step(64, g)
        changed = dataclasses.replace(step, **{f: getattr(other, f) for f in STEP_FIELDS if f not in term.reads})
        torch.testing.assert_close(TERM_FUNCTIONS[term.name](changed, r), before, msg=term.name)
        if term.reads:  # and it does depend on them
            moved = dataclasses.replace(step, **{f: getattr(other, f) for f in term.reads})
            assert not torch.equal(TERM_FUNCTIONS[term.name](moved, r), before), term.name


def test_weighted_terms_keep_the_registry_order_and_skip_zero_scales():
    r = RewardConfig()
    assert list(weighted_terms(r)) == ["progress", "gate", "time"]
    r.scales.gate = 0.0
    r.scales.entry = 2.0
    r.scales.speed = 0.5
    terms = weighted_terms(r)
    assert list(terms) == ["progress", "time", "speed", "entry"]
    assert [scale for scale, _ in terms.values()] == [15.0, -0.08, 0.5, 2.0]


def test_the_env_logs_each_term_under_its_registry_key():
    cfg = EnvConfig(num_envs=4)
    cfg.randomization.enabled = False
    for name, value in (("speed", 1.0), ("smooth", -0.1), ("crash", -1.0), ("entry", 20.0)):
        setattr(cfg.reward.scales, name, value)
    env = RacingEnv(cfg, total_iterations=10)
    assert list(env.episode_sums) == [t.name for t in REWARD_TERMS]
    assert env._stat_names[:len(REWARD_TERMS)] == [t.log_key for t in REWARD_TERMS]
    assert TERMS["death"].log_key == "Episode_Reward/death"
