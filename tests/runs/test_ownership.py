"""Queue ownership: a command's embedded worker performs only the runs it queued; cancelling and deleting
runs; an interrupted search cancels its runs and the same search queues them again.
"""

from __future__ import annotations

import types

import pytest
import yaml
from typer.testing import CliRunner

from racelab.cli import app
from racelab.runs import RunStore, Worker
from racelab.runs.store import INTERRUPTED


@pytest.fixture(params=["sqlite", pytest.param("postgresql", marks=pytest.mark.slow)])  # a PostgreSQL server
def store(request, tmp_path):
    if request.param == "sqlite":
        return RunStore(f"sqlite:///{tmp_path / 'runs.db'}")
    url = request.getfixturevalue("postgres_url")
    from sqlalchemy import create_engine, text

    with create_engine(url).begin() as conn:
        conn.execute(text("DROP TABLE IF EXISTS racelab_runs"))
    return RunStore(url)


def _run(store, name, owner=None, **kw):
    return store.create_run(name=name, config={"train": {"iterations": 10}}, seed=0, owner=owner, git_commit="x", **kw)


@pytest.mark.slow
def test_an_embedded_worker_performs_only_its_own_runs(tmp_path, store, sleeping_children):
    a = _run(store, "a", owner="study:a")
    b = _run(store, "b", owner="study:b")
    anyone = _run(store, "c")
    mine = Worker(store, slots=3, workspace=tmp_path / "ws", owner="study:a", heartbeat_s=0.2)
    try:
        mine.poll()
        assert set(mine.children) == {a.id}
        assert store.get(b.id).status == store.get(anyone.id).status == "queued"
        assert not mine._store_idle()  # its own run is running
        # The whole queue's worker (platform worker, serve) takes the others.
        everyone = Worker(store, slots=3, workspace=tmp_path / "ws", heartbeat_s=0.2)
        try:
            everyone.poll()
            assert set(everyone.children) == {b.id, anyone.id}
        finally:
            everyone.stop()
            everyone.serve()
    finally:
        mine.stop()
        mine.serve()
    assert store.get(a.id).status == "queued"  # handed back when its worker stopped


def test_an_owned_worker_is_idle_when_its_owner_has_nothing_left(tmp_path, store):
    _run(store, "other", owner="study:b")
    w = Worker(store, workspace=tmp_path / "ws", owner="study:a")
    assert w._store_idle()  # another owner's queued run does not keep it waiting
    assert not Worker(store, workspace=tmp_path / "ws")._store_idle()


def test_cancel_pending_by_owner_and_queue_interrupted_runs_again(store):
    a1, a2 = _run(store, "a1", owner="study:a"), _run(store, "a2", owner="study:a")
    b = _run(store, "b", owner="study:b")
    store.claim_next("w", run_id=a2.id)
    cancelled = store.cancel_pending(owner="study:a", reason=f"{INTERRUPTED} stopped")
    assert cancelled == [a1.id]  # a2 is running: not touched
    assert store.get(a1.id).status == "cancelled" and store.get(b.id).status == "queued"
    with pytest.raises(ValueError):
        store.cancel_pending()
    plain = _run(store, "plain")
    store.request_cancel(plain.id)  # cancelled on request: not queued again by a resume
    old = _run(store, "old")  # a run of before owners
    assert store.requeue_interrupted([a1.id, plain.id, old.id], "study:a") == [a1.id]
    again = store.get(a1.id)
    assert again.status == "queued" and again.error is None and again.finished_at is None
    assert store.get(plain.id).status == "cancelled"
    assert store.get(old.id).owner == "study:a"  # adopted, so that the study's worker performs it


def test_delete_refuses_a_running_run_and_deletes_the_others(store):
    a, b = _run(store, "a"), _run(store, "b")
    store.claim_next("w", run_id=b.id)
    with pytest.raises(ValueError, match=f"run {b.id} is running"):
        store.delete([a.id, b.id])
    assert store.get(a.id) is not None  # nothing deleted
    with pytest.raises(ValueError, match="no run 999"):
        store.delete([999])
    assert [r.id for r in store.delete([a.id])] == [a.id] and store.get(a.id) is None


def test_runs_cancel_and_delete_commands(tmp_path):
    url = f"sqlite:///{tmp_path / 'cli.db'}"
    store = RunStore(url)
    q1 = _run(store, "q1", study="s")
    q2 = _run(store, "q2")
    running = _run(store, "r", study="s")
    store.claim_next("w", run_id=running.id)
    folder = tmp_path / "run-q2"
    folder.mkdir()
    (folder / "metrics.csv").write_text("iteration\n0\n")
    store.set_run_dir(q2.id, str(folder))
    cli = CliRunner()

    out = cli.invoke(app, ["runs", "cancel", "--db", url])
    assert out.exit_code == 2 and "run ids, --study NAME or --queued" in out.output
    out = cli.invoke(app, ["runs", "cancel", "--study", "s", "--db", url])
    assert out.exit_code == 0, out.output
    assert f"run {q1.id}: cancelled" in out.output and f"run {running.id}: running; its worker stops it" in out.output
    assert store.get(q1.id).status == "cancelled" and store.get(running.id).cancel_requested
    out = cli.invoke(app, ["runs", "cancel", "--queued", "--db", url])
    assert out.exit_code == 0 and f"cancelled 1 run(s) that had not started: {q2.id}" in out.output

    out = cli.invoke(app, ["runs", "delete", str(running.id), "--db", url])
    assert out.exit_code == 2 and "is running" in out.output and store.get(running.id) is not None
    out = cli.invoke(app, ["runs", "delete", str(q1.id), str(q2.id), "--files", "--db", url])
    assert out.exit_code == 0, out.output
    assert store.get(q1.id) is None and store.get(q2.id) is None and not folder.exists()
    assert f"removed {folder}" in out.output


TINY = {"env.num_envs": 4, "ppo.num_steps_per_env": 4, "ppo.num_mini_batches": 1, "train.iterations": 2}


def _tiny_study(folder):
    path = folder / "tinyint.yaml"
    path.write_text(yaml.safe_dump({
        "name": "tinyint", "base": "experiments/racing.yaml", "sampler": "random", "trials": 1,
        "space": {"env.reward.scales.gate": {"low": 10.0, "high": 100.0}},
        "evaluation": {"protocol": "flying", "num_envs": 2}, "presets": {"quick": {"overrides": TINY}},
    }))
    return path


@pytest.mark.slow
def test_an_interrupted_search_cancels_its_runs_and_resumes_them(tmp_path, monkeypatch, capsys, sleeping_children):
    from racelab.report.build import build_study_report
    from racelab.search import driver, runner
    from racelab.search.study import load_study

    monkeypatch.setenv("RACELAB_STUDIES", str(tmp_path))
    study_file = _tiny_study(tmp_path)
    store = RunStore(f"sqlite:///{tmp_path / 'db.sqlite'}")
    other = _run(store, "someone-elses")
    def sleep(_s):  # Ctrl-C once the embedded worker has started the trial's run
        raise KeyboardInterrupt

    monkeypatch.setattr(driver, "time", types.SimpleNamespace(sleep=sleep))  # the search loop's sleep only
    spec, _ = load_study(str(study_file))
    with pytest.raises(KeyboardInterrupt):
        runner.run_search(spec, store=store, preset="quick", workspace=tmp_path / "ws", poll_s=0.01)
    assert len(sleeping_children) == 1  # its own run only, not the other owner's
    runs, _ = store.list(study="tinyint")
    assert len(runs) == 1 and runs[0].status == "cancelled" and runs[0].error.startswith(INTERRUPTED)
    assert runs[0].owner == "study:tinyint" and store.get(other.id).status == "queued"
    err = capsys.readouterr().err
    assert "interrupted: cancelled 1 run(s)" in err and "run the same command again to resume" in err

    page = build_study_report(store, "tinyint", tmp_path / "study.html").read_text()
    assert ">interrupted<" in page and ">running<" not in page

    # The same search again: the interrupted trial's run is queued again (and interrupted again here).
    spec, _ = load_study(str(study_file))
    with pytest.raises(KeyboardInterrupt):
        runner.run_search(spec, store=store, preset="quick", embedded_worker=False, poll_s=0.01)
    assert "queued again (interrupted before)" in capsys.readouterr().out
    assert store.list(study="tinyint")[1] == 1  # no new trial: the same one goes on


class _PrunedTrial:
    number = 0

    def report(self, value, step):
        self.reported = (value, step)

    def should_prune(self):
        return True


class _Study:
    def tell(self, trial, **kwargs):
        self.told = kwargs


def test_a_pruned_trial_cancels_its_queued_runs(store):
    from racelab.search.runner import _Pending, settle_trial

    running, waiting = _run(store, "t0-s0", study="s", trial=0), _run(store, "t0-s1", study="s", trial=0)
    store.claim_next("w", run_id=running.id)
    store.heartbeat(running.id, "w", {"iteration": 5, "Episode/gates_passed": 0.5})
    study = _Study()
    state = settle_trial(study, 0, _Pending(_PrunedTrial(), [running.id, waiting.id], {}), store)
    assert state == "pruned" and study.told["state"].name == "PRUNED"
    assert store.get(waiting.id).status == "cancelled"  # queued: cancelled at once
    assert store.get(running.id).cancel_requested  # running: its worker stops it


def test_a_trial_whose_runs_were_interrupted_stays_open_for_the_search_to_resume(store):
    from racelab.search.runner import _Pending, settle_trial

    r = _run(store, "t0-s0", study="s", trial=0, owner="study:s")
    store.cancel_pending(owner="study:s", reason=f"{INTERRUPTED} the search was stopped")
    study = _Study()
    assert settle_trial(study, 0, _Pending(_PrunedTrial(), [r.id], {}), store) is None  # not failed
    assert not hasattr(study, "told")


@pytest.mark.slow
def test_an_interrupted_code_search_cancels_its_candidates_and_resumes_them(tmp_path, monkeypatch, capsys,
                                                                            sleeping_children):
    from racelab.search import driver
    from racelab.search.code_search import CodePreset, CodeSearch, load_code_study
    from racelab.search.study import Evaluation

    spec, _ = load_code_study("reward_code")
    spec.presets["tiny"] = CodePreset(evaluation=Evaluation(num_envs=2), overrides=TINY)
    store = RunStore(f"sqlite:///{tmp_path / 'db.sqlite'}")
    other = _run(store, "someone-elses", owner="report:ablations")

    def sleep(_s):
        raise KeyboardInterrupt

    monkeypatch.setattr(driver, "time", types.SimpleNamespace(sleep=sleep))
    with pytest.raises(KeyboardInterrupt):
        CodeSearch(spec, store=store, preset="tiny", rounds=1, samples=2, workspace=tmp_path / "ws").run()
    runs, total = store.list(study="reward_code")
    assert total == 2 and len(sleeping_children) == 1  # one slot, its own candidates only
    assert all(r.status == "cancelled" and r.error.startswith(INTERRUPTED) and r.owner == "study:reward_code"
               for r in runs)
    assert store.get(other.id).status == "queued"
    assert "run the same command again to resume" in capsys.readouterr().err
    with pytest.raises(KeyboardInterrupt):
        CodeSearch(spec, store=store, preset="tiny", rounds=1, samples=2, embedded_worker=False).run()
    assert "queued again (interrupted before)" in capsys.readouterr().out
    assert store.list(study="reward_code")[1] == 2  # the same candidates, not new ones
