"""Hostile candidates in a reward-code search: each is a failed run with its reason, and the search goes on
to queue the next (parser bombs, an exponent tower, an integer squared without end, a program past the check's
time limit).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import pytest

from racelab.runs import RunStore
from racelab.search.code_search import CodePreset, CodeSearch, load_candidates, load_code_study
from racelab.search.reward_sandbox import default_sandbox
from racelab.search.study import Evaluation
from tests.search.hostile.proposer import MODULES

#: Every test here starts processes: run processes and the reward-check process.
pytestmark = pytest.mark.slow

PROPOSER = Path(__file__).with_name("proposer.py")
TIMEOUT_S = 1.0


@pytest.fixture
def short_timeout(monkeypatch):
    monkeypatch.setattr(default_sandbox(), "timeout_s", TIMEOUT_S)


def test_rejected_and_timed_out_candidates_are_failed_runs_and_the_search_goes_on(tmp_path, short_timeout):
    spec, _ = load_code_study("reward_code")
    spec.presets["tiny"] = CodePreset(evaluation=Evaluation(num_envs=2), overrides={"env.num_envs": 4})
    store = RunStore(f"sqlite:///{tmp_path / 'db.sqlite'}")
    search = CodeSearch(spec, store=store, preset="tiny", rounds=1, samples=len(MODULES) + 1,
                        proposer=f"{sys.executable} {PROPOSER}", embedded_worker=False)
    t0 = time.monotonic()
    search.queue_round(1, {})
    assert time.monotonic() - t0 < 120  # startups of the check process and one timeout, not a hang
    c = load_candidates(store, spec.name)
    assert sorted(c) == [(1, k) for k in range(len(MODULES) + 1)]
    assert c[(1, 0)].run.status == "queued"  # the initial program
    reasons = {1: "the parser gave up (MemoryError", 2: "the parser gave up (RecursionError",
               3: "line 2: exponents are limited", 4: "line 3: augmented assignment",
               5: "line 4: integer arithmetic", 6: f"numeric check timed out after {TIMEOUT_S:g} s",
               7: "'x' is not finite"}
    for k, reason in reasons.items():
        run = c[(1, k)].run
        assert run.status == "failed" and reason in run.error, (k, run.error)
        assert not run.config["env"]["reward"]["code"] and run.origin["code"]  # kept for the record, never run
    last = c[(1, len(MODULES))].run
    assert last.status == "queued", last.error  # the legitimate one after them all
    assert last.config["env"]["reward"]["code"] == MODULES[-1]
