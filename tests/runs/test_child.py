"""A run's child process stops without its worker, also when the worker died before the child was up."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from racelab.runs.executor import WORKER_PID_ENV

#: Every test here starts processes: a run process.
pytestmark = pytest.mark.slow


def test_a_child_whose_worker_is_already_gone_exits_before_training(tmp_path):
    # The worker that started it (by WORKER_PID_ENV) is not the child's parent any more: it died while
    # the child was still importing torch and warp. The child must not train on as an orphan.
    (tmp_path / "run.json").write_text(json.dumps({"config": {}, "seed": 0}))
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    env = {**os.environ, WORKER_PID_ENV: str(gone.pid)}
    out = subprocess.run([sys.executable, "-m", "racelab.runs.child", str(tmp_path)], env=env,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 3, out.stdout + out.stderr
    assert not (tmp_path / ".lock").exists() and not (tmp_path / "error.txt").exists()
    assert not any(tmp_path.glob("model_*.pt"))
