"""Reward programs plugged into the racing task: same rewards as the built-in terms, checks before training."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch

from racelab.config import EnvConfig
from racelab.tasks import RacingEnv
from racelab.tasks.reward_check import RewardCodeError

BUILTIN_AS_PROGRAM = '''"""The seed's reward written as a program (table I weights)."""


def reward_terms(s):
    prog = torch.clamp(s.progress_delta, -1.0, 1.0)
    prog = torch.where(s.tight_pair, prog.clamp(min=0.0), prog)
    prog = torch.where(s.passed, torch.zeros_like(prog), prog)
    return {"progress": 15.0 * prog, "gate": 55.0 * s.passed.float(), "time": -0.08 * torch.ones_like(s.speed)}
'''


def make_env(code: str | None, n: int = 8, seed: int = 3) -> RacingEnv:
    cfg = EnvConfig(num_envs=n)
    cfg.reward.code = code
    return RacingEnv(cfg, total_iterations=100, seed=seed)


def test_a_program_of_the_builtin_terms_gives_the_same_rewards():
    builtin, program = make_env(None), make_env(BUILTIN_AS_PROGRAM)
    torch.manual_seed(0)
    for _ in range(60):
        a = torch.rand(8, 4) * 2 - 1
        _, r1, d1, e1 = builtin.step(a)
        _, r2, d2, e2 = program.step(a)
        torch.testing.assert_close(r1, r2)
        assert torch.equal(d1, d2)
    assert set(program.episode_sums) == {"progress", "gate", "time", "death"}


def test_state_fields_reach_the_program():
    code = ('def reward_terms(s):\n'
            '    to_gate = s.gate_pos - s.pos\n'
            '    align = (s.lin_vel * to_gate).sum(dim=1) / (to_gate.norm(dim=1) + 1e-6)\n'
            '    up = 1.0 - 2.0 * (s.quat[:, 1] ** 2 + s.quat[:, 2] ** 2)\n'
            '    return {"align": 0.1 * align, "upright": 0.01 * up + 0.0 * s.gate_local[:, 0] * s.dt,\n'
            '            "nxt": 0.0 * s.next_gate_pos[:, 0] + 0.0 * s.gate_normal[:, 0] + 0.0 * s.ang_vel[:, 0]'
            ' + 0.0 * s.actions[:, 0]}\n')
    env = make_env(code)
    _, reward, _, _ = env.step(torch.zeros(8, 4))
    assert torch.isfinite(reward).all()
    assert set(env.episode_sums) == {"align", "upright", "nxt", "death"}


def test_a_non_finite_program_is_rejected_before_training():
    code = 'def reward_terms(s):\n    return {"bad": torch.log(s.speed * 0.0 - 1.0)}\n'
    with pytest.raises(RewardCodeError, match="'bad' is not finite"):
        make_env(code)


def test_a_hostile_program_is_rejected_with_its_line():
    with pytest.raises(RewardCodeError, match="line 2: imports are not allowed"):
        make_env('def reward_terms(s):\n    import os\n    return {}\n')


@pytest.mark.parametrize(("body", "why"), [
    ('{"x": s.pos}', "shape"), ('(1, 2)', "non-empty dict"), ('{"death": s.speed}', "reserved"),
    ('{"x": s.speed.sum(dim=0, keepdim=True)[None]}', "shape"),
])
def test_bad_return_values_are_explained(body, why):
    with pytest.raises(RewardCodeError, match=why):
        make_env(f"def reward_terms(s):\n    return {body}\n")


def test_a_term_name_that_is_no_string_is_named_by_its_type_not_printed():
    """A tuple of 2200 position tensors as a key: printed, its reason would be 27 MB of tensors."""
    key = "(" + ", ".join(["s.pos"] * 2200) + ",)"
    with pytest.raises(RewardCodeError) as info:
        make_env(f"def reward_terms(s):\n    return {{{key}: s.speed}}\n")
    assert str(info.value) == "term name of type tuple: use a Python identifier of at most 32 characters"


def test_the_start_check_sees_the_real_start_states():
    """Gate-frame positions and speeds of the start states reach the check (not zero-filled buffers)."""
    env = make_env('def reward_terms(s):\n    return {"inv": 0.001 / s.gate_local[:, 0]}\n')
    assert set(env.episode_sums) == {"inv", "death"}


def test_term_order_may_change_between_steps_names_may_not():
    code = ('def reward_terms(s):\n'
            '    a = {"x": s.speed * 0.0 + 1.0, "y": s.speed * 0.0 + 2.0}\n'
            '    b = {"y": s.speed * 0.0 + 2.0, "x": s.speed * 0.0 + 1.0}\n'
            '    return a if s.progress_delta.abs().sum() > 0.0 else b\n')  # b at the start check, a after a step
    env = make_env(code)
    assert list(env.episode_sums) == ["y", "x", "death"]
    _, _, dones, _ = env.step(torch.zeros(8, 4))
    alive = ~dones
    assert torch.all(env.episode_sums["x"][alive] == 1.0) and torch.all(env.episode_sums["y"][alive] == 2.0)


def test_all_builtin_scales_zero_gives_zero_reward():
    cfg = EnvConfig(num_envs=4)
    cfg.reward.scales.gate = cfg.reward.scales.progress = cfg.reward.scales.time = 0.0
    env = RacingEnv(cfg, total_iterations=100)
    _, reward, dones, _ = env.step(torch.zeros(4, 4))
    assert torch.all(reward[~dones] == 0.0)


def test_a_program_fails_after_its_calls_run_over_the_limit_so_many_times_in_a_row():
    """One slow call is the machine's hiccup: only `SLOW_CALLS` in a row fail the program."""
    import time

    from racelab.tasks.reward_guard import RewardLimitError
    from racelab.tasks.reward_program import SLOW_CALLS, RewardProgram

    pauses = iter([0.03, 0.03, 0.0, *[0.03] * SLOW_CALLS])

    def terms(s):
        time.sleep(next(pauses))
        return {"x": s.speed}

    program = RewardProgram(terms, frozenset({"speed"}))
    program.time_limit_s = 0.02
    state = SimpleNamespace(speed=torch.zeros(4))
    for _ in range(2 + 1 + SLOW_CALLS - 1):
        program(state)
    with pytest.raises(RewardLimitError, match=f"too slow in training: {SLOW_CALLS} calls in a row over 20 ms"):
        program(state)


def test_in_training_each_call_is_held_to_the_seed_rewards_time_times_the_check_s_factor():
    from racelab.tasks.reward_guard import RewardLimitError
    from racelab.tasks.reward_program import MIN_CALL_LIMIT_S, SLOW_CALLS

    env = make_env(BUILTIN_AS_PROGRAM)
    assert env.reward_program.time_limit_s >= MIN_CALL_LIMIT_S  # set on the start states
    assert make_env(None).reward_program is None
    env.reward_program.time_limit_s = 1e-9  # every call over it
    actions = torch.zeros(8, 4)
    for _ in range(SLOW_CALLS - 1):
        env.step(actions)
    with pytest.raises(RewardCodeError, match="too slow in training"):
        env.step(actions)
    assert issubclass(RewardLimitError, RewardCodeError)


def test_a_population_member_whose_program_is_too_slow_fails_alone():
    from racelab.tasks.reward_program import SLOW_CALLS
    from tests.train.population.conftest import beside_a_good_member

    _, pop, step = beside_a_good_member(**{"env.reward.code": BUILTIN_AS_PROGRAM})
    assert pop.member_programs[0] is None and pop.member_programs[1].time_limit_s is not None
    pop.member_programs[1].time_limit_s = 1e-9
    for k in range(SLOW_CALLS):
        rew = step()
        assert (1 in pop.member_errors) is (k == SLOW_CALLS - 1)
    assert torch.isnan(rew).all()
    assert pop.member_errors[1].startswith("reward program: reward_terms raised RewardLimitError: too slow in training")
