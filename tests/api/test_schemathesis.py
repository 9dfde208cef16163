"""Schemathesis against a real `platform serve`, with every check: any failure fails the test.

The server has a temporary workspace and SQLite database, no embedded worker (runs are queued, never
trained) and a known token; `st run` gets the token as a header and tests/api/schemathesis.toml (a few
examples per operation, short stateful scenarios), so the whole run takes well under a minute or two.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from .conftest import TOKEN, start_server

#: Every test here starts processes: a `platform serve` process and schemathesis.
pytestmark = pytest.mark.slow

CONFIG = Path(__file__).with_name("schemathesis.toml")
ST = "import sys; from schemathesis.cli import schemathesis; sys.exit(schemathesis())"


def test_schemathesis_finds_no_failure_with_every_check(tmp_path):
    pytest.importorskip("schemathesis")
    (tmp_path / "reports").mkdir()
    (tmp_path / "reports" / "demo.html").write_text("<html><body>demo</body></html>")
    s = start_server(tmp_path, embedded=0, extra_env={"RACELAB_GIT_COMMIT": "test"})
    try:
        out = subprocess.run(
            [sys.executable, "-c", ST, "--config-file", str(CONFIG), "--no-color", "run", f"{s.url}/openapi.json",
             "--checks", "all", "-H", f"Authorization: Bearer {TOKEN}", "--seed", "1", "--workers", "1",
             "--generation-database", "none", "--request-timeout", "30"],
            cwd=tmp_path, capture_output=True, text=True, timeout=500,
        )
        (tmp_path / "schemathesis.log").write_text(out.stdout + out.stderr)
        assert out.returncode == 0, out.stdout[-12000:] + out.stderr[-4000:]
        assert "passed" in out.stdout and "Tested: 10" in out.stdout, out.stdout[-4000:]
    finally:
        s.proc.terminate()
        s.proc.wait(timeout=30)
