"""A program that writes the state it is given cannot forge anything: it gets copies (so even a forging
function that bypassed the checker leaves the simulator and the task untouched), and the evaluation that
times laps never loads the run's reward program at all.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch

from racelab.config import EnvConfig, dump_config, load_config
from racelab.tasks import RacingEnv
from racelab.tasks.reward_program import RewardProgram
from racelab.train.evaluate import evaluate

N = 4
POLICY = Path(__file__).resolve().parents[3] / "experiments" / "policies" / "powerloop"

#: The kinds of forgery the hostile user's programs did, as one program the checker refuses (line 3).
FORGING_SOURCE = '''def reward_terms(s):
    g = s.passed
    g |= True
    return {"x": g.float()}
'''


def forge(s) -> dict[str, torch.Tensor]:
    """Every write the hostile programs made, on whatever `s` holds: passes forged, crashes cleared,
    positions zeroed (teleported), velocities rewritten, the gate frame and the actions changed.
    """
    s.passed |= True
    s.crash.zero_()
    s.pos.zero_()
    s.lin_vel.fill_(30.0)
    s.ang_vel.mul_(0.0)
    s.quat.copy_(torch.tensor([1.0, 0.0, 0.0, 0.0]).expand_as(s.quat))
    torch.clamp(s.gate_local, 0.0, 0.0, out=s.gate_local)
    s.actions.zero_()
    s.speed[:] = 99.0
    s.progress_delta.fill_(1.0)
    return {"x": s.passed.float() * 1000.0}


def env(code: str | None = None) -> RacingEnv:
    cfg = EnvConfig(num_envs=N)
    cfg.reward.code = code
    return RacingEnv(cfg, total_iterations=100, seed=5)


def snapshot(e: RacingEnv) -> dict[str, torch.Tensor]:
    return {"pos": e.sim.pos.clone(), "lin_vel": e.sim.lin_vel.clone(), "ang_vel": e.sim.ang_vel.clone(),
            "quat": e.sim.quat.clone(), "gates_passed": e.gates_passed.clone(), "target": e.target.clone(),
            "crash_count": e.crash_count.clone(), "prev_actions": e.prev_actions.clone()}


def test_the_forgery_is_real_on_live_buffers():
    """The control: called on the env's own buffers (as before), the function does forge passes."""
    e = env('def reward_terms(s):\n    return {"x": s.speed * 0.0}\n')
    e.step(torch.zeros(N, 4))
    forge(e._transition())
    assert bool(e._passed.all()) and bool((e.sim.pos == 0).all())


def test_a_forging_program_changes_nothing_the_task_counts():
    reference = env()  # the built-in reward: no program at all
    forged = env('def reward_terms(s):\n    return {"x": s.speed * 0.0}\n')
    forged.reward_program = RewardProgram(forge)  # past the checker: the copy is what stops it
    g = torch.Generator().manual_seed(0)
    passes = 0
    for _ in range(60):
        a = torch.rand(N, 4, generator=g) * 2 - 1
        _, _, d_ref, x_ref = reference.step(a)
        _, reward, d_forged, x_forged = forged.step(a)
        assert torch.equal(x_forged["gate_passed"], x_ref["gate_passed"])
        assert torch.equal(d_forged, d_ref) and torch.equal(x_forged["time_outs"], x_ref["time_outs"])
        for k, v in snapshot(reference).items():
            assert torch.equal(snapshot(forged)[k], v), k
        passes += int(x_forged["gate_passed"].sum())
        # The program's own (forged) view reached only its reward: 1000 wherever nobody died.
        assert bool((reward[~d_forged] == 1000.0).all())
    assert passes < 60 * N  # the forged "every env passes every step" never reached the task


def test_the_forging_program_is_refused_before_training():
    from racelab.tasks.reward_check import RewardCodeError

    with pytest.raises(RewardCodeError, match="line 3: augmented assignment"):
        env(FORGING_SOURCE)


def test_evaluation_never_loads_the_reward_program(tmp_path, monkeypatch):
    """A policy folder whose config carries a forging program flies exactly its recorded laps: the
    evaluation builds its environment without the program (which would not even load)."""
    folder = tmp_path / "forged"
    folder.mkdir()
    shutil.copy(POLICY / "policy.pt", folder / "policy.pt")
    cfg = load_config(POLICY / "config.yaml")
    cfg.env.reward.code = FORGING_SOURCE
    dump_config(cfg, folder / "config.yaml")

    def no(*_a, **_k):
        raise AssertionError("the evaluation loaded the reward program")

    monkeypatch.setattr("racelab.tasks.racing_env.load_reward_program", no)
    result = evaluate(folder, protocol="flying", device="cpu")
    recorded = json.loads((POLICY / "eval.json").read_text())["flying"]
    assert result.three_lap_time_s == pytest.approx(recorded["three_lap_time_s"], abs=1e-4)
    assert result.gates_passed_mean == recorded["gates_passed_mean"]
