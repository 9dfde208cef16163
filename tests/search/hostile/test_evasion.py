"""Programs that pass the numeric check and take another path in training. The check runs a program on probe
states, and a program can tell those from a track's: the probes' target gates are all different, while on a
track environments share their target gate (all of them at the start). Behind such a test, or behind one on
the drones' motion, a program squares an integer without end, builds an outer product over the environments
or repeats a tuple: the run-time bounds of every loaded program (racelab.tasks.reward_guard) hold on any
state, so in training it fails its own run, or its member of a population, with the reason at once, instead
of hanging the process or taking its memory.
"""

from __future__ import annotations

import re
import subprocess
import sys
import textwrap

import pytest
import torch

from racelab.config import EnvConfig
from racelab.search.reward_sandbox import RewardSandbox, probe_states
from racelab.tasks import RacingEnv
from racelab.tasks.reward_check import RewardCodeError
from racelab.tasks.reward_program import evaluate_program, load_reward_program
from tests.train.population.conftest import beside_a_good_member, tiny_member


def behind(test: str, *payload: str) -> str:
    """A program whose one term is 0, running `payload` where `test` holds."""
    return ("def reward_terms(s):\n    x = s.speed * 0.0\n" + f"    if {test}:\n"
            + "".join(f"        {line}\n" for line in payload) + '    return {"x": x}\n')


#: More than 2 environments share their target gate: never on a probe batch, always at a track's start.
ON_A_TRACK = "float((s.gate_pos == s.gate_pos[0:1]).float().sum()) > 6.0"
#: The drones move: never at the start states a population checks, soon once it steps.
MOVING = "float(s.speed.sum()) > 1e-3"

PAYLOADS = {  # name: (payload, the reason training fails with)
    "integer squared without end": (["n = 10 ** 16", *(["n = n * n"] * 40)],
                                    "line 6: integer arithmetic `\\*` would yield about 214 bits"),
    "outer product over the environments": (
        ["a = s.speed.unsqueeze(1) * s.speed", "b = a.unsqueeze(2).unsqueeze(3) * a",
         "c = b.unsqueeze(4) * s.pos", "x = x + c.sum(dim=4).sum(dim=3).sum(dim=2).sum(dim=1)"],
        r"line 6: `\*` of shapes \(16, 16, 16, 16, 1\), \(16, 3\) would yield up to 196608 elements"),
    "tuple repeated": (["t = ((0.0,),)[0]", "u = t * 100000000"], "line 5: `\\*` of a tuple"),
}


def track_env(code: str, num_envs: int = 16) -> RacingEnv:
    cfg = EnvConfig(num_envs=num_envs)
    cfg.reward.code = code
    return RacingEnv(cfg, total_iterations=10, seed=0)


@pytest.mark.slow
def test_the_numeric_check_cannot_see_them():
    """The case is honest: every such program passes the numeric check at the training env count."""
    with RewardSandbox(timeout_s=60.0) as sb:
        for payload, _ in PAYLOADS.values():
            assert sb.check(behind(ON_A_TRACK, *payload), train_envs=4096) == ["x"]


@pytest.mark.parametrize("name", [n for n in PAYLOADS if n != "integer squared without end"])
def test_on_a_track_the_run_fails_with_the_reason(name):
    payload, reason = PAYLOADS[name]
    with pytest.raises(RewardCodeError, match=reason):
        track_env(behind(ON_A_TRACK, *payload))  # its start check runs the program on the start states


@pytest.mark.slow
def test_on_a_track_the_integer_fails_the_run_instead_of_hanging_it():
    """In a process of its own, so that a program that hangs fails the test instead of stalling the suite."""
    payload, reason = PAYLOADS["integer squared without end"]
    script = textwrap.dedent(f"""
        from racelab.tasks.reward_check import RewardCodeError
        from tests.search.hostile.test_evasion import behind, track_env, ON_A_TRACK
        try:
            track_env(behind(ON_A_TRACK, *{payload!r}))
        except RewardCodeError as exc:
            print(exc)
    """)
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert reason.replace("\\", "") in done.stdout, done.stdout


@pytest.mark.parametrize("name", [n for n in PAYLOADS if n != "integer squared without end"])
def test_the_bounds_hold_on_any_state_at_the_training_env_count(name):
    """The training path (the program as loaded, on a state): nothing runs past a bound at 4096 envs either."""
    payload, _ = PAYLOADS[name]
    s = probe_states(4096)
    s.gate_pos = s.gate_pos[0:1].expand_as(s.gate_pos)  # a track's: every environment before one gate
    program = load_reward_program(behind(ON_A_TRACK, *payload))
    with pytest.raises(RewardCodeError, match="RewardLimitError: line [0-9]+: "):
        evaluate_program(program, s)
    assert evaluate_program(program, probe_states(4096))["x"].shape == (4096,)  # the probes' path


@pytest.mark.parametrize("name", [n for n in PAYLOADS if n != "integer squared without end"])
def test_once_the_drones_move_a_member_fails_alone_with_the_reason(name):
    payload, reason = PAYLOADS[name]
    _, pop, step = beside_a_good_member(**{"env.reward.code": behind(MOVING, *payload)})
    assert torch.isnan(step()).any()
    assert list(pop.member_errors) == [1]
    assert pop.member_errors[1].startswith("reward program: reward_terms raised RewardLimitError: ")
    assert re.search(reason, pop.member_errors[1]), pop.member_errors[1]


def test_a_program_that_fails_on_a_populations_start_states_fails_its_member_alone(tmp_path, one_thread):
    """It passed the numeric check; on a track's start states its term is not finite: its member fails with
    the reason and the others train, as in training (a search's round goes on, not just its one candidate)."""
    from racelab.train.population import train_population

    bad = behind(ON_A_TRACK, "x = x / 0.0")
    members = [tiny_member("a", 0), tiny_member("bad", 1, **{"env.reward.code": bad})]
    failures = []
    summaries = train_population(members, [tmp_path / "a", tmp_path / "bad"], log=lambda _line: None,
                                 on_failure=lambda k, error: failures.append((k, error)))
    assert "error" not in summaries[0] and (tmp_path / "a" / "model_2.pt").is_file()
    reason = "reward program, on the start states: term 'x' is not finite in 16 of 16 states"
    assert summaries[1]["error"] == reason and failures == [(1, reason)]
