"""A recipe's stage runs in the store: waiting → queued when the parent succeeds, cancelled with the reason when
a stage fails or the recipe is cancelled, retried by `platform train --resume`; on SQLite and PostgreSQL.
"""

from __future__ import annotations

import pytest

from racelab.runs import RunStore


@pytest.fixture(params=["sqlite", pytest.param("postgresql", marks=pytest.mark.slow)])  # a PostgreSQL server
def store(request, tmp_path):
    if request.param == "sqlite":
        return RunStore(f"sqlite:///{tmp_path / 'runs.db'}")
    url = request.getfixturevalue("postgres_url")
    s = RunStore(url)
    with s.engine.begin() as conn:
        conn.exec_driver_sql("DELETE FROM racelab_runs")
    return s


def recipe(store: RunStore, names=("explore", "settle", "polish")):
    stages = [{"name": n, "config": {"stage": n}, "stage": {"name": n, "index": i, "count": len(names)}}
              for i, n in enumerate(names)]
    return store.create_recipe(name="r", seed=0, stages=stages, git_commit="test")


def test_stages_wait_for_their_parent_and_name_it_and_the_root(store):
    runs = recipe(store)
    assert [r.status for r in runs] == ["queued", "waiting", "waiting"]
    assert [r.parent_id for r in runs] == [None, runs[0].id, runs[1].id]
    assert {r.root_id for r in runs} == {runs[0].id}
    assert [r.name for r in runs] == ["r-explore", "r-settle", "r-polish"]
    # only the first stage can be claimed; its success queues the next one, not the one after
    claimed = store.claim_next("w")
    assert claimed.id == runs[0].id and store.claim_next("w2") is None
    assert store.finish(claimed.id, "w", status="succeeded", results={"three_lap_time_s": 16.0})
    assert [store.get(r.id).status for r in runs] == ["succeeded", "queued", "waiting"]
    assert store.lineage(runs[1].id) == {
        "parent_id": runs[0].id, "children": [runs[2].id], "root_id": runs[0].id, "stage": "settle",
        "stages": [{"id": r.id, "stage": n, "status": s, "iterations": [None, None], "three_lap_time_s": t}
                   for r, n, s, t in zip(runs, ("explore", "settle", "polish"), ("succeeded", "queued", "waiting"),
                                         (16.0, None, None), strict=True)]}


def test_a_failed_stage_cancels_the_later_ones_with_the_reason(store):
    runs = recipe(store)
    store.finish(store.claim_next("w").id, "w", status="succeeded")
    second = store.claim_next("w")
    store.finish(second.id, "w", status="failed", error="boom")
    first, second, third = (store.get(r.id) for r in runs)
    assert (first.status, second.status, third.status) == ("succeeded", "failed", "cancelled")
    assert third.error == f"cancelled: stage 'settle' (run {second.id}) failed"
    # retrying the failed stage lets the cancelled ones wait again; the finished one is untouched
    store.retry(second.id)
    assert [store.get(r.id).status for r in runs] == ["succeeded", "queued", "waiting"]
    assert store.get(first.id).finished_at == first.finished_at


def test_cancelling_the_root_cancels_the_whole_recipe(store):
    runs = recipe(store)
    store.request_cancel(runs[0].id)
    assert [store.get(r.id).status for r in runs] == ["cancelled"] * 3
    # a running stage is flagged, the waiting ones after it end at once
    runs = recipe(store)
    store.finish(store.claim_next("w").id, "w", status="succeeded")
    running = store.claim_next("w")
    store.request_cancel(runs[0].id)
    assert store.get(running.id).status == "running" and store.cancel_requested(running.id)
    assert store.get(runs[2].id).status == "cancelled"
    assert store.get(runs[0].id).status == "succeeded"


def test_a_stale_stage_that_used_its_attempts_fails_and_cancels_the_rest(store):
    runs = recipe(store, ("a", "b"))
    store.claim_next("w")
    assert store.reap_stale(timeout_s=-1, max_attempts=1) == [runs[0].id]
    assert [store.get(r.id).status for r in runs] == ["failed", "cancelled"]


def test_a_retry_refuses_a_run_another_process_is_performing(store):
    (run,) = recipe(store, ("only",))
    store.claim_next("w")
    with pytest.raises(RuntimeError, match="being performed"):
        store.retry(run.id)
    assert store.retry(run.id, fresh_s=-1).status == "queued"


def test_foreground_runs_and_population_members_are_claimed_by_no_worker(store):
    store.create_run(name="fg", config={}, seed=0, git_commit="t", owner="foreground:/tmp/x")
    members = store.create_population(members=[{"name": f"m{k}", "config": {}, "seed": k} for k in range(2)],
                                      git_commit="t", owner="study:s")
    shared = store.create_run(name="shared", config={}, seed=0, git_commit="t")
    assert store.claim_next("w").id == shared.id
    assert store.claim_next("w") is None and store.claim_next("w", owner="study:s") is None
    # a population's members only by the process that trains them (it claims each by its id)
    assert store.claim_next("pop", run_id=members[1].id).id == members[1].id


def test_an_interrupted_recipe_is_queued_again_with_its_later_stages_waiting(store):
    """A search or report stopped by Ctrl-C cancels its pending runs; queued again, a recipe's first stage
    is queued and its later stages wait for their parent again (not queued beside it)."""
    from racelab.runs.store import INTERRUPTED

    runs = recipe(store)
    claimed = store.claim_next("w")
    assert store.finish(claimed.id, "w", status="succeeded", results={})
    assert store.cancel_pending(run_ids=[r.id for r in runs], reason=f"{INTERRUPTED} the search was stopped") \
        == [runs[1].id, runs[2].id]
    assert store.requeue_interrupted([r.id for r in runs]) == [runs[1].id, runs[2].id]
    assert [store.get(r.id).status for r in runs] == ["succeeded", "queued", "waiting"]
