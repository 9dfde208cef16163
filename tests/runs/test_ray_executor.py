"""The Ray executor on a real Ray cluster: a separate head (`ray start --head --num-cpus 2`) started here, two
Ray worker processes performing a tiny study, a Ray worker killed mid-run, cancellation, a run that needs
more GPUs than the cluster has, and the messages for a missing Ray or an unreachable cluster.
"""

from __future__ import annotations

import importlib.util
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from racelab.cli import app
from racelab.runs import RunStore
from racelab.runs.executor import ExecutorError
from racelab.runs.executors import make_executor
from tests.runs.test_store import tiny_config

RAY_MISSING = "Ray is not installed: the Ray executor's tests need it (pip install 'racelab[ray]')"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _session_pids(sid: int) -> list[int]:
    """Processes of the session that our `ray start` leads (Ray's workers make their own process groups)."""
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if os.getsid(int(entry.name)) == sid:
                    out.append(int(entry.name))
            except OSError:
                pass
    return out


@pytest.fixture(scope="module")
def ray_address():
    """A Ray head of 2 CPUs and 1 GPU on the loopback interface, in its own session; this process connected to
    it. The GPU is declared, not detected: Ray schedules on it and hands it out as CUDA_VISIBLE_DEVICES=0,
    which is what the executor's GPU accounting and placement are tested with (a run on it trains where the
    machine has that card, and fails for want of CUDA where not).
    """
    if importlib.util.find_spec("ray") is None:
        pytest.skip(RAY_MISSING)
    temp = tempfile.mkdtemp(prefix="rlray-", dir="/tmp")  # short: Ray's socket paths must fit 107 characters
    token = Path(temp) / "auth_token"
    token.write_text(secrets.token_hex(32))
    saved = {k: os.environ.get(k) for k in ("RAY_AUTH_TOKEN_PATH", "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER")}
    # Set before Ray is imported (it reads both then): token authentication with a token of this cluster only,
    # and everything on 127.0.0.1 (Ray otherwise advertises the machine's network address even for a
    # one-machine cluster).
    os.environ.update(RAY_AUTH_TOKEN_PATH=str(token), RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0")
    import ray

    port = _free_port()
    log = open(Path(temp) / "head.log", "w")
    # Free ports for the services that have fixed defaults: other clusters may run on this machine.
    ports = {opt: _free_port() for opt in ("--ray-client-server-port", "--dashboard-port",
                                           "--dashboard-agent-listen-port", "--metrics-export-port")}
    head = subprocess.Popen(
        [str(Path(sys.executable).parent / "ray"), "start", "--head", "--block", "--num-cpus", "2", "--num-gpus", "1",
         f"--port={port}", "--include-dashboard=false", f"--temp-dir={temp}", "--disable-usage-stats",
         *[f"{opt}={p}" for opt, p in ports.items()]],
        stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        deadline = time.monotonic() + 180
        while True:
            assert head.poll() is None, (Path(temp) / "head.log").read_text()
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                assert time.monotonic() < deadline, "the Ray head did not open its port in 180 s"
                time.sleep(0.3)
        address = f"127.0.0.1:{port}"
        ray.init(address=address, include_dashboard=False, log_to_driver=False, namespace="racelab")
        yield address
    finally:
        ray.shutdown()
        head.send_signal(signal.SIGTERM)  # `ray start --block` stops the processes it started
        try:
            head.wait(timeout=60)
        except subprocess.TimeoutExpired:
            pass
        for pid in _session_pids(head.pid):  # anything left of this cluster, by its session
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass
        log.close()
        shutil.rmtree(temp, ignore_errors=True)
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _said(result) -> str:
    """What a command printed, without the error panel's frame and line breaks."""
    return " ".join(result.output.replace("│", " ").split())


def _store(tmp_path) -> RunStore:
    return RunStore(f"sqlite:///{tmp_path / 'runs.db'}")


def _wait(predicate, executor, timeout_s: float = 180.0, what: str = "") -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        executor.poll()
        time.sleep(0.3)


def _training(store: RunStore, run_id: int, min_iteration: int = 0):
    """A predicate: the run's task reported its placement and a checkpoint past `min_iteration`."""
    def check() -> bool:
        run = store.get(run_id)
        it = (run.progress or {}).get("iteration")
        return bool(run.placement) and it is not None and it >= min_iteration \
            and any(Path(run.run_dir).glob("model_*.pt"))
    return check


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie of an exited process counts as gone.
    return "zombie" not in Path(f"/proc/{pid}/status").read_text().lower() if Path(f"/proc/{pid}").exists() else False


def _processes_on(run_dir: str) -> list[int]:
    """Processes whose command line names the run directory (the run's child)."""
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if run_dir.encode() in (entry / "cmdline").read_bytes() and _alive(int(entry.name)):
                    out.append(int(entry.name))
            except OSError:
                pass
    return out


# ------------------------------------------------------------------------------ on the cluster
@pytest.mark.slow
def test_a_tiny_study_runs_to_the_end_across_two_ray_workers(tmp_path, ray_address):
    from racelab.search.runner import run_search
    from racelab.search.study import load_study

    study_file = tmp_path / "tiny.yaml"
    study_file.write_text(yaml.safe_dump({
        "name": "tiny-ray",
        "base": "experiments/racing.yaml",
        "space": {"env.reward.scales.gate": {"low": 10.0, "high": 100.0}},
        "sampler": "random",
        "trials": 4,
        "evaluation": {"protocol": "flying", "num_envs": 1},
        "presets": {"quick": {"overrides": {"env.num_envs": 4, "ppo.num_steps_per_env": 4, "ppo.num_mini_batches": 1,
                                            "train.iterations": 2, "train.save_interval": 1}}},
    }))
    store = _store(tmp_path)
    spec, _ = load_study(str(study_file))
    out = run_search(spec, store=store, preset="quick", slots=2, workspace=tmp_path / "ws", output=tmp_path / "b.yaml",
                     poll_s=0.3, executor={"executor": "ray", "address": ray_address})
    assert out["best"] is not None
    runs, total = store.list(study="tiny-ray")
    assert total == 4 and all(r.status == "succeeded" for r in runs), [(r.status, r.error) for r in runs]
    assert all(r.placement["executor"] == "ray" and r.placement["node"] == "127.0.0.1" and r.placement["node_id"]
               for r in runs)
    assert len({r.placement["worker_pid"] for r in runs}) >= 2  # two Ray worker processes shared the trials
    for r in runs:  # results and run directories where the local worker puts them
        assert r.results["protocol"] == "flying" and (Path(r.run_dir) / "policy.pt").exists()
        assert Path(r.run_dir).parent == tmp_path / "ws"


@pytest.mark.slow
def test_a_killed_ray_worker_retries_the_run_from_its_checkpoint_then_fails_after_its_attempts(tmp_path, ray_address):
    store = _store(tmp_path)
    cfg = tiny_config(iterations=25)
    cfg["train"]["save_interval"] = 1
    run = store.create_run(name="victim", config=cfg, seed=0)
    ex = make_executor(store, executor="ray", address=ray_address, workspace=tmp_path / "ws", heartbeat_s=0.3,
                       max_attempts=2)
    try:
        ex.poll()
        _wait(_training(store, run.id, 2), ex, what="the first attempt's checkpoints")
        first = store.get(run.id).placement["worker_pid"]
        os.kill(first, signal.SIGKILL)  # the Ray worker process running the run
        _wait(lambda: store.get(run.id).attempts == 2, ex, what="the second attempt")
        assert "Ray lost the run's task" in store.get(run.id).error  # the requeue's reason, until it finishes
        _wait(lambda: store.get(run.id).status == "succeeded", ex, what="the retried run to succeed")
        done = store.get(run.id)
        assert done.attempts == 2 and done.error is None and done.placement["worker_pid"] != first
        assert done.results["train"]["start_iteration"] > 0  # resumed from the first attempt's checkpoint

        # With its attempts used up, a run whose Ray worker dies is failed.
        again = store.create_run(name="victim2", config=cfg, seed=1)
        ex.max_attempts = 1
        ex.poll()
        _wait(_training(store, again.id), ex, what="the run to train")
        os.kill(store.get(again.id).placement["worker_pid"], signal.SIGKILL)
        _wait(lambda: store.get(again.id).status == "failed", ex, what="the run to fail")
        failed = store.get(again.id)
        assert "Ray lost the run's task" in failed.error and "after 1 attempts" in failed.error
    finally:
        ex.stop()
        ex.serve()
        ex.close()


@pytest.mark.slow
def test_cancelling_a_run_cancels_its_ray_task_and_its_process(tmp_path, ray_address):
    store = _store(tmp_path)
    run = store.create_run(name="long", config=tiny_config(iterations=2000), seed=0)
    ex = make_executor(store, executor="ray", address=ray_address, workspace=tmp_path / "ws", heartbeat_s=0.3)
    try:
        ex.poll()
        _wait(_training(store, run.id), ex, what="the run to train")
        placed = store.get(run.id)
        assert _processes_on(placed.run_dir)  # its child trains
        store.request_cancel(run.id)
        ex.poll()
        assert store.get(run.id).status == "cancelled"
        deadline = time.monotonic() + 30
        while (_alive(placed.placement["worker_pid"]) or _processes_on(placed.run_dir)) and time.monotonic() < deadline:
            time.sleep(0.3)
        assert not _alive(placed.placement["worker_pid"]), "ray.cancel(force=True) ends the task's worker process"
        assert not _processes_on(placed.run_dir), "the run's child process stops with its Ray worker"
    finally:
        ex.stop()
        ex.serve()
        ex.close()


@pytest.mark.slow
def test_a_run_that_needs_more_gpus_than_the_cluster_has_stays_queued_and_says_why(tmp_path, ray_address):
    store = _store(tmp_path)
    gpu_cfg = tiny_config()
    gpu_cfg["train"]["device"] = "cuda"
    gpu_run = store.create_run(name="on-gpu", config=gpu_cfg, seed=0, device="cuda")
    cpu_run = store.create_run(name="on-cpu", config=tiny_config(), seed=0)
    ex = make_executor(store, executor="ray", address=ray_address, workspace=tmp_path / "ws", heartbeat_s=0.3,
                       gpus_per_run=2)
    try:
        ex.serve(until_idle=True, poll_s=0.3)  # idle: the CPU run done, the GPU run can never be placed here
    finally:
        ex.close()
    assert store.get(cpu_run.id).status == "succeeded"
    waiting = store.get(gpu_run.id)
    assert waiting.status == "queued" and waiting.attempts == 0
    assert "2 GPU" in waiting.progress["waiting"] and ray_address in waiting.progress["waiting"]
    shown = CliRunner().invoke(app, ["runs", "show", str(gpu_run.id), "--db", store.url])
    assert shown.exit_code == 0 and "has 1" in _said(shown) and "--gpus-per-run" in _said(shown)


@pytest.mark.slow
def test_runs_on_a_cuda_device_share_the_gpu_by_the_fraction_they_declare(tmp_path, ray_address):
    import torch

    store = _store(tmp_path)
    cfg = tiny_config()
    cfg["train"]["device"] = "cuda"
    runs = [store.create_run(name=f"gpu{i}", config=cfg, seed=i, device="cuda") for i in range(3)]
    ex = make_executor(store, executor="ray", address=ray_address, workspace=tmp_path / "ws", heartbeat_s=0.3,
                       gpus_per_run=0.5)
    try:
        ex.poll()
        assert sorted(ex.children) == [runs[0].id, runs[1].id]  # two halves of the one GPU; the third waits
        assert store.get(runs[2].id).status == "queued" and not (store.get(runs[2].id).progress or {}).get("waiting")
        ex.serve(until_idle=True, poll_s=0.3)
    finally:
        ex.close()
    for run in map(store.get, (r.id for r in runs)):
        assert run.placement["gpu_ids"] == ["0"] and run.placement["executor"] == "ray"
        if torch.cuda.is_available():
            assert run.status == "succeeded", run.error
        else:  # the declared card is not there: the run's own error says so
            assert run.status == "failed" and "no CUDA device" in run.error


_DRIVER = """
import sys
from racelab.runs import RunStore
from racelab.runs.executors import make_executor
make_executor(RunStore(sys.argv[1]), executor="ray", address=sys.argv[2], workspace=sys.argv[3], heartbeat_s=0.3,
              name="doomed-driver").serve()
"""


@pytest.mark.slow
def test_a_dead_driver_s_runs_are_requeued_by_the_stale_rule_and_finished_runs_stay(tmp_path, ray_address):
    store = _store(tmp_path)
    cfg = tiny_config(iterations=25)
    cfg["train"]["save_interval"] = 1
    short = store.create_run(name="short", config=tiny_config(), seed=0)
    long = store.create_run(name="long", config=cfg, seed=0)
    driver = subprocess.Popen([sys.executable, "-c", _DRIVER, store.url, ray_address, str(tmp_path / "ws")],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 240
        while not (store.get(short.id).status == "succeeded" and _training(store, long.id, 2)()):
            assert driver.poll() is None and time.monotonic() < deadline, "the driver did not get both runs going"
            time.sleep(0.3)
    finally:
        driver.kill()  # the driver goes away mid-run
        driver.wait()
    victim = store.get(long.id)
    deadline = time.monotonic() + 30  # Ray ends the tasks of a dead driver, and with them the run's process
    while (_alive(victim.placement["worker_pid"]) or _processes_on(victim.run_dir)) and time.monotonic() < deadline:
        time.sleep(0.3)
    assert not _processes_on(victim.run_dir)
    assert store.get(long.id).status == "running"  # until its heartbeats are stale
    ex = make_executor(store, executor="ray", address=ray_address, workspace=tmp_path / "ws", heartbeat_s=0.3,
                       stale_s=3)
    try:
        time.sleep(3.5)
        _wait(lambda: store.get(long.id).status == "succeeded", ex, what="the requeued run to succeed")
    finally:
        ex.close()
    done = store.get(long.id)
    assert done.attempts == 2 and done.worker == ex.name and done.results["train"]["start_iteration"] > 0
    assert store.get(short.id).status == "succeeded" and store.get(short.id).worker == "doomed-driver"


# ------------------------------------------------------------------------------ bad input
def test_the_ray_executor_without_ray_names_the_install_command(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` fails as where it is not installed
    with pytest.raises(ExecutorError, match=r"pip install 'racelab\[ray\]'"):
        make_executor(_store(tmp_path), executor="ray", workspace=tmp_path / "ws")
    out = CliRunner().invoke(app, ["worker", "--executor", "ray", "--db", f"sqlite:///{tmp_path / 'cli.db'}"],
                             env={"RACELAB_WORKSPACE": str(tmp_path / "ws")})
    assert out.exit_code == 2 and "pip install 'racelab[ray]'" in _said(out)


def test_an_unreachable_cluster_is_named_within_seconds(tmp_path):
    pytest.importorskip("ray", reason=RAY_MISSING)
    address = f"127.0.0.1:{_free_port()}"  # nothing listens there
    started = time.monotonic()
    out = CliRunner().invoke(app, ["worker", "--executor", "ray", "--address", address, "--db",
                                   f"sqlite:///{tmp_path / 'cli.db'}"], env={"RACELAB_WORKSPACE": str(tmp_path)})
    assert out.exit_code == 2 and f"cannot reach the Ray cluster at {address}" in _said(out)
    assert time.monotonic() - started < 10
    with pytest.raises(ExecutorError, match="expected HOST:PORT"):
        make_executor(_store(tmp_path), executor="ray", address="no-port-here", workspace=tmp_path / "ws")


def test_ray_options_need_the_ray_executor(tmp_path):
    db = f"sqlite:///{tmp_path / 'cli.db'}"
    out = CliRunner().invoke(app, ["worker", "--gpus-per-run", "0.25", "--db", db])
    assert out.exit_code == 2 and "--gpus-per-run" in _said(out) and "--executor ray" in _said(out)
    out = CliRunner().invoke(app, ["worker", "--executor", "dask", "--db", db])
    assert out.exit_code == 2 and "choose one of local, ray" in _said(out)
    with pytest.raises(ExecutorError, match="only the Ray executor"):
        make_executor(_store(tmp_path), address="127.0.0.1:1")


@pytest.mark.slow
def test_a_claimed_run_loses_its_waiting_note(tmp_path):
    from racelab.runs import Worker

    store = _store(tmp_path)
    run = store.create_run(name="noted", config=tiny_config(iterations=400), seed=0)
    store.set_waiting(run.id, "waiting: no GPU in the cluster")
    w = Worker(store, workspace=tmp_path / "ws")
    w.poll()
    assert store.get(run.id).status == "running" and "waiting" not in (store.get(run.id).progress or {})
    store.request_cancel(run.id)
    w.poll()
    assert store.get(run.id).status == "cancelled"
