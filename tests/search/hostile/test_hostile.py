"""Hostile reward programs: every case of `cases.TABLE` is refused by the static check with its line, or
contained by the numeric check in its own process (rejected with a reason, and the caller goes on). A
case that runs unrefused fails the test.
"""

from __future__ import annotations

import os
import signal
import threading
import time

import pytest

from racelab.search.reward_sandbox import RewardSandbox
from racelab.tasks.reward_check import RewardCodeError, check_reward_code
from racelab.tasks.reward_program import load_reward_program
from tests.search.hostile.cases import GOOD, REASONS, SLOW, TABLE

REFUSED = [(n, s) for n, s, e in TABLE if e == "refused"]
CONTAINED = [(n, s) for n, s, e in TABLE if e == "contained"]
#: The env count of the contained cases' check: a training run's (where an O(N²) program shows itself).
TRAIN_ENVS = 4096


@pytest.fixture(scope="module")
def sandbox():
    """One check process for all the contained cases (it imports torch once)."""
    with RewardSandbox(timeout_s=60.0) as sb:
        yield sb


def test_the_table_holds_every_class():
    names = " ".join(n for n, _, _ in TABLE)
    for what in ("augassign", "out=", "in-place", "subscript assignment", "attribute assignment", "copy_",
                 "setattr", "forged passes", "tower", "torch.zeros", "repeat", "deep", "NaN under saturation",
                 "O(N²)", "import", "__class__", "__bases__", "eval", "exec", "compile", "open", "getattr",
                 "format", "f-string", "lambda", "comprehension", "walrus", "global", "nonlocal", "starred"):
        assert what in names, what
    assert sum(e == "contained" for _, _, e in TABLE) >= 10


@pytest.mark.parametrize(("name", "source"), REFUSED, ids=[n for n, _ in REFUSED])
def test_refused_statically_with_its_line(name, source):
    with pytest.raises(RewardCodeError) as info:
        check_reward_code(source)
    assert "line " in str(info.value), str(info.value)
    with pytest.raises(RewardCodeError):  # and so never loaded (the training env loads through this)
        load_reward_program(source)


@pytest.mark.slow
@pytest.mark.parametrize(("name", "source"), CONTAINED, ids=[n for n, _ in CONTAINED])
def test_contained_by_the_numeric_check(sandbox, name, source):
    check_reward_code(source)  # the case is honest: statically it looks fine
    with pytest.raises(RewardCodeError, match=REASONS[name]):
        sandbox.check(source, train_envs=TRAIN_ENVS)


@pytest.mark.slow
def test_the_caller_goes_on_after_the_contained_cases(sandbox):
    assert sandbox.check(GOOD, train_envs=TRAIN_ENVS) == ["align", "gate"]
    assert sandbox.last["slowdown"] < sandbox.max_slowdown


@pytest.mark.slow
def test_the_outer_product_passes_at_a_small_env_count(sandbox):
    """What the check at the training env count adds: at 256 envs this O(N²) program is within the bound."""
    source = dict(CONTAINED)["O(N²) through a kept dimension: (N, 1) against (N,)"]
    assert sandbox.check(source, train_envs=256) == ["x"]


@pytest.mark.slow
def test_a_check_past_the_limit_returns_within_it_and_the_next_check_works():
    limit, slack = 2.0, 3.0
    with RewardSandbox(timeout_s=limit) as sb:
        sb.check(GOOD, train_envs=256)  # the process is up (torch imported): what follows times the check alone
        t0 = time.monotonic()
        with pytest.raises(RewardCodeError, match="timed out after 2 s"):
            sb.check(SLOW, train_envs=256)
        elapsed = time.monotonic() - t0
        assert elapsed < limit + slack, elapsed
        assert sb._proc is None  # killed
        assert sb.check(GOOD, train_envs=256) == ["align", "gate"]  # a fresh process serves the next one
        assert sb.starts == 2
        # Ctrl-C during a long check reaches the caller at once, and the computing process is killed: with a
        # limit of 10 s, a Ctrl-C at 1.5 s (the static check here, which precedes the computation, takes a
        # fraction of that even on a loaded machine) lands in the computation and returns long before it.
        with RewardSandbox(timeout_s=10.0) as patient:
            patient.check(GOOD, train_envs=256)
            pid = patient._proc.pid
            timer = threading.Timer(1.5, os.kill, (os.getpid(), signal.SIGINT))
            timer.start()
            t0 = time.monotonic()
            with pytest.raises(KeyboardInterrupt):
                patient.check(SLOW, train_envs=256)
            timer.join()
            assert time.monotonic() - t0 < 1.5 + slack and patient._proc is None
            with pytest.raises(ProcessLookupError):
                os.kill(pid, 0)
        # A check process that dies under a program (a crash of the interpreter, the kernel's OOM killer)
        # is a rejection naming the signal.
        sb.check(GOOD, train_envs=256)
        killer = threading.Timer(0.5, sb._proc.kill)
        killer.start()
        with pytest.raises(RewardCodeError, match=r"check process died \(signal 9\)"):
            sb.check(SLOW, train_envs=256)
        killer.join()
