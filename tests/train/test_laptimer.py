"""Lap timing of the three protocols on scripted gate-pass sequences."""

from __future__ import annotations

import math

import pytest
import torch

from racelab.train.evaluate import LapTimer

DT = 0.02


def feed(timer: LapTimer, events: list[tuple[list[bool], list[bool], list[bool]]]) -> None:
    for passed, died, done in events:
        timer.update(torch.tensor(passed), torch.tensor(died), torch.tensor(done))


def scripted(num_gates: int, first_pass_step: int, step_per_gate: int, passes: int, total_steps: int):
    """One env passing a gate at first_pass_step, then every step_per_gate steps, `passes` times."""
    steps = {first_pass_step + k * step_per_gate for k in range(passes)}
    return [([s in steps], [False], [False]) for s in range(1, total_steps + 1)]


def test_flying_and_race_times_of_a_scripted_flight():
    gates = 7
    timer = LapTimer(1, gates, DT)
    # Gate 0 first passed at step 50 (1.0 s), then a gate every 40 steps (0.8 s).
    feed(timer, scripted(gates, 50, 40, 3 * gates + 1, 1000))
    # Three flying laps: from pass 1 to pass 22 = 21 intervals of 0.8 s.
    assert float(timer.flying_times()[0]) == pytest.approx(21 * 0.8)
    # Race from the start: the 21st pass at step 50 + 20·40 = 850.
    assert float(timer.race_times()[0]) == pytest.approx(850 * DT)


def test_incomplete_laps_are_nan_and_later_episodes_are_ignored():
    gates = 7
    timer = LapTimer(2, gates, DT)
    events = []
    for s in range(1, 400):
        p = s % 10 == 0  # env 0 passes a gate every 10 steps
        done = s == 100  # env 1 dies at step 100, then its next episode would pass gates
        events.append(([p, p], [False, done], [False, done]))
    feed(timer, events)
    flying = timer.flying_times()
    assert float(flying[0]) == pytest.approx(21 * 10 * DT)
    assert math.isnan(float(flying[1]))
    assert int(timer.count[1]) == 10 and bool(timer.died[1]) and int(timer.end_step[1]) == 100


def test_a_time_out_is_not_a_death():
    timer = LapTimer(1, 3, DT)
    feed(timer, [([False], [False], [s == 5]) for s in range(1, 8)])
    assert not bool(timer.died[0]) and not bool(timer.active[0])
