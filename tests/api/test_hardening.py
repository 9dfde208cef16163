"""API hardening, in-process (fast): non-finite numbers, strict integers, 404s, cost bounds, the queue quota,
the size limit and authentication before the body, the OpenAPI document, the token file, reads beyond
loopback, the Host check, reads that create nothing and the server's reaper.
"""

from __future__ import annotations

import asyncio
import json
import os
import stat
import time

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, inspect

from racelab.api import create_app
from racelab.api.errors import SafeJSONResponse
from racelab.api.guard import Guard
from racelab.api.settings import Settings, write_secret
from racelab.runs import RunStore

from .conftest import TINY, TOKEN

AUTH = {"Authorization": f"Bearer {TOKEN}"}


def _settings(tmp_path, **kw) -> Settings:
    base = dict(db_url=f"sqlite:///{tmp_path / 'api.db'}", token=TOKEN, read_token=None, host="127.0.0.1",
                workspace=tmp_path / "ws", reports_dir=tmp_path / "reports")
    return Settings(**{**base, **kw})


@pytest.fixture()
def make_client(tmp_path):
    def make(token: str | None = TOKEN, **kw) -> TestClient:
        settings = _settings(tmp_path, **kw)
        base_url = "http://127.0.0.1" if settings.loopback else "http://api.example"
        return TestClient(create_app(settings, embedded_workers=0), base_url=base_url,
                          headers={"Authorization": f"Bearer {token}"} if token else {})
    return make


@pytest.fixture()
def client(make_client) -> TestClient:
    return make_client()


def _strict_json(text: str):
    def refuse(name):
        raise AssertionError(f"{name} in a response: not JSON")
    return json.loads(text, parse_constant=refuse)


# ---------------------------------------------------------------- non-finite numbers
@pytest.mark.parametrize("number", ["NaN", "Infinity", "-Infinity", "1e400"])
@pytest.mark.parametrize("where", [
    '{"experiment": "racing", "overrides": {"env.reward.scales.gate": %s}}',
    '{"experiment": "racing", "seed": %s}',
    '{"experiment": "racing", "evaluation": {"num_envs": %s}}',
    '{"experiment": %s}',
])
def test_non_finite_numbers_are_a_readable_422(client, number, where):
    r = client.post("/runs", content=where % number, headers={"content-type": "application/json"})
    assert r.status_code == 422, r.text
    body = _strict_json(r.text)
    assert body["detail"] and all(isinstance(e["msg"], str) for e in body["detail"])
    if "scales.gate" in where:
        assert "finite" in r.text and "env.reward.scales.gate" in r.text


def test_non_finite_trials_count_is_a_422(client):
    r = client.post("/studies/reward_weights/trials", content='{"n": NaN}',
                    headers={"content-type": "application/json"})
    assert r.status_code == 422 and _strict_json(r.text)


def test_the_json_response_never_fails_on_non_finite_numbers(client, tmp_path):
    body = _strict_json(SafeJSONResponse({"a": float("nan"), "b": [float("inf"), -float("inf"), 1.5]}).body.decode())
    assert body == {"a": None, "b": [None, None, 1.5]}
    store = RunStore(f"sqlite:///{tmp_path / 'api.db'}")
    run = store.create_run(name="inf", config={"x": float("nan")}, seed=0, git_commit="x")
    store.claim_next("w")
    store.finish(run.id, "w", status="succeeded", results={"three_lap_time_s": float("inf"), "y": float("nan")})
    r = client.get(f"/runs/{run.id}")
    assert r.status_code == 200
    assert _strict_json(r.text)["three_lap_time_s"] is None


# ---------------------------------------------------------------- strict integers, types, 404s
@pytest.mark.parametrize(("body", "field"), [
    ({"experiment": "racing", "seed": False}, "seed"),
    ({"experiment": "racing", "seed": True}, "seed"),
    ({"experiment": "racing", "seed": "3"}, "seed"),
    ({"experiment": "racing", "evaluation": {"num_envs": True}}, "num_envs"),
    ({"experiment": "racing", "overrides": {"env.num_envs": True}}, "env.num_envs"),
    ({"experiment": "racing", "overrides": {"env.num_envs": "8"}}, "env.num_envs"),
    ({"experiment": "racing", "overrides": {"env.curriculum.midloop.enabled": 1}}, "env.curriculum.midloop.enabled"),
    ({"experiment": "racing", "overrides": {"env.reward.scales.gate": False}}, "env.reward.scales.gate"),
    ({"experiment": "racing", "overrides": {"env.reward.w_gate": False}}, "env.reward.scales.gate"),
    ({"experiment": "racing", "overrides": {"env.track": 3}}, "env.track"),
])
def test_booleans_and_strings_are_not_integers(client, body, field):
    r = client.post("/runs", json=body)
    assert r.status_code == 422, r.text
    assert field in r.text


def test_an_override_of_the_right_type_is_taken(client):
    r = client.post("/runs", json={"experiment": "racing", "seed": 3,
                                   "overrides": {**TINY, "env.curriculum.midloop.enabled": False,
                                                 "env.reward.scales.gate": 40}})
    assert r.status_code == 201, r.text
    run = r.json()
    assert run["seed"] == 3 and run["config"]["env"]["curriculum"]["midloop"]["enabled"] is False
    assert run["config"]["env"]["reward"]["scales"]["gate"] == 40.0
    assert "Warning" not in r.headers


def test_a_deprecated_override_key_is_read_as_its_new_key_with_a_warning_header(client):
    r = client.post("/runs", json={"experiment": "racing",
                                   "overrides": {**TINY, "env.reward.w_gate": 40, "env.reward.c_death": -50}})
    assert r.status_code == 201, r.text
    reward = r.json()["config"]["env"]["reward"]
    assert reward["scales"]["gate"] == 40.0 and reward["scales"]["death"] == -50.0
    assert "w_gate" not in reward and "c_death" not in reward
    assert r.headers.get_list("warning") == [
        '299 racelab "overrides: env.reward.w_gate is deprecated; read as env.reward.scales.gate (write that '
        'instead)"',
        '299 racelab "overrides: env.reward.c_death is deprecated; read as env.reward.scales.death (write that '
        'instead)"',
    ]


def test_one_field_under_its_old_and_its_new_key_is_a_422_naming_both(client):
    r = client.post("/runs", json={"experiment": "racing",
                                   "overrides": {"env.reward.w_gate": 40, "env.reward.scales.gate": 41}})
    assert r.status_code == 422, r.text
    assert "env.reward.w_gate and env.reward.scales.gate both set env.reward.scales.gate" in r.text


def test_an_integer_may_be_written_3_0_as_json_schema_allows(client):
    r = client.post("/runs", json={"experiment": "racing", "seed": 3.0, "evaluation": {"num_envs": 2.0},
                                   "overrides": {**TINY, "env.num_envs": 8.0}})
    assert r.status_code == 201, r.text
    assert r.json()["seed"] == 3 and r.json()["config"]["env"]["num_envs"] == 8
    assert client.post("/runs", json={"experiment": "racing", "seed": 3.5}).status_code == 422


def test_trials_count_is_a_strict_integer(client):
    assert client.post("/studies/reward_weights/trials", json={"n": True}).status_code == 422


def test_unknown_experiment_study_or_preset_is_a_404(client):
    r = client.post("/runs", json={"experiment": "nope"})
    assert r.status_code == 404 and "racing" in r.json()["detail"]
    assert client.post("/studies/nope/trials", json={"n": 1}).status_code == 404
    r = client.post("/studies/reward_weights/trials", json={"n": 1, "preset": "nope"})
    assert r.status_code == 404 and "quick" in r.json()["detail"]


# ---------------------------------------------------------------- cost bounds and budget
@pytest.mark.parametrize(("overrides", "field", "env_var"), [
    ({"ppo.num_steps_per_env": 10**9}, "ppo.num_steps_per_env", "RACELAB_API_MAX_STEPS_PER_ENV"),
    ({"ppo.num_learning_epochs": 10**9}, "ppo.num_learning_epochs", "RACELAB_API_MAX_LEARNING_EPOCHS"),
    ({"ppo.num_mini_batches": 10**9}, "ppo.num_mini_batches", "RACELAB_API_MAX_MINI_BATCHES"),
    ({"ppo.actor_hidden_dims.0": 10**9}, "ppo.actor_hidden_dims.0", "RACELAB_API_MAX_HIDDEN_SIZE"),
    ({"ppo.critic_hidden_dims.3": 10**9}, "ppo.critic_hidden_dims.3", "RACELAB_API_MAX_HIDDEN_SIZE"),
    ({"env.termination.episode_length_s": 1e9}, "env.termination.episode_length_s",
     "RACELAB_API_MAX_EPISODE_LENGTH_S"),
    ({"train.eval_envs": 4096}, "train.eval_envs", "RACELAB_API_MAX_EVAL_ENVS"),
    ({"train.save_interval": 1, "train.iterations": 20000}, "train.save_interval", "RACELAB_API_MAX_CHECKPOINTS"),
    ({"train.eval_interval": 1, "train.iterations": 1000}, "train.eval_interval", "RACELAB_API_MAX_EVALUATIONS"),
    ({"env.num_envs": 10**7}, "env.num_envs", "RACELAB_API_MAX_ENVS"),
    ({"train.iterations": 10**6}, "train.iterations", "RACELAB_API_MAX_ITERATIONS"),
    ({"env.num_envs": 65536, "train.iterations": 20000}, "env steps", "RACELAB_API_MAX_RUN_ENV_STEPS"),
])
def test_every_cost_multiplier_is_bounded(client, overrides, field, env_var):
    r = client.post("/runs", json={"experiment": "racing", "overrides": {"train.save_interval": 1000, **overrides}})
    assert r.status_code == 422, r.text
    assert field in r.text and env_var in r.text


def test_the_bounds_are_settings(make_client, monkeypatch):
    monkeypatch.setenv("RACELAB_API_MAX_STEPS_PER_ENV", "1e9")
    monkeypatch.setenv("RACELAB_API_MAX_RUN_ENV_STEPS", "1_000_000_000_000")
    assert Settings().max_steps_per_env == 10**9
    c = make_client(max_steps_per_env=10**9, max_run_env_steps=10**15)
    r = c.post("/runs", json={"experiment": "racing", "overrides": {**TINY, "ppo.num_steps_per_env": 10**6}})
    assert r.status_code == 201, r.text
    monkeypatch.setenv("RACELAB_API_MAX_ENVS", "many")
    with pytest.raises(ValueError, match="RACELAB_API_MAX_ENVS"):
        Settings()


def test_a_study_preset_beyond_the_bounds_is_a_422(make_client):
    r = make_client(max_envs=100).post("/studies/reward_weights/trials", json={"n": 1, "preset": "quick"})
    assert r.status_code == 422 and "RACELAB_API_MAX_ENVS" in r.text


def test_a_recipe_studys_stages_are_held_to_the_bounds_and_counted_by_the_quota(make_client):
    """fast_policy's trials are three-stage recipes: the settle stage's 8192 envs and the searched explore
    length at the top of its range are what the limits see; the quota counts every stage's run."""
    r = make_client(max_envs=5000).post("/studies/fast_policy/trials", json={"n": 1, "preset": "full"})
    assert r.status_code == 422 and "stage 'settle'" in r.text and "RACELAB_API_MAX_ENVS" in r.text
    r = make_client(max_iterations=2000).post("/studies/fast_policy/trials", json={"n": 1, "preset": "full"})
    assert r.status_code == 422 and "RACELAB_API_MAX_ITERATIONS" in r.text  # 2400 + 300 + 100 at the top
    c = make_client(max_queued_runs=4)
    r = c.post("/studies/fast_policy/trials", json={"n": 2, "preset": "quick"})
    assert r.status_code == 429 and "would add 6" in r.json()["detail"]
    r = c.post("/studies/fast_policy/trials", json={"n": 1, "preset": "quick"})
    assert r.status_code == 201, r.text
    assert len(r.json()["trials"][0]["run_ids"]) == 3


# ---------------------------------------------------------------- queue quota
def test_queue_quota_on_runs(make_client):
    c = make_client(max_queued_runs=2)
    ids = [c.post("/runs", json={"experiment": "racing", "overrides": TINY}).json()["id"] for _ in range(2)]
    r = c.post("/runs", json={"experiment": "racing", "overrides": TINY})
    assert r.status_code == 429 and "RACELAB_API_MAX_QUEUED_RUNS" in r.json()["detail"]
    assert r.headers["retry-after"]
    c.post(f"/runs/{ids[0]}/cancel")
    assert c.post("/runs", json={"experiment": "racing", "overrides": TINY}).status_code == 201
    assert c.post("/studies/reward_weights/trials", json={"n": 1, "preset": "quick"}).status_code == 429


def test_queue_quota_on_env_steps(make_client):
    steps = TINY["env.num_envs"] * TINY["train.iterations"] * TINY["ppo.num_steps_per_env"]
    c = make_client(max_queued_env_steps=2 * steps + steps // 2)
    for _ in range(2):
        assert c.post("/runs", json={"experiment": "racing", "overrides": TINY}).status_code == 201
    r = c.post("/runs", json={"experiment": "racing", "overrides": TINY})
    assert r.status_code == 429 and "RACELAB_API_MAX_QUEUED_ENV_STEPS" in r.json()["detail"]
    assert f"{2 * steps:,}" in r.json()["detail"]


# ---------------------------------------------------------------- size limit, authentication first
def test_a_large_body_is_a_413(make_client):
    c = make_client(max_body_bytes=1000)
    body = json.dumps({"experiment": "racing", "name": "x", "overrides": {"env.reward.scales.gate": 1.0}}) + " " * 2000
    r = c.post("/runs", content=body, headers={"content-type": "application/json"})
    assert r.status_code == 413 and "RACELAB_API_MAX_BODY_BYTES" in r.json()["detail"]

    def chunks():  # no Content-Length: counted as it streams
        yield b'{"experiment": "racing", "name": "'
        for _ in range(50):
            yield b"a" * 100
        yield b'"}'
    r = c.post("/runs", content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 413
    assert c.post("/runs", json={"experiment": "racing", "overrides": TINY}).status_code == 201


def test_an_unauthenticated_large_body_is_refused_before_it_is_read(tmp_path):
    reads = []
    sent = []

    async def app(scope, receive, send):  # never reached
        raise AssertionError("the app saw the request")

    async def receive():
        reads.append(1)
        return {"type": "http.request", "body": b"x" * 1024, "more_body": True}

    async def send(message):
        sent.append(message)

    guard = Guard(app, _settings(tmp_path))
    for headers in ([(b"content-length", b"200000000")], [(b"transfer-encoding", b"chunked")]):
        scope = {"type": "http", "method": "POST", "path": "/runs",
                 "headers": [(b"host", b"127.0.0.1:8000"), (b"content-type", b"application/json"), *headers]}
        sent.clear()
        asyncio.run(guard(scope, receive, send))
        assert sent[0]["status"] == 401 and reads == []
    # With the token: a declared 200 MB is a 413 without reading either.
    scope["headers"] = [(b"host", b"localhost"), (b"authorization", f"Bearer {TOKEN}".encode()),
                        (b"content-length", b"200000000")]
    sent.clear()
    asyncio.run(guard(scope, receive, send))
    assert sent[0]["status"] == 413 and reads == []


def test_writes_need_the_token(make_client):
    anon = make_client(token=None)
    assert anon.post("/runs", json={"experiment": "racing"}).status_code == 401
    assert make_client(token="wrong").post("/runs", json={"experiment": "racing"}).status_code == 401
    assert anon.post("/runs/1/cancel").status_code == 401
    r = anon.post("/studies/reward_weights/trials", json={"n": 1})
    assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
    assert anon.get("/runs").status_code == 200 and anon.get("/healthz").status_code == 200


# ---------------------------------------------------------------- OpenAPI
def test_openapi_documents_security_and_errors(make_client):
    doc = make_client().get("/openapi.json").json()
    assert doc["components"]["securitySchemes"]["bearer"] == {**doc["components"]["securitySchemes"]["bearer"],
                                                              "type": "http", "scheme": "bearer"}
    post_runs = doc["paths"]["/runs"]["post"]
    assert post_runs["security"] == [{"bearer": []}]
    assert {"401", "404", "413", "422", "429"} <= set(post_runs["responses"])
    trials = doc["paths"]["/studies/{name}/trials"]["post"]
    assert {"401", "404", "413", "422", "429"} <= set(trials["responses"])
    assert {"401", "404", "422"} <= set(doc["paths"]["/runs/{run_id}"]["get"]["responses"])
    assert {"401", "404", "413", "422"} <= set(doc["paths"]["/runs/{run_id}/cancel"]["post"]["responses"])
    assert "security" not in doc["paths"]["/runs"]["get"]  # loopback: reads are open
    remote = make_client(host="0.0.0.0").get("/openapi.json").json()
    assert remote["paths"]["/runs"]["get"]["security"] == [{"bearer": []}]
    assert "security" not in remote["paths"]["/healthz"]["get"]


@pytest.mark.parametrize(("method", "path", "allow"), [
    ("DELETE", "/runs", "GET, POST"), ("PUT", "/runs/1", "GET"), ("GET", "/runs/1/cancel", "POST"),
    ("PATCH", "/studies/reward_weights/trials", "POST"),
])
def test_405_names_every_method_of_the_path(client, method, path, allow):
    r = client.request(method, path)
    assert r.status_code == 405 and r.headers["allow"] == allow


# ---------------------------------------------------------------- token file
def test_the_token_file_is_created_0600_atomically(tmp_path, monkeypatch):
    calls = []
    real_open = os.open

    def spy(path, flags, mode=0o777, **kw):
        calls.append((str(path), flags, mode))
        return real_open(path, flags, mode, **kw)

    monkeypatch.setattr(os, "open", spy)
    target = tmp_path / "api-token"
    target.write_text("old\n")
    os.chmod(target, 0o644)
    write_secret(target, "secret\n")
    assert target.read_text() == "secret\n" and stat.S_IMODE(target.stat().st_mode) == 0o600
    (path, flags, mode), = calls
    assert path != str(target) and mode == 0o600
    assert flags & os.O_CREAT and flags & os.O_EXCL and flags & os.O_WRONLY
    assert [p.name for p in tmp_path.iterdir()] == ["api-token"]


@pytest.mark.slow
def test_serve_without_a_token_writes_a_0600_token_file(tmp_path):
    import subprocess
    import sys

    from .conftest import free_port

    env = {k: v for k, v in os.environ.items() if k != "RACELAB_API_TOKEN"}
    env.update(RACELAB_WORKSPACE=str(tmp_path / "ws"), RACELAB_DB_URL=f"sqlite:///{tmp_path / 'api.db'}")
    proc = subprocess.Popen([sys.executable, "-m", "racelab.cli", "serve", "--port", str(free_port()),
                             "--workers-embedded", "0"], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        token_file = tmp_path / "ws" / "api-token"
        deadline = time.time() + 90
        while not token_file.exists() and time.time() < deadline and proc.poll() is None:
            time.sleep(0.2)
        assert stat.S_IMODE(token_file.stat().st_mode) == 0o600 and len(token_file.read_text().strip()) >= 24
    finally:
        proc.terminate()
        proc.wait(timeout=30)


# ---------------------------------------------------------------- reads beyond loopback, Host check
def test_reads_beyond_loopback_need_a_token(make_client):
    anon = make_client(token=None, host="0.0.0.0", read_token="reader-5678")
    r = anon.get("/runs")
    assert r.status_code == 401 and "READ_TOKEN" in r.json()["detail"]
    assert anon.get("/studies").status_code == 401 and anon.get("/runs/1").status_code == 401
    assert anon.get("/healthz").status_code == 200 and anon.get("/openapi.json").status_code == 200
    reader = make_client(token="reader-5678", host="0.0.0.0", read_token="reader-5678")
    assert reader.get("/runs").status_code == 200
    assert reader.post("/runs", json={"experiment": "racing", "overrides": TINY}).status_code == 401
    writer = make_client(host="0.0.0.0", read_token="reader-5678")
    assert writer.get("/runs").status_code == 200  # the write token reads too
    same = make_client(host="0.0.0.0")  # no read token: the write token is the only one
    assert same.get("/runs").status_code == 200
    assert make_client(token=None, host="0.0.0.0").get("/runs").status_code == 401


@pytest.mark.parametrize(("host", "code"), [
    ("127.0.0.1", 200), ("127.0.0.1:8000", 200), ("localhost:1", 200), ("LOCALHOST", 200), ("[::1]:8000", 200),
    ("evil.example", 400), ("evil.example:8000", 400), ("127.0.0.1.evil.example", 400), ("localhost.", 400),
])
def test_loopback_server_checks_the_host_header(client, host, code):
    r = client.get("/runs", headers={"host": host})
    assert r.status_code == code, r.text


# ---------------------------------------------------------------- reads create nothing; reaper
def test_reading_studies_creates_no_tables(client, tmp_path):
    before = set(inspect(create_engine(f"sqlite:///{tmp_path / 'api.db'}")).get_table_names())
    assert client.get("/studies").status_code == 200
    study = client.get("/studies/reward_weights")
    assert study.status_code == 200 and study.json()["trials"] == []
    after = set(inspect(create_engine(f"sqlite:///{tmp_path / 'api.db'}")).get_table_names())
    assert after == before and "studies" not in after


def test_the_server_reaps_stale_runs_without_a_worker(tmp_path):
    settings = _settings(tmp_path, stale_s=0.3, reap_interval_s=0.1)
    store = RunStore(settings.db_url)
    run = store.create_run(name="orphan", config={}, seed=0, git_commit="x")
    assert store.claim_next("dead-worker").id == run.id  # its worker dies: no heartbeats follow
    with TestClient(create_app(settings, embedded_workers=0), base_url="http://127.0.0.1"):
        deadline = time.time() + 10
        while store.get(run.id).status == "running" and time.time() < deadline:
            time.sleep(0.1)
    reaped = store.get(run.id)
    assert reaped.status == "queued" and "heartbeats" in reaped.error


def test_a_real_server_refuses_a_200_mb_body_without_reading_it(tmp_path):
    import socket
    import threading

    import uvicorn

    from .conftest import free_port

    port = free_port()
    server = uvicorn.Server(uvicorn.Config(create_app(_settings(tmp_path), embedded_workers=0), host="127.0.0.1",
                                           port=port, log_level="warning", lifespan="off"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    try:
        deadline = time.time() + 30
        while not server.started and time.time() < deadline:
            time.sleep(0.05)

        def ask(headers: str, body: bytes = b"{") -> bytes:
            with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
                sock.sendall(f"POST /runs HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nContent-Type: application/json\r\n"
                             f"{headers}\r\n".encode() + body)
                return sock.recv(4096)  # answered although 200 MB were announced and one byte came

        big = "Content-Length: 200000000\r\n"
        assert ask(big).startswith(b"HTTP/1.1 401")
        assert ask(big + f"Authorization: Bearer {TOKEN}\r\n").startswith(b"HTTP/1.1 413")
        chunked = b"".join(b"%x\r\n%s\r\n" % (10000, b"a" * 10000) for _ in range(10))
        assert ask(f"Transfer-Encoding: chunked\r\nAuthorization: Bearer {TOKEN}\r\n", chunked).startswith(
            b"HTTP/1.1 413")
    finally:
        server.should_exit = True
        thread.join(timeout=10)
