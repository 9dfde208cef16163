"""`platform train --population-config`: the members are runs of one group in the store, a NaN member fails
alone, and a population killed with SIGKILL resumes from every member's last checkpoint."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from racelab.config import ConfigError
from racelab.run_layout import MEMBER_FAILURE
from racelab.runs.store import RunStore
from racelab.train.population.config import load_population

#: These tests start `platform` processes (and kill one).
pytestmark = pytest.mark.slow

RACING = Path(__file__).resolve().parents[3] / "experiments" / "racing.yaml"
POPULATION = f"""name: tiny
base: {RACING}
set:
  env.num_envs: 16
  ppo.num_steps_per_env: 8
  ppo.num_mini_batches: 2
  train.iterations: 5
  train.save_interval: 1
  env.termination.z_min_after_s: 0.1
members:
  - name: base
  - name: tuned
    set: {{ppo.learning_rate: 1.0e-3, train.seed: 1}}
  - name: broken
    set: {{env.reward.scales.time: .nan}}
"""
CLI = [sys.executable, "-m", "racelab.cli", "train"]


def test_the_population_file_names_the_member_and_the_key(tmp_path):
    path = tmp_path / "pop.yaml"
    path.write_text(POPULATION)
    name, members = load_population(path, {"train.device": "cpu"})
    assert name == "tiny" and [m.name for m in members] == ["base", "tuned", "broken"]
    assert members[1].ppo.learning_rate == 1e-3 and members[0].ppo.learning_rate == 3e-4
    path.write_text(POPULATION.replace("train.seed: 1}", "train.seed: 1, ppo.num_mini_batches: 4}"))
    with pytest.raises(ConfigError, match="ppo.num_mini_batches must be the same .*member 1 \\(tuned\\)"):
        load_population(path)
    path.write_text(POPULATION.replace("{ppo.learning_rate", "{ppo.learning_rat"))
    with pytest.raises(ConfigError, match="members.1 \\(tuned\\): .*ppo.learning_rat: unknown key"):
        load_population(path)


def test_a_population_killed_by_sigkill_resumes_from_every_members_last_checkpoint(tmp_path):
    path, folder, db = tmp_path / "pop.yaml", tmp_path / "pop", f"sqlite:///{tmp_path / 'runs.db'}"
    path.write_text(POPULATION)
    log = (tmp_path / "first.log").open("w")
    proc = subprocess.Popen([*CLI, "--population-config", str(path), "--run-dir", str(folder), "--db", db],
                            stdout=log, stderr=subprocess.STDOUT, env={**os.environ, "OMP_NUM_THREADS": "1"})
    deadline = time.time() + 300
    live = [folder / "1-base", folder / "2-tuned"]
    while not all((d / "model_2.pt").is_file() for d in live) and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    assert proc.poll() is None, (tmp_path / "first.log").read_text()  # killed mid-training, not after it
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    store = RunStore(db)
    runs = store.group_of(1)
    assert [r.name for r in runs] == ["base", "tuned", "broken"] and {r.group_id for r in runs} == {1}
    assert [r.status for r in runs] == ["running", "running", "failed"]  # the NaN member failed at once
    assert "rewards returned by the environment contain NaN" in runs[2].error
    saved = {d.name: sorted(int(p.stem.split("_")[1]) for p in d.glob("model_*.pt")) for d in live}

    out = subprocess.run([*CLI, "--resume", str(folder)], capture_output=True, text=True, timeout=600,
                         env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert out.returncode == 0, out.stdout + out.stderr
    runs = store.group_of(1)
    assert [r.status for r in runs] == ["succeeded", "succeeded", "failed"]
    starts = {run.results["train"]["start_iteration"] for run in runs[:2]}
    assert len(starts) == 1  # the members go on together, from the newest checkpoint both have whole
    start = starts.pop()
    assert 1 <= start <= min(saved["1-base"][-1], saved["2-tuned"][-1]) + 1
    for run, d in zip(runs, live, strict=False):
        assert f"resuming {d} from model_{start - 1}.pt at iteration {start}" in out.stdout
        rows = list(csv.DictReader((d / "metrics.csv").open()))
        assert [int(r["iteration"]) for r in rows] == [0, 1, 2, 3, 4]  # no iteration twice, none lost
        assert "three_lap_time_s" in run.results and run.results["train"]["iterations"] == 5
        assert (d / "model_4.pt").is_file() and (d / "policy.pt").is_file()
    assert (folder / "3-broken" / MEMBER_FAILURE).is_file() and not list((folder / "3-broken").glob("model_*.pt"))
    assert "done: population of 3" in out.stdout

