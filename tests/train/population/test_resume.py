"""Resuming a population: what a resume trains again, and what it leaves (no processes started here)."""

from __future__ import annotations

from racelab.runs.store import RunStore


def test_a_resume_before_the_first_checkpoint_starts_the_live_members_again(tmp_path):
    """A member pruned (or failed) before the population's first checkpoint, then the process killed: the
    resume trains the live members from iteration 0, without the stopped attempt's rows."""
    import json as json_

    from racelab.run_layout import MEMBER_PRUNED
    from racelab.train.population import train_population
    from tests.train.population.conftest import tiny_member

    members = [tiny_member("a", 0, iterations=2), tiny_member("b", 1, iterations=2)]
    dirs = [tmp_path / "a", tmp_path / "b"]
    for d in dirs:
        d.mkdir()
    (dirs[0] / "metrics.csv").write_text("iteration,wall_s\n0,1.0\n")  # a row of the killed attempt
    (dirs[1] / MEMBER_PRUNED).write_text(json_.dumps({"iteration": 0}))
    summaries = train_population(members, dirs, resume=True, log=lambda _line: None)
    assert summaries[1]["pruned_at"] == 0 and "error" not in summaries[0]
    rows = (dirs[0] / "metrics.csv").read_text().splitlines()[1:]
    assert [r.split(",")[0] for r in rows] == ["0", "1"]


def test_a_resume_leaves_a_member_cancelled_on_request_cancelled(tmp_path):
    from racelab.runs.population import resume_population, write_population_file
    from racelab.runs.store import INTERRUPTED

    store = RunStore(f"sqlite:///{tmp_path / 'runs.db'}")
    runs = store.create_population(members=[{"name": f"m{k}", "config": {}, "seed": k} for k in range(2)],
                                   git_commit="t")
    write_population_file(tmp_path / "pop", store, "pop", runs)
    store.request_cancel(runs[0].id)  # the user's
    store.cancel_pending(run_ids=[runs[1].id], reason=f"{INTERRUPTED} the search was stopped")  # a Ctrl-C's
    assert [r.status for r in resume_population(store, tmp_path / "pop")] == ["cancelled", "queued"]
