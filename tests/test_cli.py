"""The `platform` command end to end, as a user runs it."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

#: Every test here starts processes: the `platform` command, in a process of its own.
pytestmark = pytest.mark.slow


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "racelab.cli", *args], capture_output=True, text=True, timeout=300
    )


def test_bench_sim_json():
    out = run_cli("bench", "sim", "--envs", "16", "--steps", "5", "--json")
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    for key in ("device", "num_envs", "policy_steps_per_s", "substeps_per_s", "baseline_substeps_per_s"):
        assert key in result
    assert result["num_envs"] == 16 and result["device"] == "cpu"
    assert result["substeps_per_s"] == 10 * result["policy_steps_per_s"] > 0
    assert result["baseline_substeps_per_s"] > 0


def test_bench_rejects_a_bad_device():
    out = run_cli("bench", "sim", "--device", "tpu", "--envs", "4", "--steps", "1")
    assert out.returncode != 0
    assert "tpu" in out.stderr


def test_search_options_belong_to_their_kind_of_study():
    out = run_cli("search", "--study", "reward_weights", "--rounds", "2", "--db", "sqlite://")
    assert out.returncode != 0 and "--rounds" in out.stderr and "only reward-code studies" in out.stderr
    out = run_cli("search", "--study", "reward_code", "--trials", "3", "--db", "sqlite://")
    assert out.returncode != 0 and "--trials" in out.stderr and "rounds and samples" in out.stderr
