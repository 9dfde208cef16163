"""Fixtures shared by the run tests."""

from __future__ import annotations

import subprocess
import sys

import pytest

from racelab.runs import executor as executor_module


@pytest.fixture()
def sleeping_children(monkeypatch):
    """Run processes that sleep instead of training: the worker's bookkeeping without torch."""
    started: list[list[str]] = []
    real_popen = subprocess.Popen

    def popen(args, **kwargs):
        if "racelab.runs.child" not in args:
            return real_popen(args, **kwargs)
        started.append(args)
        return real_popen([sys.executable, "-c", "import time; time.sleep(60)"], **kwargs)

    monkeypatch.setattr(executor_module.subprocess, "Popen", popen)
    return started
