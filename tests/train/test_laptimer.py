"""Lap timing of the three protocols on scripted gate-pass sequences."""

from __future__ import annotations

import math
import time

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
    # Lap by lap: 7 intervals each, gate 0 to gate 0.
    assert timer.lap_times()[0].tolist() == pytest.approx([7 * 0.8] * 3)


def test_lap_times_of_uneven_laps_and_an_unfinished_one():
    gates = 3
    timer = LapTimer(2, gates, DT)
    # env 0: gate-0 passes at steps 10, 40, 60, 100 (laps of 30, 20 and 40 steps); env 1 stops after two laps.
    passes = ({10, 20, 30, 40, 50, 55, 60, 80, 90, 100}, {10, 20, 30, 40, 50, 55, 60, 70})
    feed(timer, [([s in passes[0], s in passes[1]], [False, False], [False, False]) for s in range(1, 120)])
    laps = timer.lap_times()
    assert laps[0].tolist() == pytest.approx([30 * DT, 20 * DT, 40 * DT])
    assert float(laps[0].sum()) == pytest.approx(float(timer.flying_times()[0]))
    assert laps[1, :2].tolist() == pytest.approx([30 * DT, 20 * DT]) and math.isnan(float(laps[1, 2]))
    # Splits gate 0->1, 1->2, 2->0 averaged over the laps: (10+10+20)/3, (10+5+10)/3, (10+5+10)/3 steps.
    splits = timer.split_times()
    assert splits[0].tolist() == pytest.approx([40 / 3 * DT, 25 / 3 * DT, 25 / 3 * DT])
    assert float(splits[0].sum()) == pytest.approx(float(laps[0].mean()))
    assert bool(torch.isnan(splits[1]).all())  # env 1 did not complete the three laps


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


def test_trajectory_file_is_byte_identical_for_the_same_flight(tmp_path):
    # re-evaluating a committed policy folder must not modify the tree when nothing flown changed
    import numpy as np

    from racelab.train.evaluate import save_npz_reproducibly

    arrays = {"positions": np.arange(12.0).reshape(2, 2, 3), "pass_steps": np.array([3, -1]), "dt": 0.02}
    save_npz_reproducibly(tmp_path / "a.npz", **arrays)
    time.sleep(2.1)  # zip stamps have a 2-s resolution: a clock stamp would differ now
    save_npz_reproducibly(tmp_path / "b", **arrays)  # numpy's rule: the suffix is added
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()
    loaded = np.load(tmp_path / "a.npz")
    assert sorted(loaded.files) == ["dt", "pass_steps", "positions"]
    np.testing.assert_array_equal(loaded["positions"], arrays["positions"])
    assert float(loaded["dt"]) == 0.02
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temporary left


def test_each_protocol_flies_its_own_dynamics_not_the_runs():
    """Robust draws from table IV's ranges (REFERENCE §7) even for a run that trained on narrower ones or
    without randomisation; flying and race are nominal; the wrong-way training aid is off in all three."""
    from racelab.config import RaceConfig, RandomizationConfig
    from racelab.train.evaluate import protocol_env_config

    run = RaceConfig().env
    run.randomization.enabled = False
    run.randomization.drag_xy.low, run.randomization.drag_xy.high = 0.9, 1.1
    run.randomization.kd_roll_pitch.high = 1.0
    run.termination.wrong_way = True
    table_iv = RandomizationConfig().model_dump()
    assert table_iv["drag_xy"] == {"low": 0.5, "high": 2.0} and table_iv["kd_roll_pitch"] == {"low": 0.7, "high": 1.3}
    robust = protocol_env_config(run, "robust", 1000)
    assert robust.num_envs == 1000 and robust.randomization.model_dump() == table_iv
    for protocol in ("flying", "race"):
        nominal = protocol_env_config(run, protocol, 1)
        assert not nominal.randomization.enabled and not nominal.termination.wrong_way
    assert not robust.termination.wrong_way
    assert run.randomization.drag_xy.low == 0.9 and run.termination.wrong_way  # the run's own left alone
    payload = protocol_env_config(run, "payload", 1000)
    assert payload.randomization.model_dump() == {**table_iv, "mass": {"low": 0.95, "high": 1.05}}
    assert robust.randomization.mass.low == robust.randomization.mass.high == 1.0
    assert not payload.termination.wrong_way


def test_the_payload_protocol_flies_heavier_and_lighter_drones_with_robusts_other_factors():
    """The vehicles payload builds: masses over U(0.95, 1.05) × 0.0282 kg, every table-IV factor equal to
    robust's of the same seed (tests/sim: the motors and the collective command stay nominal)."""
    from racelab.config import RaceConfig
    from racelab.tasks import RacingEnv
    from racelab.train.evaluate import protocol_env_config

    run = RaceConfig().env
    envs = {p: RacingEnv(protocol_env_config(run, p, 400), seed=42, race_starts_only=True)
            for p in ("robust", "payload")}
    robust, payload = (envs[p].sim.params for p in ("robust", "payload"))
    nominal = envs["payload"].sim.vehicle
    factor = payload.mass / nominal.mass
    assert factor.min() >= 0.95 - 1e-6 and factor.max() <= 1.05 + 1e-6
    assert factor.min() < 0.96 and factor.max() > 1.04 and (factor > 1).float().mean() == pytest.approx(0.5, abs=0.1)
    assert torch.allclose(robust.mass, torch.tensor(nominal.mass))
    for name, values in robust.fields().items():
        if name != "inv_mass":
            assert torch.equal(values, payload.fields()[name]), name
    assert torch.equal(envs["robust"].sim.pos, envs["payload"].sim.pos)  # the same race starts


def test_payload_is_a_protocol_wherever_a_protocol_is_named():
    """platform eval, the search's evaluation, the API's and training-time evaluation take the same names."""
    from pydantic import ValidationError

    from racelab.api.models import EvaluationIn
    from racelab.config import TrainConfig
    from racelab.search.study import Evaluation
    from racelab.train.evaluate import DEFAULT_ENVS, PROTOCOLS

    assert PROTOCOLS == ("flying", "race", "robust", "payload") and set(DEFAULT_ENVS) == set(PROTOCOLS)
    for model, key in ((EvaluationIn, "protocol"), (Evaluation, "protocol"), (TrainConfig, "eval_protocol")):
        for protocol in PROTOCOLS:
            assert getattr(model(**{key: protocol}), key) == protocol
        with pytest.raises(ValidationError, match="payload"):  # the error lists the allowed names
            model(**{key: "sprint"})
