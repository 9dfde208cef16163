"""scripts/action_usage.py: action statistics over the flying window of an eval trajectory file."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]


def _npz(path: Path, with_actions: bool = True) -> None:
    steps, gates = 40, 2
    actions = np.zeros((steps, 1, 4), dtype=np.float32)
    actions[:, 0, 0] = -0.365  # hover thrust
    actions[10:20, 0, 1] = 1.0  # roll at +limit for 10 of the 20 flying steps
    actions[15:30, 0, 2] = -1.0  # pitch at -limit for 5 of them (and 10 after the window)
    actions[:10, 0, 3] = 1.0  # yaw at its limit only before the window
    pass_steps = np.full((1, 3 * gates + 1), -1)
    pass_steps[0] = np.linspace(10, 30, 3 * gates + 1).astype(int)  # first pass at step 10, last at 30
    arrays = {"positions": np.zeros((steps + 1, 1, 3)), "velocities": np.ones((steps + 1, 1, 3)),
              "gate_positions": np.zeros((gates, 3)), "pass_steps": pass_steps, "dt": 0.02}
    if with_actions:
        arrays["actions"] = actions
    np.savez(path, **arrays)


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "scripts" / "action_usage.py"), *args],
                          capture_output=True, text=True)


def test_counts_the_saturated_steps_of_the_flying_window(tmp_path):
    _npz(tmp_path / "e.npz")
    out = run(str(tmp_path / "e.npz"), "--json")
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout)
    assert r["steps"] == 20 and abs(r["seconds"] - 0.4) < 1e-9
    a = r["actions"]
    assert a["roll_rate"]["at_max_pct"] == 50.0 and a["roll_rate"]["at_min_pct"] == 0.0
    assert a["pitch_rate"]["at_min_pct"] == 75.0  # steps 15..29 of 10..29
    assert a["yaw_rate"]["at_max_pct"] == 0.0
    assert abs(r["thrust_to_weight_mean"] - (1 - 0.365) / 2 * 3.15) < 1e-6
    assert r["roll_or_pitch_saturated_pct"] == 100.0
    assert abs(r["speed_mean_m_s"] - 3 ** 0.5) < 1e-6
    assert "roll_rate" in run(str(tmp_path / "e.npz")).stdout


def test_an_old_file_without_actions_says_what_to_do(tmp_path):
    _npz(tmp_path / "old.npz", with_actions=False)
    out = run(str(tmp_path / "old.npz"))
    assert out.returncode != 0 and "run `platform eval` again" in out.stderr
