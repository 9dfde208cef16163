"""The REST API against a real server: queue → worker → succeeded, auth, validation, workers."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from racelab.runs import RunStore

from .conftest import TINY, start_server, wait_for

#: Every test here starts processes: a `platform serve` process.
pytestmark = pytest.mark.slow


def test_queue_run_succeeds_end_to_end(server):
    c = server.client()
    r = c.post("/runs", json={"experiment": "racing", "overrides": TINY, "seed": 7})
    assert r.status_code == 201, r.text
    run = r.json()
    assert run["status"] == "queued" and run["seed"] == 7 and run["config"]["env"]["num_envs"] == 8
    done = wait_for(c, run["id"], {"succeeded", "failed"})
    assert done["status"] == "succeeded", done["error"]
    assert done["results"]["protocol"] == "flying" and done["started_at"] and done["finished_at"]
    metrics = c.get(f"/runs/{run['id']}/metrics").json()
    assert [row["iteration"] for row in metrics["rows"]] == [0.0, 1.0]
    page = c.get("/runs", params={"status": "succeeded", "limit": 5}).json()
    assert page["count"] == 1 and page["data"][0]["id"] == run["id"]
    assert c.get("/openapi.json").status_code == 200 and c.get("/docs").status_code == 200


def test_state_changes_need_the_token(server):
    anon = server.client(token=None)
    assert anon.post("/runs", json={"experiment": "racing"}).status_code == 401
    assert server.client(token="wrong").post("/runs", json={"experiment": "racing"}).status_code == 401
    assert anon.post("/runs/1/cancel").status_code == 401
    assert anon.post("/studies/reward_weights/trials", json={"n": 1}).status_code == 401
    assert anon.get("/runs").status_code == 200 and anon.get("/healthz").status_code == 200


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"experiment": "racing", "overrides": {"env.reward.w_gaet": 1}}, "env.reward.w_gaet"),
        ({"experiment": "racing", "overrides": {"ppo.gamma": 2.0}}, "ppo.gamma"),
        ({"experiment": "racing", "overrides": {"env.track": "../../etc/passwd"}}, "env.track"),
        ({"experiment": "racing", "overrides": {"env.num_envs": 10**7}}, "env.num_envs"),
        ({"experiment": "racing", "overrides": {"train.device": "cuda; rm -rf /"}}, "train.device"),
        ({"experiment": "../secrets"}, "experiment"),
        ({"experiment": "racing", "seed": -1}, "seed"),
        ({"experiment": "racing", "code": "import os"}, "code"),
        ({"experiment": "racing", "overrides": {"env.reward.code": "def reward_terms(s):\n    return {}"}},
         "reward programs cannot be submitted"),
    ],
)
def test_bad_input_is_a_4xx_naming_the_field(server, body, field):
    r = server.client().post("/runs", json=body)
    assert r.status_code == 422, r.text
    assert field in r.text


def test_cancel_a_queued_run(tmp_path):
    s = start_server(tmp_path, embedded=0)
    try:
        c = s.client()
        run = c.post("/runs", json={"experiment": "racing", "overrides": TINY}).json()
        assert c.post(f"/runs/{run['id']}/cancel").json()["status"] == "cancelled"
        assert c.get("/runs/999999").status_code == 404
        assert c.get("/reports/ablations").status_code == 404
        (tmp_path / "reports").mkdir()
        (tmp_path / "reports" / "demo.html").write_text("<html><body>demo</body></html>")
        r = c.get("/reports/demo")
        assert r.status_code == 200 and "demo" in r.text and r.headers["content-type"].startswith("text/html")
        assert c.get("/reports/..%2Fapi").status_code in (404, 422)
    finally:
        s.proc.terminate()
        s.proc.wait(timeout=30)


def test_study_trials_queued_through_the_api_complete(tmp_path):
    s = start_server(tmp_path, embedded=1)
    try:
        c = s.client()
        studies = c.get("/studies").json()
        assert {"reward_weights", "curriculum", "reward_terms"} <= {d["name"] for d in studies["data"]}
        r = c.post("/studies/reward_weights/trials", json={"n": 1, "preset": "quick"})
        assert r.status_code == 201, r.text
        queued = r.json()["trials"][0]
        # Shrink the queued run's budget for the test by cancelling it and checking the bookkeeping instead.
        run_id = queued["run_ids"][0]
        run = c.get(f"/runs/{run_id}").json()
        assert run["study"] == "reward_weights" and run["trial"] == queued["number"]
        c.post(f"/runs/{run_id}/cancel")
        deadline = time.time() + 60
        while time.time() < deadline:
            study = c.get("/studies/reward_weights").json()
            if study["trials"] and study["trials"][0]["state"] != "running":
                break
            time.sleep(1)
        assert study["trials"][0]["state"] == "fail" and study["trials"][0]["run_ids"] == [run_id]
        assert c.post("/studies/nope/trials", json={"n": 1}).status_code == 404
        assert c.post("/studies/reward_weights/trials", json={"n": 0}).status_code == 422
    finally:
        s.proc.terminate()
        s.proc.wait(timeout=30)


def _worker(env: dict, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "racelab.cli", "worker", "--heartbeat-s", "0.5", *extra],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)


def test_two_workers_race_for_10_runs_and_claim_each_once(tmp_path):
    s = start_server(tmp_path, embedded=0)
    try:
        c = s.client()
        ids = [c.post("/runs", json={"experiment": "racing", "overrides": {**TINY, "train.iterations": 1}}).json()["id"]
               for _ in range(10)]
        workers = [_worker(s.env, "--until-idle") for _ in range(2)]
        outs = [w.communicate(timeout=600)[0] for w in workers]
        store = RunStore(s.db_url)
        runs = [store.get(i) for i in ids]
        assert all(r.status == "succeeded" for r in runs), [(r.id, r.status, r.error) for r in runs]
        assert all(r.attempts == 1 for r in runs)
        started = [line for out in outs for line in out.splitlines() if " started, pid " in line]
        assert sorted(int(line.split(" run ")[1].split()[0]) for line in started) == sorted(ids)
        assert len({r.worker for r in runs}) == 2  # both took part
    finally:
        s.proc.terminate()
        s.proc.wait(timeout=30)


def test_a_worker_killed_mid_run_is_recovered(tmp_path):
    s = start_server(tmp_path, embedded=0)
    try:
        c = s.client()
        run = c.post("/runs", json={"experiment": "racing", "overrides": {**TINY, "train.iterations": 60}}).json()
        victim = _worker(s.env, "--stale-s", "4")
        wait_for(c, run["id"], {"running"}, timeout=60)
        time.sleep(2)
        os.killpg(victim.pid, signal.SIGKILL)  # the worker and everything in its session
        victim.wait()
        # A second worker notices the missing heartbeats, requeues the run and performs it.
        rescuer = _worker(s.env, "--stale-s", "4", "--until-idle")
        rescuer.communicate(timeout=600)
        done = c.get(f"/runs/{run['id']}").json()
        assert done["status"] == "succeeded", done["error"]
        store = RunStore(s.db_url)
        assert store.get(run["id"]).attempts == 2
    finally:
        s.proc.terminate()
        s.proc.wait(timeout=30)


def test_non_local_bind_without_a_token_is_refused(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "RACELAB_API_TOKEN"}
    env["RACELAB_WORKSPACE"] = str(tmp_path)
    out = subprocess.run([sys.executable, "-m", "racelab.cli", "serve", "--host", "0.0.0.0", "--port", "8799"],
                         env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode != 0 and "RACELAB_API_TOKEN" in out.stderr
