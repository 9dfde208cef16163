"""A real uvicorn server on localhost, started as `platform serve` in its own process."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

TOKEN = "test-token-1234"
TINY = {"env.num_envs": 8, "train.iterations": 2, "ppo.num_steps_per_env": 8, "ppo.num_mini_batches": 2}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Server:
    url: str
    db_url: str
    workspace: Path
    proc: subprocess.Popen
    env: dict

    def client(self, token: str | None = TOKEN) -> httpx.Client:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        return httpx.Client(base_url=self.url, headers=headers, timeout=30)


def start_server(tmp: Path, *, embedded: int = 1, extra_env: dict | None = None) -> Server:
    port = free_port()
    env = {**os.environ, "RACELAB_DB_URL": f"sqlite:///{tmp / 'api.db'}", "RACELAB_WORKSPACE": str(tmp / "ws"),
           "RACELAB_API_TOKEN": TOKEN, "RACELAB_REPORTS": str(tmp / "reports"), "PYTHONUNBUFFERED": "1",
           **(extra_env or {})}
    log = (tmp / f"server-{port}.log").open("w")
    proc = subprocess.Popen([sys.executable, "-m", "racelab.cli", "serve", "--port", str(port),
                             "--workers-embedded", str(embedded)], env=env, stdout=log, stderr=subprocess.STDOUT,
                            cwd=Path(__file__).resolve().parents[2])
    url = f"http://127.0.0.1:{port}"
    deadline = time.time() + 90
    while time.time() < deadline:
        try:
            if httpx.get(f"{url}/healthz", timeout=2).status_code == 200:
                return Server(url, env["RACELAB_DB_URL"], tmp / "ws", proc, env)
        except httpx.HTTPError:
            pass
        if proc.poll() is not None:
            break
        time.sleep(0.5)
    proc.kill()
    raise RuntimeError(f"server did not start: {(tmp / f'server-{port}.log').read_text()}")


@pytest.fixture()
def server(tmp_path) -> Iterator[Server]:
    s = start_server(tmp_path)
    yield s
    s.proc.terminate()
    s.proc.wait(timeout=30)


def wait_for(client: httpx.Client, run_id: int, statuses: set[str], timeout: float = 240) -> dict:
    deadline = time.time() + timeout
    while time.time() < deadline:
        run = client.get(f"/runs/{run_id}").json()
        if run["status"] in statuses:
            return run
        time.sleep(0.5)
    raise AssertionError(f"run {run_id} still {run['status']} after {timeout} s")
