"""A CPU smoke training: runs, checkpoints, resumes, exports, and evaluates."""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from racelab.config import ConfigError, RaceConfig, load_config
from racelab.train.evaluate import evaluate
from racelab.train.trainer import check_rsl_rl_version, latest_checkpoint, train


def tiny(iterations: int = 2) -> RaceConfig:
    cfg = RaceConfig()
    cfg.env.num_envs = 8
    cfg.ppo.num_steps_per_env = 8
    cfg.ppo.num_mini_batches = 2
    cfg.train.iterations = iterations
    cfg.train.save_interval = 1
    return cfg


def test_smoke_training_saves_reloads_and_resumes(tmp_path):
    run = tmp_path / "run"
    summary = train(tiny(2), run)
    assert summary["iterations"] == 2 and summary["env_steps"] == 2 * 8 * 8
    assert latest_checkpoint(run).name == "model_1.pt"
    assert (run / "policy.pt").is_file() and (run / "config.yaml").is_file()
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    assert [int(r["iteration"]) for r in rows] == [0, 1]
    ckpt = torch.load(run / "model_1.pt", weights_only=False)
    assert {"actor_state_dict", "critic_state_dict", "optimizer_state_dict", "iter"} <= set(ckpt)
    # Resume to 4 iterations: continues from iteration 2, keeps the CSV.
    summary = train(tiny(4), run, resume=True)
    assert summary["start_iteration"] == 2
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    assert [int(r["iteration"]) for r in rows] == [0, 1, 2, 3]
    assert latest_checkpoint(run).name == "model_3.pt"
    with pytest.raises(FileExistsError):
        train(tiny(2), run)
    # The exported policy flies (badly) under every protocol and reports by the named protocol.
    policy = torch.jit.load(str(run / "policy.pt"))
    assert policy(torch.zeros(3, 36)).shape == (3, 4)
    for protocol, n in (("flying", 1), ("race", 1), ("robust", 4)):
        r = evaluate(run, protocol=protocol, num_envs=n, trajectory_path=tmp_path / f"{protocol}.npz")
        assert r.protocol == protocol and r.num_envs == n and 0.0 <= r.success_rate <= 1.0
        traj = np.load(tmp_path / f"{protocol}.npz")
        steps = r.steps
        assert traj["positions"].shape == traj["velocities"].shape == (steps + 1, n, 3)
        assert traj["actions"].shape == (steps, n, 4)
        acts = traj["actions"][~np.isnan(traj["actions"])]
        assert acts.size > 0 and np.abs(acts).max() <= 1.0
        # The recorded velocities are the ones the positions integrate (trapezoid over a 20 ms step).
        pos, vel = traj["positions"][:, 0], traj["velocities"][:, 0]
        ok = ~np.isnan(pos[1:, 0])
        moved, trapezoid = (pos[1:] - pos[:-1])[ok], (0.01 * (vel[1:] + vel[:-1]))[ok]
        assert np.nanmax(np.abs(vel)) > 0.05
        assert np.median(np.abs(moved - trapezoid)) < 0.1 * np.median(np.abs(moved)) + 1e-5


def test_a_training_checkpoint_evaluates_as_the_policy_exported_from_it(tmp_path):
    """`platform eval RUN/model_<k>.pt`: the checkpoint's actor, built from the run's config, is the policy
    `train` exports (same outputs, same flight); a file that is neither is refused by name."""
    from racelab.train.evaluate import checkpoint_actor

    run = tmp_path / "run"
    train(tiny(2), run)
    exported = torch.jit.load(str(run / "policy.pt"))
    rebuilt = checkpoint_actor(run / "model_1.pt", load_config(run / "config.yaml"))
    obs = torch.randn(64, 36)
    assert torch.equal(rebuilt(obs), exported(obs))
    by_file = evaluate(run / "model_1.pt", protocol="race", trajectory_path=tmp_path / "a.npz")
    by_policy = evaluate(run, protocol="race", trajectory_path=tmp_path / "b.npz")
    assert by_file.steps == by_policy.steps and by_file.gates_passed_mean == by_policy.gates_passed_mean
    assert np.array_equal(np.load(tmp_path / "a.npz")["positions"], np.load(tmp_path / "b.npz")["positions"],
                          equal_nan=True)
    (run / "notes.pt").write_bytes(b"not a model")
    with pytest.raises(FileNotFoundError, match="neither a TorchScript policy nor a training checkpoint"):
        evaluate(run / "notes.pt", trajectory_path=tmp_path / "c.npz")
    torch.save({"iter": 3}, run / "other.pt")
    with pytest.raises(FileNotFoundError, match="actor_state_dict"):
        evaluate(run / "other.pt", trajectory_path=tmp_path / "d.npz")


def test_config_errors_name_the_file_and_the_key(tmp_path):
    f = tmp_path / "bad.yaml"
    f.write_text("env:\n  reward:\n    w_gaet: 1.0\n")
    with pytest.raises(ConfigError, match=r"bad.yaml: env.reward.w_gaet: unknown key"):
        load_config(f)
    f.write_text("env:\n  reward:\n    progress: spiral\n")
    with pytest.raises(ConfigError, match=r"env.reward.progress: .*'global' or 'projection'"):
        load_config(f)
    f.write_text("ppo:\n  gamma: 2\n")
    with pytest.raises(ConfigError, match=r"ppo.gamma"):
        load_config(f)


def test_shipped_experiment_is_the_default_config():
    assert load_config("experiments/racing.yaml") == RaceConfig()


@pytest.mark.slow
def test_cli_train_and_eval_end_to_end(tmp_path):
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text("env:\n  num_envs: 8\nppo:\n  num_steps_per_env: 8\n  num_mini_batches: 2\n")
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "racelab.cli"]
    out = subprocess.run([*cmd, "train", "--config", str(cfg), "--iterations", "2", "--run-dir", str(run),
                          "--set", "env.reward.w_time=-0.25", "--set", "ppo.update=rsl_rl"],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    assert "it     2/2" in out.stdout and "done: 2 iterations" in out.stdout
    # The deprecated key of the time scale is read as its new key, with one warning line naming it.
    assert ("warning: --set: env.reward.w_time is deprecated; read as env.reward.scales.time (write that "
            "instead)\n") in out.stderr
    written = load_config(run / "config.yaml")
    assert written.env.reward.scales.time == -0.25 and written.ppo.update == "rsl_rl"
    assert "w_time" not in (run / "config.yaml").read_text()
    out = subprocess.run([*cmd, "train", "--config", str(cfg), "--set", "env.reward.w_tme=1"],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode != 0 and "env.reward.w_tme: unknown key (did you mean env.reward.scales.time?)" in out.stderr
    # Settling by fork: a new run from the last checkpoint with a changed key; errors name what is missing.
    out = subprocess.run([*cmd, "train", "--fork", str(run), "--iterations", "3"], capture_output=True, text=True)
    assert out.returncode != 0 and "--fork needs a new --run-dir" in out.stderr
    out = subprocess.run([*cmd, "train", "--fork", str(run), "--run-dir", str(tmp_path / "same")],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode != 0 and "must exceed" in out.stderr and "pass --iterations 3 or more" in out.stderr
    out = subprocess.run([*cmd, "train", "--fork", str(run), "--run-dir", str(tmp_path / "settle"), "--iterations",
                          "3", "--set", "ppo.desired_kl=0.005"], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    assert "forked" in out.stdout and "it     3/3" in out.stdout and "done: 3 iterations" in out.stdout
    settled = load_config(tmp_path / "settle" / "config.yaml")
    assert settled.ppo.desired_kl == 0.005 and settled.env.reward.scales.time == -0.25
    out = subprocess.run([*cmd, "eval", str(run), "--json"], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    for key in ("protocol", "three_lap_time_s", "success_rate", "gates_passed_mean", "num_envs"):
        assert key in result
    out = subprocess.run([*cmd, "eval", str(run), "--protocol", "sprint"], capture_output=True, text=True)
    assert out.returncode != 0 and "sprint" in out.stderr


def test_checkpoint_evaluation_keeps_the_best_and_leaves_training_unchanged(tmp_path):
    plain = train(tiny(4), tmp_path / "plain")
    cfg = tiny(4)
    cfg.train.eval_interval, cfg.train.eval_envs, cfg.train.eval_protocol = 3, 2, "robust"
    run = tmp_path / "evaluated"
    train(cfg, run)
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    evaluated = [int(r["iteration"]) for r in rows if r.get("Eval/objective")]
    assert evaluated == [2, 3]  # every 3 iterations, and after the last
    best = json.loads((run / "best.json").read_text())
    assert best["iteration"] in (3, 4) and best["evaluation"]["num_envs"] == 2
    assert torch.jit.load(str(run / "policy_best.pt"))(torch.zeros(1, 36)).shape == (1, 4)
    assert not (run / "policy_eval.pt").exists()
    # The evaluations draw from their own generators: the training itself is the same as without them.
    base = list(csv.DictReader((tmp_path / "plain" / "metrics.csv").open()))
    losses = [k for k in rows[0] if k.startswith("Loss/") and k != "Loss/learning_rate"]
    assert losses and [[r[k] for k in losses] for r in rows] == [[r[k] for k in losses] for r in base]
    assert plain["iterations"] == 4


def test_resume_skips_a_checkpoint_truncated_by_a_kill(tmp_path):
    """A run killed while a checkpoint was being written resumes from the one before it."""
    run = tmp_path / "run"
    train(tiny(3), run)
    good = (run / "model_2.pt").read_bytes()
    (run / "model_2.pt").write_bytes(good[: len(good) // 3])
    summary = train(tiny(4), run, resume=True)
    assert summary["start_iteration"] == 2
    assert (run / "model_2.pt.corrupt").is_file() and latest_checkpoint(run).name == "model_3.pt"


def test_random_episode_clock_spreads_a_fresh_runs_clocks(tmp_path, monkeypatch):
    """train.random_episode_clock: the fresh run's episodes start at spread clock values (rsl-rl draws them
    in learn()); switched off, a fresh run starts them all at zero."""
    from rsl_rl.runners import OnPolicyRunner

    clocks = []
    original = OnPolicyRunner.learn

    def learn(self, *args, **kwargs):
        original(self, num_learning_iterations=0, init_at_random_ep_len=kwargs["init_at_random_ep_len"])
        clocks.append(self.env.episode_length_buf.clone())  # as drawn, before the first step
        return original(self, *args, **kwargs)

    monkeypatch.setattr(OnPolicyRunner, "learn", learn)
    cfg = tiny(1)
    cfg.env.num_envs = 64
    cfg.train.random_episode_clock = False
    train(cfg, tmp_path / "fixed")
    cfg.train.random_episode_clock = True
    train(cfg, tmp_path / "random")
    assert int(clocks[0].max()) == 0
    assert len(set(clocks[1].tolist())) > 32 and int(clocks[1].max()) < 1500


def test_resume_drops_the_rows_after_the_last_checkpoint(tmp_path):
    """A run stopped between checkpoints trains those iterations again on resume: metrics.csv then holds
    each iteration once, with wall time and env steps cumulative over both parts."""
    run = tmp_path / "run"
    cfg = tiny(4)
    cfg.train.save_interval = 2  # rsl-rl saves model_0, model_2 and the final model_3
    train(cfg, run)
    (run / "model_3.pt").unlink()  # as if stopped during iteration 4: row 3 is written, its checkpoint not
    summary = train(tiny(5), run, resume=True)
    assert summary["start_iteration"] == 3
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    assert [int(r["iteration"]) for r in rows] == [0, 1, 2, 3, 4]
    steps = [int(float(r["env_steps"])) for r in rows]
    assert steps == [8 * 8 * (i + 1) for i in range(5)]
    walls = [float(r["wall_s"]) for r in rows]
    assert walls == sorted(walls)
    # TensorBoard hides the stopped run's events from iteration 3 on (the purge of the resumed writer).
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run))
    events.Reload()
    loss_tag = next(tag for tag in events.Tags()["scalars"] if tag.startswith("Loss/"))
    assert [e.step for e in events.Scalars(loss_tag)] == [0, 1, 2, 3, 4]


def test_progress_lines_show_a_dash_until_an_episode_has_ended(tmp_path, capsys):
    """Before any episode ends there are no episode statistics: the progress line says "-", not "nan"."""
    cfg = tiny(2)
    cfg.env.termination.episode_length_s = 0.3  # 15 steps: the first episodes end in iteration 2 (8 steps each)
    cfg.train.random_episode_clock = False  # all clocks from zero, so none ends in iteration 1
    train(cfg, tmp_path / "run")
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("it ")]
    assert len(lines) == 2 and "nan" not in "".join(lines)
    assert "reward        - | gates/ep     - | death    -" in lines[0]
    assert "gates/ep     -" not in lines[1] and "ETA" in lines[1]


def test_an_rsl_rl_lib_other_than_5x_is_refused_with_what_to_install():
    check_rsl_rl_version("5.5.1")  # the pinned series passes
    check_rsl_rl_version()  # and so does the installed one (pyproject pins <6)
    with pytest.raises(RuntimeError, match=r"rsl-rl-lib 6\.1\.0 is installed.*<6"):
        check_rsl_rl_version("6.1.0")


def test_fork_continues_a_run_under_a_changed_config_and_leaves_the_source(tmp_path):
    """Settling: a run forked at its last checkpoint trains on under another config in its own directory."""
    from racelab.train.trainer import fork_run

    source = tmp_path / "explore"
    train(tiny(2), source)
    before = sorted(p.name for p in source.iterdir())
    cfg = load_config(source / "config.yaml", {"ppo.desired_kl": 0.005, "train.iterations": 4})
    with pytest.raises(ValueError, match="must exceed"):
        fork_run(source, tmp_path / "short", load_config(source / "config.yaml"))
    with pytest.raises(FileExistsError):
        fork_run(source, source, cfg)
    settle = tmp_path / "settle"
    record = fork_run(source, settle, cfg)
    assert record["iteration"] == 1 and record["checkpoint"] == "model_1.pt"
    summary = train(cfg, settle, resume=True)
    assert summary["start_iteration"] == 2 and latest_checkpoint(settle).name == "model_3.pt"
    assert load_config(settle / "config.yaml").ppo.desired_kl == 0.005
    rows = list(csv.DictReader((settle / "metrics.csv").open()))
    assert [int(r["iteration"]) for r in rows] == [0, 1, 2, 3]
    assert float(rows[2]["wall_s"]) >= float(rows[1]["wall_s"])  # one cumulative clock over both parts
    assert json.loads((settle / "fork.json").read_text())["source"] == str(source.resolve())
    assert sorted(p.name for p in source.iterdir()) == before
    assert load_config(source / "config.yaml").ppo.desired_kl == tiny().ppo.desired_kl
    with pytest.raises(FileExistsError, match="not an empty directory"):
        fork_run(source, settle, cfg)
    (tmp_path / "a-file").write_text("")
    with pytest.raises(FileExistsError, match="not an empty directory"):
        fork_run(source, tmp_path / "a-file", cfg)
    # An unreadable newest checkpoint of the source is skipped, not renamed: the source stays as it was.
    (source / "model_9.pt").write_bytes(b"truncated")
    record = fork_run(source, tmp_path / "settle2", cfg)
    assert record["checkpoint"] == "model_1.pt" and (source / "model_9.pt").is_file()
    assert (tmp_path / "settle2" / "config.yaml").is_file()  # written before fork.json


def test_fork_lr_sets_the_rate_a_fork_goes_on_with(tmp_path):
    """--fork-lr (polishing a settled run): the forked checkpoint carries the new rate, which a fixed
    schedule keeps; the source's checkpoint is untouched. An actor-only fork records it for the release."""
    import shutil

    from racelab.train.trainer import fork_run

    source = tmp_path / "settled"
    train(tiny(2), source)
    cfg = load_config(source / "config.yaml", {"ppo.schedule": "fixed", "train.iterations": 4})
    with pytest.raises(ConfigError, match="positive"):
        fork_run(source, tmp_path / "bad", cfg, learning_rate=0.0)
    record = fork_run(source, tmp_path / "polish", cfg, learning_rate=2e-5)
    assert record["learning_rate"] == 2e-5
    train(cfg, tmp_path / "polish", resume=True)
    rows = list(csv.DictReader((tmp_path / "polish" / "metrics.csv").open()))
    assert [float(r["learning_rate"]) for r in rows[2:]] == [pytest.approx(2e-5)] * 2
    saved = torch.load(source / "model_1.pt", weights_only=False)
    assert saved["optimizer_state_dict"]["param_groups"][0]["lr"] != pytest.approx(2e-5)

    folder = tmp_path / "policy-folder"
    folder.mkdir()
    for name in ("policy.pt", "config.yaml", "train.json", "metrics.csv"):
        shutil.copy2(source / name, folder / name)
    record = fork_run(folder, tmp_path / "actor-fork", cfg, critic_warmup=1, learning_rate=3e-5)
    assert record["learning_rate"] == 3e-5 and record["learning_rate_from"] == "--fork-lr"


def test_fork_of_a_policy_folder_trains_a_new_critic_first_and_keeps_the_actor_until_then(tmp_path):
    """A committed policy folder holds the actor alone (policy.pt): its fork gets a new critic, trained alone
    for the warm-up iterations, during which the actor stays exactly the policy's; then the actor learns."""
    import shutil

    from racelab.train.trainer import fork_run

    source = tmp_path / "explore"
    train(tiny(2), source)
    folder = tmp_path / "policy-folder"  # what experiments/policies/NAME holds: no model_<k>.pt
    folder.mkdir()
    for name in ("policy.pt", "config.yaml", "train.json", "metrics.csv"):
        shutil.copy2(source / name, folder / name)
    rows = list(csv.DictReader((source / "metrics.csv").open()))
    cfg = load_config(folder / "config.yaml", {"train.iterations": 5})
    with pytest.raises(ConfigError, match="must exceed .*pass --iterations 5 or more"):
        fork_run(folder, tmp_path / "short", load_config(folder / "config.yaml", {"train.iterations": 4}),
                 critic_warmup=2)
    with pytest.raises(ConfigError, match="at least 1"):
        fork_run(folder, tmp_path / "no-warmup", cfg, critic_warmup=0)
    with pytest.raises(ConfigError, match="sync_free or cuda_graph"):
        fork_run(folder, tmp_path / "rsl", load_config(folder / "config.yaml", {"train.iterations": 5,
                                                                                "ppo.update": "rsl_rl"}),
                 critic_warmup=2)

    # The per-action std train.json records is the one the fork starts from; a folder whose train.json
    # predates it gets the logged mean for every action.
    final_std = torch.load(source / "model_1.pt", weights_only=False)["actor_state_dict"]["distribution.std_param"]
    summary = json.loads((folder / "train.json").read_text())
    assert summary["action_std"] == pytest.approx(final_std.tolist())
    old_style = tmp_path / "old-folder"
    shutil.copytree(folder, old_style)
    del summary["action_std"]
    (old_style / "train.json").write_text(json.dumps(summary))
    record = fork_run(old_style, tmp_path / "old-fork", cfg, critic_warmup=2)
    assert record["action_std"] == pytest.approx([float(rows[-1]["action_std"])] * 4, rel=1e-6)
    assert record["action_std_from"].startswith("the source's metrics")

    run = tmp_path / "fork"
    record = fork_run(folder, run, cfg, critic_warmup=2)
    assert record["actor_only"] and record["iteration"] == 1 and record["critic_warmup_until"] == 4
    assert record["action_std"] == pytest.approx(final_std.tolist())
    assert record["action_std_from"] == "the source's train.json (per action)"
    assert record["learning_rate"] == pytest.approx(float(rows[-1]["learning_rate"]))
    # Stopped after one warm-up iteration and resumed: the hold goes on for the one left.
    train(load_config(run / "config.yaml", {"train.iterations": 3}), run, resume=True)
    summary = train(cfg, run, resume=True)
    assert summary["start_iteration"] == 3 and latest_checkpoint(run).name == "model_4.pt"

    policy = torch.jit.load(str(folder / "policy.pt")).state_dict()
    saved = {k: torch.load(run / f"model_{k}.pt", weights_only=False) for k in (2, 3, 4)}
    for k in (2, 3):  # held: the actor's weights are the policy's, bit for bit; the critic learns
        actor = saved[k]["actor_state_dict"]
        assert all(torch.equal(actor[name], policy[name]) for name in policy)
        assert actor["distribution.std_param"].tolist() == pytest.approx(record["action_std"])
    critic = [saved[k]["critic_state_dict"]["mlp.0.weight"] for k in (2, 3)]
    assert not torch.equal(critic[0], critic[1])
    assert not torch.equal(saved[4]["actor_state_dict"]["mlp.0.weight"], policy["mlp.0.weight"])
    lrs = {int(r["iteration"]): float(r["learning_rate"]) for r in csv.DictReader((run / "metrics.csv").open())}
    assert lrs[2] == lrs[3] == pytest.approx(cfg.ppo.learning_rate)  # fixed while the actor is held
    assert json.loads((run / "fork.json").read_text())["checkpoint"] == "policy.pt"


def test_a_checkpoint_fork_can_hold_its_actor_warm_the_critic_at_its_own_rate_and_scale_the_std(tmp_path):
    """--critic-warmup on a checkpoint fork (e.g. after a change of reward weights): the actor stays the
    checkpoint's for the held iterations while the critic trains at --critic-warmup-lr, then the actor
    learns at --fork-lr (else the checkpoint's rate). Without --critic-warmup nothing is held."""
    from racelab.train.trainer import fork_run

    source = tmp_path / "settled"
    train(tiny(2), source)
    cfg = load_config(source / "config.yaml", {"ppo.schedule": "fixed", "train.iterations": 5})
    with pytest.raises(ConfigError, match="pass --critic-warmup N too"):
        fork_run(source, tmp_path / "lr-alone", cfg, critic_warmup_lr=1e-5)
    with pytest.raises(ConfigError, match="plus the critic warm-up"):
        fork_run(source, tmp_path / "short", cfg, critic_warmup=3)
    with pytest.raises(ConfigError, match="positive"):
        fork_run(source, tmp_path / "bad-lr", cfg, critic_warmup=2, critic_warmup_lr=-1.0)
    assert "critic_warmup_until" not in fork_run(source, tmp_path / "plain", cfg)

    run = tmp_path / "held"
    record = fork_run(source, run, cfg, critic_warmup=2, critic_warmup_lr=1e-5, learning_rate=4e-5)
    assert record["critic_warmup_until"] == 4 and record["critic_warmup_lr"] == 1e-5
    train(cfg, run, resume=True)
    start = torch.load(source / "model_1.pt", weights_only=False)
    saved = {k: torch.load(run / f"model_{k}.pt", weights_only=False) for k in (2, 3, 4)}
    for k in (2, 3):
        assert all(torch.equal(saved[k]["actor_state_dict"][n], v) for n, v in start["actor_state_dict"].items())
    assert not torch.equal(saved[2]["critic_state_dict"]["mlp.0.weight"], start["critic_state_dict"]["mlp.0.weight"])
    assert not torch.equal(saved[4]["actor_state_dict"]["mlp.0.weight"], start["actor_state_dict"]["mlp.0.weight"])
    lrs = {int(r["iteration"]): float(r["learning_rate"]) for r in csv.DictReader((run / "metrics.csv").open())}
    assert [lrs[k] for k in (2, 3, 4)] == [pytest.approx(1e-5), pytest.approx(1e-5), pytest.approx(4e-5)]

    # --fork-std-scale: the fork trains on from the source's std times the scale (each action's).
    with pytest.raises(ConfigError, match="positive"):
        fork_run(source, tmp_path / "bad-std", cfg, std_scale=0.0)
    record = fork_run(source, tmp_path / "narrow", cfg, std_scale=0.5)
    source_std = start["actor_state_dict"]["distribution.std_param"]
    assert record["action_std"] == pytest.approx((source_std * 0.5).tolist()) and record["action_std_scale"] == 0.5
    narrow = torch.load(tmp_path / "narrow" / "model_1.pt", weights_only=False)["actor_state_dict"]
    assert torch.allclose(narrow["distribution.std_param"], source_std * 0.5)
    assert torch.equal(torch.load(source / "model_1.pt", weights_only=False)["actor_state_dict"][
        "distribution.std_param"], source_std)  # the source is untouched

    # A policy folder's fork takes the warm-up rate and the std scale too; without --fork-lr it is
    # released at the source's last logged rate.
    import shutil
    folder = tmp_path / "policy-folder"
    folder.mkdir()
    for name in ("policy.pt", "config.yaml", "train.json", "metrics.csv"):
        shutil.copy2(source / name, folder / name)
    actor_run = tmp_path / "actor-fork"
    record = fork_run(folder, actor_run, cfg, critic_warmup=2, critic_warmup_lr=2e-5, std_scale=2.0)
    assert record["critic_warmup_lr"] == 2e-5 and record["critic_warmup_until"] == 4
    assert record["action_std"] == pytest.approx((source_std * 2.0).tolist())
    assert record["action_std_from"].endswith("times --fork-std-scale 2")
    train(cfg, actor_run, resume=True)
    lrs = {int(r["iteration"]): float(r["learning_rate"]) for r in csv.DictReader((actor_run / "metrics.csv").open())}
    assert lrs[2] == lrs[3] == pytest.approx(2e-5) and lrs[4] == pytest.approx(record["learning_rate"])
