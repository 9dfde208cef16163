"""Training with rsl-rl-lib's OnPolicyRunner: seeding, the run directory (its files: racelab.run_layout),
progress, checkpoints, resume. The pieces are the runner's configuration (runner_config), its logger
(metrics_logger), the evaluations during training (checkpoint_eval), checkpoints and forks; `train` puts
them together, and this module names them for the code that builds on the trainer.
"""

from __future__ import annotations

import contextlib
import io
import json
import random
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from racelab.config import RaceConfig, dump_config
from racelab.run_layout import CONFIG, POLICY, REWARD_PROGRAM, TRAIN_SUMMARY
from racelab.tasks import RacingEnv
from racelab.train.checkpoint_eval import CheckpointEvaluator
from racelab.train.checkpoints import latest_checkpoint, load_latest_readable, mlp_output_dim
from racelab.train.fork import fork_run, read_fork_record
from racelab.train.metrics_logger import MetricsLogger
from racelab.train.runner_config import (
    UPDATE_LOOPS,
    check_rsl_rl_version,
    cpu_has_native_bf16,
    runner_config,
    slow_precision_warning,
)

__all__ = ["CheckpointEvaluator", "check_rsl_rl_version", "cpu_has_native_bf16", "fork_run", "latest_checkpoint",
           "make_runner", "mlp_output_dim", "read_fork_record", "runner_config", "seed_everything",
           "slow_precision_warning", "train"]


def seed_everything(seed: int) -> None:
    """Python, numpy and torch (CPU and CUDA). Warp kernels here draw no random numbers."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    if torch.cuda.is_available():
        torch.cuda.manual_seed_all(seed)


def make_runner(env: RacingEnv, cfg: RaceConfig, run_dir: Path, *, evaluate: bool = False,
                label: str | None = None):
    """rsl-rl-lib's OnPolicyRunner for `cfg` on `env`, logging into `run_dir` through `MetricsLogger`
    (console line, metrics.csv; with `evaluate`, the evaluations of `train.eval_interval`). With the
    sync-free update the episode bookkeeping is sync-free too; `ppo.update: rsl_rl` keeps rsl-rl's.
    """
    check_rsl_rl_version()
    from rsl_rl.runners import OnPolicyRunner

    with contextlib.redirect_stdout(io.StringIO()):
        runner = OnPolicyRunner(env, runner_config(cfg), log_dir=str(run_dir), device=cfg.train.device)
    # rsl-rl stores the git diff of the repositories it is told about: ours, not rsl-rl's install folder.
    runner.logger.git_status_repos = [str(Path(__file__).resolve().parents[2])]
    evaluator = CheckpointEvaluator(runner, run_dir, cfg) if evaluate and cfg.train.eval_interval > 0 else None
    runner.logger = MetricsLogger(runner.logger, run_dir, cfg.train.iterations, evaluator,
                                  defer_episode_sync=UPDATE_LOOPS[cfg.ppo.update].defer_episode_sync,
                                  label=label)
    return runner


def train(cfg: RaceConfig, run_dir: str | Path, *, resume: bool = False, label: str | None = None) -> dict[str, Any]:
    """Train `cfg` into `run_dir` (resuming from its latest checkpoint if `resume`); returns the summary.
    `label` (a recipe's stage name) starts every progress line.
    """
    run_dir = Path(run_dir)
    checkpoint = latest_checkpoint(run_dir) if resume else None
    if resume and checkpoint is None:
        raise FileNotFoundError(f"--resume: no model_<k>.pt checkpoint in {run_dir}")
    if not resume and latest_checkpoint(run_dir) is not None:
        raise FileExistsError(f"{run_dir} already holds checkpoints; use --resume or another --run-dir")
    run_dir.mkdir(parents=True, exist_ok=True)
    dump_config(cfg, run_dir / CONFIG)
    if cfg.env.reward.code:  # the same source, readable without digging it out of the YAML
        (run_dir / REWARD_PROGRAM).write_text(cfg.env.reward.code)
    seed_everything(cfg.train.seed)
    device = cfg.train.device
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise RuntimeError("train.device is cuda but torch sees no CUDA device")
    if device == "cpu":
        torch.set_flush_denormal(True)
    warning = slow_precision_warning(cfg)
    if warning:
        print(warning, file=sys.stderr, flush=True)

    start_iteration = 0
    actor_only = False
    if checkpoint is not None:
        checkpoint, saved = load_latest_readable(run_dir)
        start_iteration = int(saved["iter"]) + 1
        actor_only = "critic_state_dict" not in saved  # the partial checkpoint of `_fork_actor`
        del saved
    fork = read_fork_record(run_dir) or {}
    env = RacingEnv(
        cfg.env,
        device=device,
        seed=cfg.train.seed + start_iteration,  # a resumed run draws fresh resets, reproducibly
        total_iterations=cfg.train.recipe_iterations or cfg.train.iterations,  # ρ's denominator
        num_steps_per_env=cfg.ppo.num_steps_per_env,
        start_iteration=start_iteration,
    )
    runner = make_runner(env, cfg, run_dir, evaluate=True, label=label)
    if checkpoint is not None:
        load_cfg = {"actor": True, "iteration": True} if actor_only else None
        try:
            runner.load(str(checkpoint), load_cfg=load_cfg, map_location=device)
        except RuntimeError as exc:  # a policy of another architecture than the config's ppo.actor_hidden_dims
            raise RuntimeError(f"{checkpoint} does not fit the configured actor: {exc}") from exc
        runner.current_learning_iteration = start_iteration
        runner.logger.resume_at(start_iteration)
        print(f"resuming {run_dir} from {checkpoint.name} at iteration {start_iteration}", flush=True)
    held = int(fork.get("critic_warmup_until", 0)) - start_iteration
    if held > 0:
        critic_lr = fork.get("critic_warmup_lr")
        runner.alg.hold_actor(held, release_lr=float(fork["learning_rate"]),
                              critic_lr=None if critic_lr is None else float(critic_lr))
        print(f"critic warm-up: the actor is held for {held} iterations (to iteration "
              f"{fork['critic_warmup_until']}" + ("" if critic_lr is None else f", the critic at lr {critic_lr:.3g}")
              + f"), then learns from lr {fork['learning_rate']:.3g}", flush=True)
    remaining = cfg.train.iterations - start_iteration
    started = time.time()
    if remaining > 0:
        # On a resume, spread the episode clocks again (a fresh env starts every episode at once).
        runner.learn(num_learning_iterations=remaining,
                     init_at_random_ep_len=checkpoint is not None or cfg.train.random_episode_clock)
    wall = time.time() - started
    runner.export_policy_to_jit(str(run_dir), POLICY)
    summary = {
        "name": cfg.name,
        "iterations": cfg.train.iterations,
        "start_iteration": start_iteration,
        "wall_s": wall,
        "env_steps": remaining * cfg.ppo.num_steps_per_env * cfg.env.num_envs,
        "steps_per_s": remaining * cfg.ppo.num_steps_per_env * cfg.env.num_envs / max(wall, 1e-9),
        "device": device,
        "device_name": torch.cuda.get_device_name(device) if device.startswith("cuda") else "cpu",
        "num_envs": cfg.env.num_envs,
        "seed": cfg.train.seed,
    }
    std = runner.alg.actor.state_dict().get("distribution.std_param")
    if std is not None:  # per action; policy.pt leaves it out, and a fork of the folder needs it
        summary["action_std"] = [float(v) for v in std.flatten()]
    (run_dir / TRAIN_SUMMARY).write_text(json.dumps(summary, indent=2))
    return summary
