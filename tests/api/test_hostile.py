"""The API against requests written to get around its rules, in-process (fast): a recipe's stage overrides
are held to the same checks as the run's own overrides; override strings and integers are bounded; a recipe's
cost is counted over all its stages (by the run budget and by the queue quota, whose waiting stages count); a
study's trials are held to every bound and counted at their costliest; no token configured refuses every write.
"""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from racelab.api import create_app
from racelab.api.settings import Settings

from .conftest import TOKEN

#: powerloop-short at a toy length: explore 2 iterations, settle 1 (at the recipe's 8192 envs unless set).
SHORT = {"env.num_envs": 8, "train.stages.0.iterations": 2, "train.stages.1.iterations": 1,
         "train.stages.1.overrides.env.num_envs": 8}


@pytest.fixture()
def make_client(tmp_path):
    def make(bearer: str | None = TOKEN, **kw) -> TestClient:
        settings = Settings(**{**dict(db_url=f"sqlite:///{tmp_path / 'api.db'}", token=TOKEN, read_token=None,
                                      host="127.0.0.1", workspace=tmp_path / "ws", reports_dir=tmp_path / "reports"),
                               **kw})
        return TestClient(create_app(settings, embedded_workers=0), base_url="http://127.0.0.1",
                          headers={"Authorization": f"Bearer {bearer}"} if bearer is not None else {})
    return make


@pytest.fixture()
def client(make_client) -> TestClient:
    return make_client()


def _recipe(client: TestClient, **overrides):
    return client.post("/runs", json={"recipe": "powerloop-short", "overrides": {**SHORT, **overrides}})


def _pending(client: TestClient) -> int:
    runs = client.get("/runs", params={"limit": 500}).json()["data"]
    return sum(r["status"] in ("queued", "waiting") for r in runs)


# ---------------------------------------------------------------- a recipe stage's overrides
@pytest.mark.parametrize(("key", "value", "expect"), [
    ("train.stages.1.overrides.env.track", "/etc/passwd", "stage 'settle': env.track: unknown track"),
    ("train.stages.1.overrides.env.track", "../../tracks/powerloop.yaml", "stage 'settle': env.track: unknown track"),
    ("train.stages.0.overrides.train.device", "cuda; rm -rf /", "stage 'explore': train.device: must be cpu"),
    ("train.stages.1.overrides.env.num_envs", True, "expects an integer, not a boolean"),
    ("train.stages.1.overrides.env.num_envs", "16", "expects an integer, not a string"),
    ("train.stages.1.overrides.ppo.gamma", "0.9", "expects a number, not a string"),
    ("train.stages.1.overrides.env.reward.code", "def reward_terms(s):\n    return {}",
     "reward programs cannot be submitted through the API"),
])
def test_a_stage_override_is_checked_as_the_runs_own_override_is(client, key, value, expect):
    r = _recipe(client, **{key: value})
    assert r.status_code == 422, r.text
    assert expect in r.text
    assert _pending(client) == 0


def test_a_stage_override_of_the_right_type_and_a_known_track_is_taken(client):
    r = _recipe(client, **{"train.stages.1.overrides.env.track": "complex",
                           "train.stages.1.overrides.ppo.gamma": 0.98})
    assert r.status_code == 201, r.text
    child = client.get(f"/runs/{r.json()['children'][0]}").json()
    assert child["config"]["env"]["track"] == "complex" and child["config"]["ppo"]["gamma"] == 0.98


# ---------------------------------------------------------------- override values
def test_a_huge_string_override_is_a_422(client):
    r = client.post("/runs", json={"experiment": "racing", "overrides": {"name": "x" * 50_000}})
    assert r.status_code == 422 and "at most 256 characters" in r.text
    assert len(r.text) < 2000  # the error does not echo the value back
    assert _pending(client) == 0


@pytest.mark.parametrize("value", [10**30, -(10**30), 2**31, 1e30])
def test_an_integer_override_beyond_32_bits_is_a_422(client, value):
    r = client.post("/runs", json={"experiment": "racing",
                                   "overrides": {"env.termination.crash_warmup_steps": value}})
    assert r.status_code == 422 and "env.termination.crash_warmup_steps" in r.text and "32-bit" in r.text


# ---------------------------------------------------------------- a recipe's cost, over all its stages
def test_a_recipes_env_steps_are_budgeted_over_all_its_stages(make_client):
    """Each stage alone is within the run budget of 5000 env steps, even counted to the iteration it ends at
    (explore: 120 envs × 20 iterations × 2 steps = 4800; settle: 8 × 312 × 2 = 4992), but the recipe is
    not: 4800 + 8 × 292 × 2 = 9472."""
    c = make_client(max_run_env_steps=5000)
    over = {"env.num_envs": 8, "ppo.num_steps_per_env": 2, "ppo.num_mini_batches": 1,
            "train.stages.0.overrides.env.num_envs": 120, "train.stages.0.iterations": 20,
            "train.stages.1.overrides.env.num_envs": 8, "train.stages.1.iterations": 292}
    r = _recipe(c, **over)
    assert r.status_code == 422, r.text
    assert "9,472 env steps" in r.text and "RACELAB_API_MAX_RUN_ENV_STEPS" in r.text
    assert _pending(c) == 0
    r = _recipe(c, **{**over, "train.stages.1.iterations": 12})  # 4800 + 8 × 12 × 2 = 4992
    assert r.status_code == 201, r.text


def test_a_recipe_is_charged_each_stages_own_iterations(make_client):
    """powerloop-long's settle stage (8192 envs) starts at iteration 8500: it trains 150 iterations, not 8650.
    The whole recipe, 4096 × 8500 × 24 + 8192 × 150 × 24 + 4096 × 100 × 24 = 875,102,208 env steps, is within
    the default budget of 10^9."""
    r = make_client().post("/runs", json={"recipe": "powerloop-long"})
    assert r.status_code == 201, r.text


def test_a_recipes_waiting_stages_count_against_the_queue_quota(make_client):
    c = make_client(max_queued_runs=4)
    assert _recipe(c).status_code == 201  # 2 runs
    assert _recipe(c).status_code == 201  # 4 runs
    r = _recipe(c)
    assert r.status_code == 429 and "4 runs are queued (recipe stages waiting" in r.json()["detail"], r.text
    assert _pending(c) == 4


def test_a_recipes_waiting_stages_count_against_the_env_steps_quota(make_client):
    one = 8 * 2 * 24 + 8 * 1 * 24  # explore, settle (num_steps_per_env 24)
    c = make_client(max_queued_env_steps=2 * one + one // 2)
    assert _recipe(c).status_code == 201
    assert _recipe(c).status_code == 201
    r = _recipe(c)
    assert r.status_code == 429 and f"hold {2 * one:,} env steps" in r.json()["detail"], r.text


def test_a_recipe_studys_waiting_stages_count_against_the_queue_quota(make_client):
    c = make_client(max_queued_runs=5)
    assert c.post("/studies/fast_policy/trials", json={"n": 1, "preset": "quick"}).status_code == 201  # 3 runs
    r = c.post("/studies/fast_policy/trials", json={"n": 1, "preset": "quick"})
    assert r.status_code == 429 and "3 runs are queued (recipe stages waiting" in r.json()["detail"], r.text


def test_a_studys_trial_is_held_to_every_bound_the_space_reaches(make_client, tmp_path, monkeypatch):
    """A study whose space searches a bounded key other than the env-step factors: each trial's own point
    of the space is checked before its runs are queued."""
    studies = tmp_path / "studies"
    studies.mkdir()
    (studies / "epochs.yaml").write_text(
        "name: epochs\nbase: experiments/racing.yaml\nspace:\n  ppo.num_learning_epochs: {choices: [50]}\n"
        "presets:\n  tiny:\n    overrides: {env.num_envs: 8, train.iterations: 2, ppo.num_steps_per_env: 8}\n")
    monkeypatch.setenv("RACELAB_STUDIES", str(studies))
    c = make_client()
    r = c.post("/studies/epochs/trials", json={"n": 1, "preset": "tiny"})
    assert r.status_code == 422, r.text
    assert "ppo.num_learning_epochs is 50" in r.text and "RACELAB_API_MAX_LEARNING_EPOCHS" in r.text
    assert _pending(c) == 0
    assert [t["state"] for t in c.get("/studies/epochs").json()["trials"]] == ["fail"]


def test_an_optional_cost_parameters_off_value_counts_in_a_studys_cost(make_client, tmp_path, monkeypatch):
    """env.num_envs searched over {8} or, switched off, 4096: the quota sees what the costlier trial may cost."""
    studies = tmp_path / "studies"
    studies.mkdir()
    (studies / "envs.yaml").write_text(
        "name: envs\nbase: experiments/racing.yaml\nspace:\n"
        "  env.num_envs: {low: 8, high: 8, integer: true, optional: true, off_value: 4096}\n"
        "presets:\n  tiny:\n    overrides: {train.iterations: 2, ppo.num_steps_per_env: 8}\n")
    monkeypatch.setenv("RACELAB_STUDIES", str(studies))
    c = make_client(max_queued_env_steps=8 * 2 * 8 * 100)  # room for 100 trials of 8 envs, not one of 4096
    r = c.post("/studies/envs/trials", json={"n": 1, "preset": "tiny"})
    assert r.status_code == 429 and f"would add {4096 * 2 * 8:,}" in r.json()["detail"], r.text
    assert _pending(c) == 0


# ---------------------------------------------------------------- no token configured
def test_without_a_configured_token_every_write_is_refused(make_client):
    for sent in (None, "", "None", "null", TOKEN):
        c = make_client(bearer=sent, token=None)
        assert c.post("/runs", json={"experiment": "racing"}).status_code == 401
        assert c.post("/runs/1/cancel").status_code == 401
        assert c.post("/studies/reward_weights/trials", json={"n": 1}).status_code == 401
    assert make_client(token="").post("/runs", json={"experiment": "racing"}).status_code == 401
