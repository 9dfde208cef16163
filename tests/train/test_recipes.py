"""Training recipes: stage plans and their errors, stage transitions, ρ over the recipe, lineage in the store,
`platform train` of a recipe in the foreground, kill -9 in a stage and --resume, and a worker performing one.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import yaml

from racelab.config import ConfigError, load_config
from racelab.runs import RunStore, Worker
from racelab.train.recipe import plan_recipe, start_stage, store_stages
from racelab.train.trainer import latest_checkpoint, train

ROOT = Path(__file__).resolve().parents[2]
TINY = {"env": {"num_envs": 8}, "ppo": {"num_steps_per_env": 8, "num_mini_batches": 2, "num_learning_epochs": 1}}


def recipe_file(tmp_path: Path, stages: list[dict], name: str = "recipe.yaml", **extra) -> Path:
    body = {"base": str(ROOT / "experiments" / "racing.yaml"), **TINY, "train": {"save_interval": 1, "stages": stages}}
    for key, value in extra.items():
        body[key] = value
    path = tmp_path / name
    path.write_text(yaml.safe_dump(body, sort_keys=False))
    return path


def cli(*args: str, cwd: Path, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "racelab.cli", *args], capture_output=True, text=True, cwd=cwd,
                          **kwargs)


def metrics(run_dir: Path) -> list[dict]:
    with (run_dir / "metrics.csv").open() as f:
        return list(csv.DictReader(f))


# ---------------------------------------------------------------------------------------------- plans and errors


def test_a_plan_gives_each_stage_its_overrides_its_end_and_the_recipes_length(tmp_path):
    path = recipe_file(tmp_path, [
        {"name": "explore", "iterations": 30, "overrides": {"ppo.desired_kl": 0.03}},
        {"name": "settle", "iterations": 5, "overrides": {"env.num_envs": 16}},
        {"name": "polish", "iterations": 4, "learning_rate": 5e-5, "action_std_scale": 0.5},
    ])
    cfg = load_config(path)
    assert cfg.train.iterations == 39
    plans = plan_recipe(cfg, origin=str(path))
    assert [(p.name, p.start_iteration, p.end_iteration) for p in plans] == [
        ("explore", 0, 30), ("settle", 30, 35), ("polish", 35, 39)]
    assert [p.config.train.iterations for p in plans] == [30, 35, 39]
    assert {p.config.train.recipe_iterations for p in plans} == {39}
    # each stage's overrides apply to the recipe's configuration, not to the stage before
    assert [p.config.ppo.desired_kl for p in plans] == [0.03, 0.01, 0.01]
    assert [p.config.env.num_envs for p in plans] == [8, 16, 8]
    assert plans[2].transition["learning_rate"] == 5e-5 and plans[2].transition["action_std_scale"] == 0.5
    assert all(not p.config.train.stages for p in plans)


def test_a_config_without_stages_is_one_plain_stage():
    cfg = load_config(ROOT / "experiments" / "racing.yaml")
    (plan,) = plan_recipe(cfg)
    assert plan.config is cfg and plan.config.train.recipe_iterations is None and plan.transition == {}


@pytest.mark.parametrize(("stage", "expected"), [
    ({"name": "b", "iterations": 2, "overrides": {"env.reward.w_gat": 3}},
     ["train.stages.1 ('b')", "env.reward.w_gat: unknown key", "did you mean env.reward.scales.gate"]),
    ({"name": "b", "iterations": 0}, ["train.stages.1.iterations", "positive"]),
    ({"name": "b", "iterations": 2, "overrides": {"ppo.actor_hidden_dims": [64, 64]}},
     ["train.stages.1 ('b')", "ppo.actor_hidden_dims", "network shape"]),
    ({"name": "b", "iterations": 2, "overrides": {"train.iterations": 9}},
     ["train.stages.1 ('b')", "train.iterations"]),
    ({"name": "b", "iterations": 2, "critic": "new"}, ["train.stages.1 ('b')", "critic_warmup"]),
    ({"name": "b", "iterations": 2, "critic_warmup": 2}, ["train.stages.1 ('b')", "less than the stage's iterations"]),
    ({"name": "a", "iterations": 2}, ["stage names must differ"]),
])
def test_bad_stages_are_refused_naming_the_file_the_stage_and_the_key(tmp_path, stage, expected):
    path = recipe_file(tmp_path, [{"name": "a", "iterations": 2}, stage])
    with pytest.raises(ConfigError) as err:
        plan_recipe(load_config(path), origin=str(path))
    for part in [str(path), *expected]:
        assert part in str(err.value)


def test_the_first_stage_cannot_take_over_a_previous_one(tmp_path):
    path = recipe_file(tmp_path, [{"name": "a", "iterations": 3, "learning_rate": 1e-4}])
    with pytest.raises(ConfigError, match=r"train.stages.0 \('a'\): learning_rate: the first stage"):
        plan_recipe(load_config(path), origin=str(path))


def test_a_recipe_that_sets_a_different_total_is_refused(tmp_path):
    path = tmp_path / "r.yaml"
    path.write_text(yaml.safe_dump({"train": {"iterations": 10, "stages": [{"name": "a", "iterations": 3}]}}))
    with pytest.raises(ConfigError, match=r"train.iterations \(10\) is not the sum"):
        load_config(path)


def test_a_stage_whose_parent_checkpoint_is_missing_says_so(tmp_path):
    cfg = plan_recipe(load_config(recipe_file(tmp_path, [{"name": "a", "iterations": 2},
                                                          {"name": "b", "iterations": 2}])))[1].config
    with pytest.raises(FileNotFoundError, match="parent run's directory"):
        start_stage(tmp_path / "gone", tmp_path / "stage", cfg, {})
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no readable model_<k>.pt"):
        start_stage(tmp_path / "empty", tmp_path / "stage", cfg, {})


# ---------------------------------------------------------------------------------------------- training


@pytest.mark.slow
def test_a_one_stage_recipe_trains_exactly_as_the_plain_configuration(tmp_path):
    plain_cfg = load_config(recipe_file(tmp_path, [{"name": "only", "iterations": 3}]))
    (plan,) = plan_recipe(plain_cfg)
    plain = load_config(ROOT / "experiments" / "racing.yaml",
                        {"env.num_envs": 8, "ppo.num_steps_per_env": 8, "ppo.num_mini_batches": 2,
                         "ppo.num_learning_epochs": 1, "train.iterations": 3, "train.save_interval": 1})
    train(plain, tmp_path / "plain")
    path = recipe_file(tmp_path, [{"name": "only", "iterations": 3}])
    out = cli("train", "--config", str(path), "--run-dir", str(tmp_path / "recipe"), "--db",
              f"sqlite:///{tmp_path / 'db.sqlite'}", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert plan.config.train.recipe_iterations == 3
    a, b = metrics(tmp_path / "plain"), metrics(tmp_path / "recipe")
    loss_columns = [c for c in a[0] if c.startswith("Loss/")] + ["learning_rate", "mean_reward"]
    assert loss_columns and [[r[c] for c in loss_columns] for r in a] == [[r[c] for c in loss_columns] for r in b]
    wa = torch.load(latest_checkpoint(tmp_path / "plain"), weights_only=False)
    wb = torch.load(latest_checkpoint(tmp_path / "recipe"), weights_only=False)
    for part in ("actor_state_dict", "critic_state_dict"):
        for key, value in wa[part].items():
            assert torch.equal(value, wb[part][key]), (part, key)


@pytest.fixture(scope="module")
def trained_recipe(tmp_path_factory):
    """A three-stage recipe trained by `platform train` in the foreground (one database, one folder)."""
    tmp = tmp_path_factory.mktemp("recipe")
    curriculum = {"stages": [{"until": 0.4, "unlocked": 1, "p0": 1.0}, {"until": 1.0, "unlocked": 7, "p0": 0.35}]}
    path = recipe_file(tmp, [
        {"name": "explore", "iterations": 2, "overrides": {"ppo.desired_kl": 0.03}},
        {"name": "settle", "iterations": 2, "overrides": {"env.num_envs": 16}},
        {"name": "polish", "iterations": 1, "learning_rate": 5e-5, "action_std_scale": 0.5,
         "overrides": {"ppo.schedule": "fixed"}},
    ], env={**TINY["env"], "curriculum": curriculum})
    db = f"sqlite:///{tmp / 'runs.db'}"
    out = cli("train", "--config", str(path), "--run-dir", str(tmp / "folder"), "--db", db, cwd=tmp)
    assert out.returncode == 0, out.stderr
    return tmp, out, RunStore(db)


@pytest.mark.slow
def test_platform_train_performs_every_stage_as_a_run_with_its_lineage(trained_recipe):
    tmp, out, store = trained_recipe
    runs = sorted(store.list()[0], key=lambda r: r.id)
    assert [r.stage_name for r in runs] == ["explore", "settle", "polish"]
    assert all(r.status == "succeeded" and r.results and "train" in r.results for r in runs)
    assert [r.parent_id for r in runs] == [None, runs[0].id, runs[1].id]
    assert {r.root_id for r in runs} == {runs[0].id}
    assert store.lineage(runs[1].id)["children"] == [runs[2].id]
    assert [s["stage"] for s in store.lineage(runs[2].id)["stages"]] == ["explore", "settle", "polish"]
    # one progress line per iteration, naming the stage
    for stage, its in (("explore", (1, 2)), ("settle", (3, 4)), ("polish", (5,))):
        for it in its:
            assert f"[{stage}] it     {it}/" in out.stdout
    assert "done: 5 iterations" in out.stdout
    record = json.loads((tmp / "folder" / "recipe.json").read_text())
    assert record["runs"] == [r.id for r in runs]
    shown = cli("runs", "show", str(runs[1].id), "--db", store.url, cwd=tmp)
    lineage = json.loads(shown.stdout)["lineage"]
    assert lineage["parent_id"] == runs[0].id and lineage["children"] == [runs[2].id]
    assert lineage["stage"] == "settle"
    listed = cli("runs", "list", "--db", store.url, cwd=tmp).stdout
    assert f"settle ({runs[0].id})" in listed


@pytest.mark.slow
def test_each_stage_goes_on_from_its_parent_with_its_transition(trained_recipe):
    tmp, _, store = trained_recipe
    folder = tmp / "folder"
    explore, settle, polish = folder / "1-explore", folder / "2-settle", folder / "3-polish"
    assert json.loads((settle / "fork.json").read_text())["iteration"] == 1  # explore's last (0-based)
    fork = json.loads((polish / "fork.json").read_text())
    assert fork["learning_rate"] == 5e-5 and fork["action_std_scale"] == 0.5
    parent_std = torch.load(settle / "model_3.pt", weights_only=False)["actor_state_dict"]["distribution.std_param"]
    assert fork["action_std"] == pytest.approx((0.5 * parent_std).tolist())
    # the last stage's curve is the whole recipe's: every stage's rows, in order
    rows = metrics(polish)
    assert [int(r["iteration"]) for r in rows] == [0, 1, 2, 3, 4]
    assert [float(r["learning_rate"]) for r in rows][-1] == pytest.approx(5e-5)
    assert load_config(settle / "config.yaml").env.num_envs == 16
    assert load_config(polish / "config.yaml").env.num_envs == 8
    assert len(metrics(explore)) == 2


@pytest.mark.slow
def test_the_curriculum_counts_over_the_whole_recipe(trained_recipe):
    tmp, _, _ = trained_recipe
    # ρ = k / 5: the first curriculum stage (1) holds while ρ < 0.4, i.e. iterations 0 and 1 (with explore's own
    # 2 iterations as the denominator it would have ended after iteration 0)
    stages = [int(float(r["Curriculum/stage"])) for r in metrics(tmp / "folder" / "3-polish")]
    assert stages == [1, 1, 2, 2, 2]


def _newest_readable_iteration(run_dir: Path) -> int:
    """The iteration of the newest checkpoint of `run_dir` that loads (what a resume goes on from)."""
    for path in sorted(run_dir.glob("model_*.pt"), key=lambda p: int(p.stem.split("_")[1]), reverse=True):
        try:
            return int(torch.load(path, weights_only=False)["iter"])
        except Exception:  # noqa: BLE001 - written in part when the process was killed (RuntimeError, EOFError, …)
            continue
    raise AssertionError(f"no readable checkpoint in {run_dir}")


@pytest.mark.slow
def test_a_kill_in_the_middle_of_stage_two_resumes_where_it_stopped(tmp_path):
    path = recipe_file(tmp_path, [{"name": "first", "iterations": 2}, {"name": "second", "iterations": 40}])
    db = f"sqlite:///{tmp_path / 'runs.db'}"
    folder = tmp_path / "folder"
    proc = subprocess.Popen([sys.executable, "-m", "racelab.cli", "train", "--config", str(path), "--run-dir",
                             str(folder), "--db", db], cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    second = folder / "2-second"
    deadline = time.time() + 300
    while time.time() < deadline:
        if (second / "metrics.csv").exists() and len(metrics(second)) >= 5 and latest_checkpoint(second):
            break
        assert proc.poll() is None, proc.stdout.read()
        time.sleep(0.5)
    else:
        pytest.fail("stage 2 did not get going")
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    store = RunStore(db)
    first_run, second_run = sorted(store.list()[0], key=lambda r: r.id)
    assert first_run.status == "succeeded" and second_run.status == "running"  # killed: no one said otherwise
    first_finished = first_run.finished_at
    stopped_at = _newest_readable_iteration(second)  # the kill may have cut the newest checkpoint short
    out = cli("train", "--resume", str(folder), cwd=tmp_path)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "first: run" in out.stdout and "already done" in out.stdout
    assert f"resuming {second} from model_{stopped_at}.pt" in out.stdout
    first_run, second_run = sorted(store.list()[0], key=lambda r: r.id)
    assert first_run.finished_at == first_finished and second_run.status == "succeeded"
    assert second_run.attempts == 2
    assert [int(r["iteration"]) for r in metrics(second)] == list(range(42))


@pytest.mark.slow
def test_a_failed_stage_cancels_the_rest_with_the_reason_and_keeps_what_finished(tmp_path):
    path = recipe_file(tmp_path, [{"name": "first", "iterations": 1}, {"name": "second", "iterations": 1},
                                  {"name": "third", "iterations": 1}])
    db = f"sqlite:///{tmp_path / 'runs.db'}"
    folder = tmp_path / "folder"
    # the second stage's configuration names a track file that goes away before it starts
    track = tmp_path / "track.yaml"
    track.write_text((ROOT / "experiments" / "tracks" / "powerloop.yaml").read_text())
    body = yaml.safe_load(path.read_text())
    body["train"]["stages"][1]["overrides"] = {"env.track": str(track)}
    path.write_text(yaml.safe_dump(body))
    proc = subprocess.Popen([sys.executable, "-m", "racelab.cli", "train", "--config", str(path), "--run-dir",
                             str(folder), "--db", db], cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    deadline = time.time() + 300
    while not (folder / "recipe.json").exists() and time.time() < deadline:
        time.sleep(0.1)
    track.unlink()
    output, _ = proc.communicate(timeout=300)
    assert proc.returncode != 0
    store = RunStore(db)
    first, second, third = sorted(store.list()[0], key=lambda r: r.id)
    assert first.status == "succeeded" and second.status == "failed" and third.status == "cancelled"
    assert f"stage 'second' (run {second.id}) failed" in third.error
    assert (folder / "1-first" / "policy.pt").is_file()


@pytest.mark.slow
def test_a_worker_performs_a_queued_recipe_stage_after_stage(tmp_path):
    store = RunStore(f"sqlite:///{tmp_path / 'runs.db'}")
    path = recipe_file(tmp_path, [{"name": "a", "iterations": 1}, {"name": "b", "iterations": 1,
                                                                   "overrides": {"ppo.desired_kl": 0.02}}])
    plans = plan_recipe(load_config(path))
    runs = store.create_recipe(name="w", seed=0, stages=store_stages(plans))
    assert [r.status for r in runs] == ["queued", "waiting"]
    Worker(store, workspace=tmp_path / "ws", heartbeat_s=0.2).serve(until_idle=True, poll_s=0.2)
    a, b = (store.get(r.id) for r in runs)
    assert a.status == b.status == "succeeded", (a.error, b.error)
    fork = json.loads((Path(b.run_dir) / "fork.json").read_text())
    assert fork["source"] == str(Path(a.run_dir).resolve())
    assert [int(r["iteration"]) for r in metrics(Path(b.run_dir))] == [0, 1]
