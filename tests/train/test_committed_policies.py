"""Every committed policy still flies the lap time its eval.json records (flying protocol, CPU).

The policies are the results of issue 3; a change to the simulator, the task or the evaluation that
moves their lap times must show up here, not in a user's `platform eval`.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from racelab.train.evaluate import evaluate

POLICIES = Path(__file__).resolve().parents[2] / "experiments" / "policies"
DIRS = sorted(d for d in POLICIES.iterdir() if (d / "policy.pt").is_file() and (d / "eval.json").is_file())


def test_the_policies_are_there():
    expected = {"powerloop", "powerloop-kl02", "powerloop-kl02p25", "powerloop-kl03ft8k", "powerloop-long"}
    assert {d.name for d in DIRS} >= expected


@pytest.mark.parametrize("policy_dir", DIRS, ids=[d.name for d in DIRS])
def test_flying_lap_time_matches_eval_json(policy_dir: Path):
    recorded = json.loads((policy_dir / "eval.json").read_text())["flying"]
    result = evaluate(policy_dir, protocol="flying", device="cpu")
    # Lap times are whole policy steps (20 ms); GPU- and CPU-made records agree to the step.
    assert result.three_lap_time_s == pytest.approx(recorded["three_lap_time_s"], abs=1e-4)
    assert result.gates_passed_mean == recorded["gates_passed_mean"]
