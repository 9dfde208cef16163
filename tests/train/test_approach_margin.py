"""The approach-side margin of gate passes: hand-worked sequences, the task kernel's own pass test, and a
committed policy's evaluation against its recorded trajectory."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from racelab.config import EnvConfig
from racelab.sim.track import load_track
from racelab.tasks import RacingEnv
from racelab.train.approach_margin import ApproachMargins
from racelab.train.evaluate import evaluate

POLICIES = Path(__file__).resolve().parents[2] / "experiments" / "policies"


def test_the_margin_is_the_peak_of_the_run_above_the_threshold_before_the_pass():
    m = ApproachMargins(2, 3, 0.1)
    # env 0: swings back through gate 1 (x from −0.3 up to 0.112 m, then down through 0.1: 12 mm, not the
    # 8 mm of the step before the pass), then approaches gate 2 from 1.5 m;
    # env 1: passes gate 1 from 0.9 m, approaches gate 2 from 2.4 m, drops to 0.05 m outside the opening
    # (no pass), comes back to 0.3 m and passes: only the last run above the threshold counts (0.2 m).
    steps = [
        ([1, 1], [-0.3, 0.9], [False, False]),
        ([1, 1], [0.05, 0.15], [False, True]),
        ([1, 2], [0.112, 2.4], [False, False]),
        ([1, 2], [0.108, 0.05], [True, False]),
        ([2, 2], [1.5, 0.3], [False, False]),
        ([2, 2], [0.4, 0.2], [True, True]),
    ]
    for target, x, passed in steps:
        m.observe(torch.tensor(target), torch.tensor(x))
        m.record(torch.tensor(passed))
    assert m.per_gate() == pytest.approx([None, 0.012, 0.2], abs=1e-6)
    assert m.passes.tolist() == [0, 2, 2]


def test_a_pass_not_counted_leaves_no_margin():
    m = ApproachMargins(1, 2, 0.1)
    m.observe(torch.tensor([0]), torch.tensor([0.104]))
    m.record(torch.tensor([False]))  # a pass the caller does not count (a later episode)
    assert m.per_gate() == [None, None]


def _place(env: RacingEnv, gate_x: float, speed: float = 0.0) -> None:
    """Env 0 in front of gate 0 at gate-frame x = `gate_x`, on its axis, flying along −n at `speed`, the
    task's state (target, x(t−1)) written as a reset would.
    """
    n = env.gate_normals[0]
    env.sim.set_state([0], pos=env.gate_pos[0] + gate_x * n, lin_vel=-speed * n,
                      motor_speeds=torch.full((4,), env.sim.hover_motor_speed()))
    env.target[0] = 0
    env.prev_gate_x[0] = env._gate_frame(env.sim.pos[:1], env.target[:1])[0, 0]
    env.episode_length_buf[0] = 200
    env.steps_since_reset[0] = 200


def test_the_kernels_pass_test_and_the_margin_agree_on_a_swing_back_through_a_gate():
    """A drone that reaches x = 0.098 m and turns into the gate does not pass it; one that reaches 0.112 m
    passes it with a margin of 12 mm."""
    cfg = EnvConfig(num_envs=1)
    cfg.randomization.enabled = False
    env = RacingEnv(cfg, race_starts_only=True)
    m = ApproachMargins(1, env.num_gates, 0.1)
    hover = torch.tensor([[env.sim.vehicle.hover_action(), 0.0, 0.0, 0.0]])
    fired = []
    for gate_x, speed in [(-0.3, 0.0), (0.05, 0.0), (0.098, 0.0), (0.097, 2.5),  # short of the threshold
                          (-0.2, 0.0), (0.112, 0.0), (0.108, 2.5)]:  # beyond it by 12 mm
        _place(env, gate_x, speed)
        m.observe(env.target, env.prev_gate_x)
        _, _, _, extras = env.step(hover)
        m.record(extras["gate_passed"])
        fired.append(bool(extras["gate_passed"][0]))
    assert fired == [False, False, False, False, False, False, True]
    assert int(env.target[0]) == 1
    margins = m.per_gate()
    assert len(margins) == env.num_gates == 7
    assert margins[0] == pytest.approx(0.012, abs=1e-6) and margins[1:] == [None] * 6


def _margins_from_trajectory(path: Path, num_gates: int) -> list[float | None]:
    """The same margins recomputed in float64 from a trajectory file of `platform eval` (positions after
    every step, the steps of the passes)."""
    data = np.load(path)
    track = load_track(str(data["track"]))
    positions, pass_steps = data["positions"], data["pass_steps"]
    best: list[float | None] = [None] * num_gates
    for env in range(pass_steps.shape[0]):
        previous = 0
        for k, step in enumerate(pass_steps[env]):
            if step < 0:
                break
            gate = k % num_gates  # race starts target gate 0
            x = track.to_gate_frame(gate, positions[previous:step, env])[:, 0]  # x(t−1) of steps previous+1..step
            run = len(x) - np.argmin(x[::-1] > 0.1) if not (x > 0.1).all() else 0
            margin = float(x[run:].max()) - 0.1
            best[gate] = margin if best[gate] is None else min(best[gate], margin)
            previous = step
    return best


@pytest.mark.parametrize("protocol", ["flying", "payload"])
def test_a_committed_policys_margins_match_its_recorded_flight(tmp_path, protocol):
    npz = tmp_path / "eval.npz"
    n = 1 if protocol == "flying" else 3
    result = evaluate(POLICIES / "powerloop", protocol=protocol, num_envs=n, trajectory_path=npz)
    assert result.randomized_dynamics == (protocol == "payload")
    assert len(result.approach_margin_m) == 7
    if protocol == "flying":  # the seed configuration's policy flies its three laps: every gate passed
        assert None not in result.approach_margin_m
    assert result.approach_margin_m == pytest.approx(_margins_from_trajectory(npz, 7), abs=2e-5)
