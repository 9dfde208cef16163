"""Forks: a new run directory that goes on from another run's checkpoint (or a policy folder's actor) under
another configuration; fork.json records where it came from.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import torch

from racelab.config import ConfigError, RaceConfig, dump_config, load_config
from racelab.run_layout import (
    CONFIG,
    FORK_RECORD,
    METRICS,
    METRICS_GZ,
    METRICS_SUMMARY,
    POLICY,
    TRAIN_SUMMARY,
    checkpoint_name,
    last_logged,
    read_metrics,
)
from racelab.train.checkpoints import checkpoints, load_latest_readable, mlp_output_dim


def _require_iterations_past(cfg: RaceConfig, trained: int, held: int, trained_what: str) -> None:
    """A fork must train past what its source trained plus the held (critic-only) iterations; the error
    names the smallest --iterations that would do.
    """
    if cfg.train.iterations <= trained + held:
        raise ConfigError(
            f"--fork: train.iterations ({cfg.train.iterations}) must exceed the iterations {trained_what} "
            f"({trained})" + (f" plus the critic warm-up ({held})" if held else "")
            + f"; pass --iterations {trained + held + 1} or more"
        )


def read_fork_record(run_dir: Path) -> dict[str, Any] | None:
    """The fork.json of a run that was started from another's checkpoint, if it is one."""
    path = Path(run_dir) / FORK_RECORD
    return json.loads(path.read_text()) if path.is_file() else None


def fork_run(source: str | Path, run_dir: str | Path, cfg: RaceConfig, *, critic_warmup: int | None = None,
             learning_rate: float | None = None, critic_warmup_lr: float | None = None,
             std_scale: float | None = None, new_critic: bool = False,
             require_empty: bool = True) -> dict[str, Any]:
    """Start `run_dir` as a continuation of `source` under another configuration `cfg` (usually the
    source's config.yaml with a few keys changed), and return what `fork.json` records.

    The fork gets the source's newest readable checkpoint (actor, critic, optimiser, iteration) and its
    metrics.csv up to that iteration, so that `train(cfg, run_dir, resume=True)` goes on from there and the
    curve reads as one run. The source is not touched. A recipe's stages (`racelab.train.recipe`) go on from
    each other this way; `platform train --fork` forks any run directory or committed policy folder.

    The curriculum's progress ratio ρ = iteration / (train.recipe_iterations or train.iterations) is computed
    with the fork's configuration: forking a 1500-iteration run into 1650 moves ρ from 0.999 back to 0.909
    at iteration 1500, where a recipe's stages share the recipe's length.

    A source without checkpoints but with a `policy.pt` (a committed policy folder: the actor alone) is
    forked by `_fork_actor`: the actor comes from the policy, the critic and the optimiser are new, and the
    first `critic_warmup` iterations train the critic alone (`SyncFreePPO.hold_actor`) before the actor
    learns again (default 50). A fork of a checkpoint holds its actor only when `critic_warmup` is given
    (e.g. after a change of reward weights, whose returns the checkpoint's critic does not know).
    `critic_warmup_lr` is the rate the held iterations train the critic at (default: the rate the fork
    starts with, ppo.learning_rate for an actor alone); the actor is released at `learning_rate` (else the
    source's last). `std_scale` multiplies the action std the fork starts from (each action's), e.g. 0.5 to
    polish with less exploration noise around the line the evaluation flies (it flies the mean action).

    `learning_rate`, when given, replaces the learning rate the fork goes on with (else the source's
    last): with ppo.schedule fixed it stays there. A small fixed rate (5e-5) polishes a settled run;
    ppo.learning_rate alone would not do it, since a checkpoint brings its own rate.
    """
    if learning_rate is not None and not learning_rate > 0:
        raise ConfigError(f"--fork-lr must be positive; got {learning_rate}")
    if critic_warmup_lr is not None and not critic_warmup_lr > 0:
        raise ConfigError(f"--critic-warmup-lr must be positive; got {critic_warmup_lr}")
    if critic_warmup is not None and critic_warmup < 0:
        raise ConfigError(f"--critic-warmup must not be negative; got {critic_warmup}")
    if std_scale is not None and not std_scale > 0:
        raise ConfigError(f"--fork-std-scale must be positive; got {std_scale}")
    source, run_dir = Path(source), Path(run_dir)
    if not source.is_dir():
        raise FileNotFoundError(f"--fork: {source} is not a run directory")
    if run_dir.resolve() == source.resolve():
        raise FileExistsError("--fork: the new run needs its own --run-dir (not the source run)")
    if require_empty and run_dir.exists() and (not run_dir.is_dir() or any(run_dir.iterdir())):
        raise FileExistsError(f"--fork: {run_dir} is not an empty directory; a fork starts in a new one")
    if not require_empty and checkpoints(run_dir):
        raise FileExistsError(f"{run_dir} already holds checkpoints: it goes on from them, not from {source}")
    if not checkpoints(source) and (source / POLICY).is_file():
        return _fork_actor(source, run_dir, cfg, 50 if critic_warmup is None else critic_warmup, learning_rate,
                           critic_warmup_lr, std_scale)
    checkpoint, saved = load_latest_readable(source, option="--fork")  # raises when there is none
    iteration = int(saved["iter"])
    held = critic_warmup or 0
    if new_critic and held < 1:
        raise ConfigError("a new critic needs a critic warm-up of at least 1 iteration")
    if held and cfg.ppo.update == "rsl_rl":
        raise ConfigError("--critic-warmup needs ppo.update sync_free or cuda_graph (not rsl_rl)")
    if critic_warmup_lr is not None and not held:
        raise ConfigError("--critic-warmup-lr applies to the held iterations: pass --critic-warmup N too")
    _require_iterations_past(cfg, iteration + 1, held, f"{source} has trained")
    groups = saved.get("optimizer_state_dict", {}).get("param_groups", [])
    source_lr = float(groups[0]["lr"]) if groups else cfg.ppo.learning_rate
    std = saved.get("actor_state_dict", {}).get("distribution.std_param")
    if std_scale is not None and std is None:
        raise ConfigError(f"--fork-std-scale: {checkpoint} holds no action std (distribution.std_param)")
    run_dir.mkdir(parents=True, exist_ok=True)
    if new_critic:  # the actor alone: `train` builds a new critic and optimiser around it
        if std_scale is not None:
            std.mul_(float(std_scale))
        torch.save({"actor_state_dict": saved["actor_state_dict"], "iter": iteration, "infos": None},
                   run_dir / checkpoint.name)
    elif learning_rate is None and std_scale is None:
        shutil.copy2(checkpoint, run_dir / checkpoint.name)
    else:  # the copy carries the new rate (`SyncFreePPO.load` takes the optimiser's) and std
        if learning_rate is not None:
            for group in groups:
                group["lr"] = float(learning_rate)
        if std_scale is not None:
            std.mul_(float(std_scale))
        torch.save(saved, run_dir / checkpoint.name)
    del saved
    if (source / METRICS).is_file():
        # Rows after the checkpoint are dropped by the resume itself (MetricsLogger.resume_at). Without
        # the file the fork's wall_s and env_steps columns start again at 0.
        shutil.copy2(source / METRICS, run_dir / METRICS)
    # config.yaml before fork.json: a fork.json marks a fork that `train(..., resume=True)` can go on with.
    dump_config(cfg, run_dir / CONFIG)
    record = {"source": str(source.resolve()), "checkpoint": checkpoint.name, "iteration": iteration}
    if new_critic:
        record["actor_only"] = True
    if learning_rate is not None or held:  # a held actor is released at it
        record["learning_rate"] = float(learning_rate if learning_rate is not None else source_lr)
    if std_scale is not None:
        record["action_std"] = [float(v) for v in std.flatten()]
        record["action_std_scale"] = float(std_scale)
    if held:
        record["critic_warmup_until"] = iteration + 1 + held
        if critic_warmup_lr is not None:
            record["critic_warmup_lr"] = float(critic_warmup_lr)
    (run_dir / FORK_RECORD).write_text(json.dumps(record, indent=2))
    return record


def _last_logged(source: Path, columns: tuple[str, ...]) -> dict[str, float]:
    """The last logged value of each of `columns` in the source's metrics: its metrics.csv, else the
    metrics.csv.gz or metrics-summary.csv.gz a committed policy folder keeps (the first file that has a
    column wins; each file is read once). Columns none of them has are left out.
    """
    found: dict[str, float] = {}
    for name in (METRICS, METRICS_GZ, METRICS_SUMMARY):
        missing = tuple(c for c in columns if c not in found)
        if missing and (source / name).is_file():
            found.update(last_logged(read_metrics(source / name), missing))
    return found


def _fork_actor(source: Path, run_dir: Path, cfg: RaceConfig, critic_warmup: int,
                learning_rate: float | None = None, critic_warmup_lr: float | None = None,
                std_scale: float | None = None) -> dict[str, Any]:
    """`fork_run` for a source that holds an actor alone (policy.pt, TorchScript, as `platform train` exports
    and experiments/policies/ commits): writes a partial checkpoint (the actor's weights, its observation
    normaliser, an action std) that `train` completes with a new critic and optimiser.

    The fork goes on from the iteration the source ended at (its train.json, else its config's
    train.iterations), so that the curriculum stays at the stage the policy was trained for. The action
    std (not part of policy.pt) is the per-action one train.json records (`train` writes it), else the
    last logged mean std of the source's metrics for every action, else ppo.init_noise_std; the learning
    rate the actor resumes with is --fork-lr, else the source's last logged one, else ppo.learning_rate.
    """
    if critic_warmup < 1:
        raise ConfigError(f"--critic-warmup must be at least 1 for a fork of {source}/policy.pt (an actor "
                          f"without its critic); got {critic_warmup}")
    if cfg.ppo.update == "rsl_rl":
        raise ConfigError("a fork of an actor alone needs the critic warm-up of ppo.update sync_free or "
                          "cuda_graph (not rsl_rl)")
    try:
        policy = torch.jit.load(str(source / POLICY), map_location="cpu")
    except Exception as exc:  # noqa: BLE001 - a file that is not a TorchScript policy
        raise FileNotFoundError(f"--fork: {source}/policy.pt is not a TorchScript policy ({exc})") from exc
    actor = {k: v.clone() for k, v in policy.state_dict().items()}
    trained, saved_std = None, None
    if (source / TRAIN_SUMMARY).is_file():
        summary = json.loads((source / TRAIN_SUMMARY).read_text())
        trained, saved_std = summary.get("iterations"), summary.get("action_std")
    if trained is None and (source / CONFIG).is_file():
        trained = load_config(source / CONFIG).train.iterations
    if not isinstance(trained, int) or trained < 1:
        raise FileNotFoundError(f"--fork: {source} says neither in train.json nor in config.yaml how many "
                                "iterations its policy was trained for")
    iteration = trained - 1
    _require_iterations_past(cfg, trained, critic_warmup, f"{source}'s policy was trained for")
    logged = _last_logged(source, ("action_std", "learning_rate"))
    std, lr = logged.get("action_std"), logged.get("learning_rate")
    if learning_rate is not None:
        lr, lr_from = learning_rate, "--fork-lr"
    elif lr is not None:
        lr_from = "the source's metrics"
    else:
        lr, lr_from = cfg.ppo.learning_rate, "ppo.learning_rate"
    num_actions = mlp_output_dim(actor)
    if num_actions is None:
        raise FileNotFoundError(f"--fork: {source}/policy.pt holds no MLP actor (no mlp.<k>.weight)")
    if isinstance(saved_std, list) and len(saved_std) == num_actions and all(
            isinstance(v, (int, float)) and v > 0 for v in saved_std):
        actor["distribution.std_param"] = torch.tensor(saved_std, dtype=torch.float32)
        std_from = "the source's train.json (per action)"
    elif std is not None:  # a folder from before train.json kept it: the mean of the four, logged
        actor["distribution.std_param"] = torch.full((num_actions,), std)
        std_from = "the source's metrics (the logged mean, for every action)"
    else:
        actor["distribution.std_param"] = torch.full((num_actions,), cfg.ppo.init_noise_std)
        std_from = "ppo.init_noise_std"
    if std_scale is not None:
        actor["distribution.std_param"] = actor["distribution.std_param"] * float(std_scale)
        std_from += f", times --fork-std-scale {std_scale:g}"
    run_dir.mkdir(parents=True, exist_ok=True)
    checkpoint = run_dir / checkpoint_name(iteration)
    torch.save({"actor_state_dict": actor, "iter": iteration, "infos": None}, checkpoint)
    dump_config(cfg, run_dir / CONFIG)
    record = {
        "source": str(source.resolve()), "checkpoint": POLICY, "iteration": iteration, "actor_only": True,
        "action_std": [float(v) for v in actor["distribution.std_param"]],
        "action_std_from": std_from,
        "learning_rate": lr,
        "learning_rate_from": lr_from,
        "critic_warmup_until": trained + critic_warmup,
    }
    if critic_warmup_lr is not None:
        record["critic_warmup_lr"] = float(critic_warmup_lr)
    (run_dir / FORK_RECORD).write_text(json.dumps(record, indent=2))
    return record
