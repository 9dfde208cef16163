"""Run store state transitions, concurrent claims, stale workers, and a killed run process."""

from __future__ import annotations

import datetime as dt
import multiprocessing as mp
import os
import signal
import socket
import time

import pytest
from sqlalchemy import update

from racelab.config import RaceConfig
from racelab.runs import RunStore, Worker
from racelab.runs.executor import child_environment, usable_cpus
from racelab.runs.store import RunRow


def tiny_config(iterations: int = 1) -> dict:
    cfg = RaceConfig()
    cfg.env.num_envs = 4
    cfg.ppo.num_steps_per_env = 4
    cfg.ppo.num_mini_batches = 1
    cfg.train.iterations = iterations
    return cfg.model_dump(mode="json")


@pytest.fixture(params=["sqlite", pytest.param("postgresql", marks=pytest.mark.slow)])  # a PostgreSQL server
def db_url(request, tmp_path):
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'runs.db'}"
    url = request.getfixturevalue("postgres_url")
    from sqlalchemy import create_engine, text

    with create_engine(url).begin() as conn:  # a clean table for each test
        conn.execute(text("DROP TABLE IF EXISTS racelab_runs"))
    return url


@pytest.fixture()
def store(db_url):
    return RunStore(db_url)


def test_the_run_record_has_one_column_per_field():
    import dataclasses

    from racelab.runs import Run

    assert [c.name for c in RunRow.__table__.columns] == [f.name for f in dataclasses.fields(Run)]


def test_state_transitions(store):
    run = store.create_run(name="a", config={"x": 1}, seed=3)
    assert run.status == "queued" and run.seed == 3
    claimed = store.claim_next("w1")
    assert claimed.id == run.id and claimed.status == "running" and claimed.worker == "w1" and claimed.attempts == 1
    assert store.claim_next("w2") is None
    assert store.heartbeat(run.id, "w1", {"iteration": 5})
    assert not store.heartbeat(run.id, "w2")  # not w2's run
    assert not store.finish(run.id, "w2", status="succeeded")
    assert store.finish(run.id, "w1", status="succeeded",
                        results={"three_lap_time_s": 19.5, "success_rate": 1.0, "gates_passed_mean": 22})
    done = store.get(run.id)
    assert done.status == "succeeded" and done.three_lap_time_s == 19.5 and done.gates_passed == 22
    assert done.finished_at >= done.started_at >= done.created_at
    with pytest.raises(ValueError):
        store.finish(run.id, "w1", status="running")
    page, total = store.list(status="succeeded")
    assert total == 1 and page[0].id == run.id
    with pytest.raises(ValueError, match="status must be one of"):
        store.list(status="bogus")


def test_a_rejected_run_is_recorded_failed_and_never_claimed(store):
    run = store.create_run(name="r", config={}, seed=0, origin={"round": 1}, failed="line 1: imports are not allowed")
    assert run.status == "failed" and run.error.startswith("line 1") and run.origin == {"round": 1}
    assert run.finished_at is not None and store.claim_next("w1") is None


def test_results_added_after_the_run_are_merged(store):
    run = store.create_run(name="a", config={}, seed=0)
    store.claim_next("w1")
    store.finish(run.id, "w1", status="succeeded", results={"success_rate": 0.5})
    merged = store.add_results(run.id, {"reflection": {"gate": {"correlation": 0.9}}})
    assert merged.results == {"success_rate": 0.5, "reflection": {"gate": {"correlation": 0.9}}}
    assert store.get(run.id).results["reflection"]["gate"]["correlation"] == 0.9
    assert store.add_results(10**6, {}) is None


def test_a_database_from_before_the_origin_column_is_upgraded(tmp_path):
    url = f"sqlite:///{tmp_path / 'old.db'}"
    old = RunStore(url)
    old.create_run(name="old", config={"x": 1}, seed=0)
    with old.engine.begin() as conn:
        conn.exec_driver_sql("ALTER TABLE racelab_runs DROP COLUMN origin")
    old.engine.dispose()
    store = RunStore(url)
    (run,), _ = store.list()
    assert run.name == "old" and run.origin is None
    assert store.create_run(name="new", config={}, seed=0, origin={"round": 2}).origin == {"round": 2}


def test_a_database_from_before_the_placement_column_is_upgraded(tmp_path):
    url = f"sqlite:///{tmp_path / 'old.db'}"
    old = RunStore(url)
    old.create_run(name="old", config={}, seed=0)
    with old.engine.begin() as conn:
        conn.exec_driver_sql("ALTER TABLE racelab_runs DROP COLUMN placement")
    old.engine.dispose()
    store = RunStore(url)
    (run,), _ = store.list()
    assert run.placement is None
    store.set_placement(run.id, {"executor": "ray", "node": "10.0.0.7", "gpu_ids": ["1"]})
    assert store.get(run.id).placement["gpu_ids"] == ["1"]


def test_a_waiting_note_is_kept_on_queued_runs_only(store):
    run = store.create_run(name="a", config={}, seed=0)
    assert store.set_waiting(run.id, "waiting: no GPU") and store.get(run.id).progress == {"waiting": "waiting: no GPU"}
    assert store.claim_next("w", gpu=True) is None  # a CPU run is not claimed by a GPU-only claim
    assert store.claim_next("w", gpu=False).id == run.id
    assert not store.set_waiting(run.id, "waiting: again")  # running now
    assert store.set_waiting(run.id, None) and store.get(run.id).progress is None


def test_cancel_queued_and_running(store):
    a = store.create_run(name="a", config={}, seed=0)
    b = store.create_run(name="b", config={}, seed=0)
    assert store.request_cancel(a.id).status == "cancelled"
    assert store.claim_next("w").id == b.id
    flagged = store.request_cancel(b.id)
    assert flagged.status == "running" and flagged.cancel_requested and store.cancel_requested(b.id)
    assert store.request_cancel(999) is None


def test_stale_runs_are_requeued_then_failed(store):
    run = store.create_run(name="a", config={}, seed=0)
    store.claim_next("dead-worker")
    old = dt.datetime.now(dt.timezone.utc) - dt.timedelta(minutes=10)
    with store.session() as s:
        s.execute(update(RunRow).where(RunRow.id == run.id).values(heartbeat_at=old))
    assert store.reap_stale(timeout_s=60, max_attempts=2) == [run.id]
    assert store.get(run.id).status == "queued"
    store.claim_next("dead-again")
    with store.session() as s:
        s.execute(update(RunRow).where(RunRow.id == run.id).values(heartbeat_at=old))
    store.reap_stale(timeout_s=60, max_attempts=2)
    failed = store.get(run.id)
    assert failed.status == "failed" and "heartbeats" in failed.error


def _claim_all(url: str, name: str, out) -> None:
    s = RunStore(url)
    got = []
    while (run := s.claim_next(name)) is not None:
        got.append(run.id)
    out.put(got)


@pytest.mark.slow
def test_concurrent_writers_claim_each_run_once(db_url):
    url = db_url
    store = RunStore(url)
    ids = {store.create_run(name=f"r{i}", config={}, seed=i).id for i in range(40)}
    q = mp.get_context("spawn").Queue()
    procs = [mp.get_context("spawn").Process(target=_claim_all, args=(url, f"w{k}", q)) for k in range(4)]
    for p in procs:
        p.start()
    claimed = [q.get(timeout=120) for _ in procs]
    for p in procs:
        p.join(timeout=60)
    flat = [i for part in claimed for i in part]
    assert sorted(flat) == sorted(ids)  # every run once, none twice


@pytest.mark.slow
def test_worker_performs_a_run_and_records_results(tmp_path, store):
    run = store.create_run(name="tiny", config=tiny_config(), seed=0, evaluation={"protocol": "flying", "num_envs": 1})
    w = Worker(store, workspace=tmp_path / "ws", heartbeat_s=0.2)
    w.serve(until_idle=True, poll_s=0.2)
    done = store.get(run.id)
    assert done.status == "succeeded", done.error
    assert done.results["protocol"] == "flying" and done.success_rate is not None
    assert done.placement["executor"] == "local" and done.placement["node"] == socket.gethostname()
    assert (tmp_path / "ws").glob("*/policy.pt")


@pytest.mark.slow
def test_a_killed_run_process_fails_the_run_not_the_worker(tmp_path, store):
    run = store.create_run(name="victim", config=tiny_config(iterations=400), seed=0)
    ok = store.create_run(name="next", config=tiny_config(), seed=0)
    w = Worker(store, workspace=tmp_path / "ws", heartbeat_s=0.2)
    w.poll()
    child = w.children[run.id]
    time.sleep(3)
    os.killpg(child.proc.pid, signal.SIGKILL)  # as the kernel's OOM killer would
    w.serve(until_idle=True, poll_s=0.2)
    victim = store.get(run.id)
    assert victim.status == "failed" and "signal 9" in victim.error
    assert store.get(ok.id).status == "succeeded"


@pytest.mark.slow
def test_a_crashing_run_keeps_its_traceback(tmp_path, store):
    bad = tiny_config()
    bad["env"]["track"] = "no-such-track"
    run = store.create_run(name="crash", config=bad, seed=0)
    Worker(store, workspace=tmp_path / "ws", heartbeat_s=0.2).serve(until_idle=True, poll_s=0.2)
    failed = store.get(run.id)
    assert failed.status == "failed" and "Traceback" in failed.error and "no-such-track" in failed.error


@pytest.mark.slow
def test_cancelling_a_running_run_stops_its_process(tmp_path, store):
    run = store.create_run(name="long", config=tiny_config(iterations=400), seed=0)
    w = Worker(store, workspace=tmp_path / "ws", heartbeat_s=0.2)
    w.poll()
    pid = w.children[run.id].proc.pid
    store.request_cancel(run.id)
    w.poll()
    assert store.get(run.id).status == "cancelled"
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)


def test_runs_sharing_a_machine_share_its_cores():
    env = child_environment(slots=3, base={"PATH": "/bin"}, cpus=16)
    assert env["OMP_NUM_THREADS"] == env["MKL_NUM_THREADS"] == "5" and env["PATH"] == "/bin"
    assert child_environment(slots=4, base={}, cpus=2)["OMP_NUM_THREADS"] == "1"  # never zero
    assert "OMP_NUM_THREADS" not in child_environment(slots=1, base={}, cpus=16)  # one run: all cores
    mine = child_environment(slots=3, base={"OMP_NUM_THREADS": "8"}, cpus=16)  # the user's choice stands
    assert mine["OMP_NUM_THREADS"] == "8" and "MKL_NUM_THREADS" not in mine
    assert child_environment(slots=1, base={})["PYTHONUNBUFFERED"] == "1"


@pytest.mark.slow
def test_a_worker_with_two_slots_starts_its_runs_with_half_the_threads(tmp_path, store, monkeypatch):
    # The environment handed to each run process's Popen, not read back from /proc (a child that has not
    # exec'd yet shows an empty environ there, so that depended on the machine's load).
    import subprocess
    import sys

    from racelab.runs import executor

    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.delenv("MKL_NUM_THREADS", raising=False)
    started: list[dict] = []
    real_popen = subprocess.Popen

    def popen(args, **kwargs):  # record the environment; a sleeping process stands in for the training
        if "racelab.runs.child" not in args:  # git (provenance) and others
            return real_popen(args, **kwargs)
        started.append({"args": args, "env": kwargs["env"]})
        return real_popen([sys.executable, "-c", "import time; time.sleep(60)"], **kwargs)

    monkeypatch.setattr(executor.subprocess, "Popen", popen)
    runs = [store.create_run(name=f"r{i}", config=tiny_config(iterations=400), seed=i) for i in range(2)]
    w = Worker(store, slots=2, workspace=tmp_path / "ws", heartbeat_s=0.2)
    w.poll()
    try:
        assert len(started) == 2 and all(run.id in w.children for run in runs)
        want = str(max(1, usable_cpus() // 2))
        for call in started:
            assert call["args"][1:3] == ["-m", "racelab.runs.child"]
            assert call["env"]["OMP_NUM_THREADS"] == call["env"]["MKL_NUM_THREADS"] == want
            assert call["env"][executor.WORKER_PID_ENV] == str(os.getpid())
    finally:
        for run in runs:
            store.request_cancel(run.id)
        w.poll()
    assert all(store.get(run.id).status == "cancelled" for run in runs)
