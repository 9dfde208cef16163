"""Queueing a recipe through the API, and the lineage GET /runs/{id} shows."""

from __future__ import annotations

import pytest

from tests.api.conftest import start_server

#: Every test here starts processes: a `platform serve` process.
pytestmark = pytest.mark.slow


def test_a_recipe_is_queued_as_one_run_per_stage_with_its_lineage(tmp_path):
    s = start_server(tmp_path, embedded=0)
    try:
        c = s.client()
        body = {"recipe": "powerloop-short", "seed": 3,
                "overrides": {"env.num_envs": 8, "train.stages.0.iterations": 2, "train.stages.1.iterations": 1}}
        r = c.post("/runs", json=body)
        assert r.status_code == 201, r.text
        root = r.json()
        assert root["stage"]["name"] == "explore" and root["status"] == "queued" and root["root_id"] == root["id"]
        (child_id,) = root["children"]
        child = c.get(f"/runs/{child_id}").json()
        assert child["status"] == "waiting" and child["parent_id"] == root["id"] and child["root_id"] == root["id"]
        assert child["stage"]["name"] == "settle" and child["stage"]["start_iteration"] == 2
        assert child["config"]["train"]["iterations"] == 3 and child["config"]["train"]["recipe_iterations"] == 3
        assert child["config"]["ppo"]["desired_kl"] == 0.01 and root["config"]["ppo"]["desired_kl"] == 0.03
        # cancelling the root cancels the recipe
        assert c.post(f"/runs/{root['id']}/cancel").json()["status"] == "cancelled"
        assert c.get(f"/runs/{child_id}").json()["status"] == "cancelled"
        # bad recipes: unknown name, a stage key that does not exist
        assert c.post("/runs", json={"recipe": "nope"}).status_code in (404, 422)
        bad = c.post("/runs", json={"recipe": "powerloop-short", "overrides": {"train.stages.1.iterations": 0}})
        assert bad.status_code == 422 and "iterations" in bad.text
    finally:
        s.proc.terminate()
        s.proc.wait(timeout=30)
