"""Training with rsl-rl-lib's OnPolicyRunner: seeding, the run directory, progress, checkpoints, resume.

A run directory holds:
    config.yaml      the fully resolved configuration
    reward.py        the reward program (env.reward.code) as a readable module, when the run has one
    model_<k>.pt     rsl-rl checkpoints (actor, critic, optimiser, iteration k)
    events.out.*     TensorBoard logs (rsl-rl's logger)
    metrics.csv      one row per iteration: throughput, losses, episode statistics, curriculum
    policy.pt        the final actor with its observation normaliser, TorchScript (36-D obs → 4 actions)
    policy_best.pt   with train.eval_interval: the best actor of the evaluations during training,
    best.json        its iteration and evaluation
    train.json       summary: iterations, wall time, env steps, steps/s, device
    fork.json        for a run forked from another (`fork_run`): the source run, its checkpoint, iteration;
                     for a fork of an actor alone (a policy folder) also the critic warm-up and the std used
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import random
import re
import shutil
import statistics
import sys
import time
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch

from racelab.config import ConfigError, RaceConfig, dump_config, load_config
from racelab.tasks import RacingEnv


def seed_everything(seed: int) -> None:
    """Python, numpy and torch (CPU and CUDA). Warp kernels here draw no random numbers."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    if torch.cuda.is_available():
        torch.cuda.manual_seed_all(seed)


class _UpdateLoop(NamedTuple):
    """What one `ppo.update` choice sets in rsl-rl-lib."""

    algorithm: str  # the algorithm class
    distribution: str  # the action distribution class
    check_for_nan: bool  # whether rsl-rl checks the actions for NaN at every step (a host read each)
    defer_episode_sync: bool  # whether _ProgressLogger reads the ended episodes once per iteration


# SyncFreePPO checks for NaN on the device and reads the flag once per iteration.
_UPDATE_LOOPS = {
    "sync_free": _UpdateLoop("racelab.train.ppo:SyncFreePPO", "racelab.train.ppo:SyncFreeGaussianDistribution",
                             check_for_nan=False, defer_episode_sync=True),
    "cuda_graph": _UpdateLoop("racelab.train.ppo:GraphedPPO", "racelab.train.ppo:SyncFreeGaussianDistribution",
                              check_for_nan=False, defer_episode_sync=True),
    "rsl_rl": _UpdateLoop("PPO", "GaussianDistribution", check_for_nan=True, defer_episode_sync=False),
}


def runner_config(cfg: RaceConfig) -> dict[str, Any]:
    """The rsl-rl-lib 5.x runner dictionary for `cfg` (a fresh dict: the runner edits it in place)."""
    p = cfg.ppo
    loop = _UPDATE_LOOPS[p.update]
    critic_groups = ["policy", "privileged"] if cfg.env.privileged_critic else ["policy"]
    return {
        "num_steps_per_env": p.num_steps_per_env,
        "save_interval": cfg.train.save_interval,
        "obs_groups": {"actor": ["policy"], "critic": critic_groups},
        "actor": {
            "class_name": "MLPModel",
            "hidden_dims": list(p.actor_hidden_dims),
            "activation": p.activation,
            "obs_normalization": p.obs_normalization,
            "distribution_cfg": {"class_name": loop.distribution, "init_std": p.init_noise_std},
        },
        "critic": {
            "class_name": "MLPModel",
            "hidden_dims": list(p.critic_hidden_dims),
            "activation": p.activation,
            "obs_normalization": p.obs_normalization,
        },
        "algorithm": {
            "class_name": loop.algorithm,
            "learning_rate": p.learning_rate,
            "schedule": p.schedule,
            "desired_kl": p.desired_kl,
            "clip_param": p.clip_param,
            "gamma": p.gamma,
            "lam": p.lam,
            "entropy_coef": p.entropy_coef,
            "max_grad_norm": p.max_grad_norm,
            "value_loss_coef": p.value_loss_coef,
            "num_learning_epochs": p.num_learning_epochs,
            "num_mini_batches": p.num_mini_batches,
            "use_clipped_value_loss": True,
            # only the sync-free loops take it (rsl-rl's PPO would refuse the key; the config checks the pair)
            **({"critic_precision": p.critic_precision} if p.update != "rsl_rl" else {}),
        },
        "logger": "tensorboard",
        "run_name": cfg.name,
        "check_for_nan": loop.check_for_nan,
    }


def check_rsl_rl_version(version: str | None = None) -> None:
    """Refuse an rsl-rl-lib other than 5.x with a message that says what to install: the logger, PPO and
    storage hooks here are written against 5.x (6.x calls the logger with other arguments and fails
    mid-rollout with a bare TypeError).
    """
    if version is None:
        from importlib.metadata import PackageNotFoundError
        from importlib.metadata import version as installed

        try:
            version = installed("rsl-rl-lib")
        except PackageNotFoundError:
            return  # a source checkout of rsl_rl on the path: nothing to check against
    if version.split(".")[0] != "5":
        raise RuntimeError(f"rsl-rl-lib {version} is installed; racelab's trainer needs 5.x "
                           "(pip install 'rsl-rl-lib>=5.5.1,<6')")


def make_runner(env: RacingEnv, cfg: RaceConfig, run_dir: Path, *, evaluate: bool = False,
                label: str | None = None):
    """rsl-rl-lib's OnPolicyRunner for `cfg` on `env`, logging into `run_dir` through `_ProgressLogger`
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
    runner.logger = _ProgressLogger(runner.logger, run_dir, cfg.train.iterations, evaluator,
                                    defer_episode_sync=_UPDATE_LOOPS[cfg.ppo.update].defer_episode_sync,
                                    label=label)
    return runner


def latest_checkpoint(run_dir: Path) -> Path | None:
    """The checkpoint with the highest iteration in `run_dir`, if any."""
    found = _checkpoints(run_dir)
    return found[-1] if found else None


def _checkpoints(run_dir: Path) -> list[Path]:
    found = [
        (int(m.group(1)), p) for p in run_dir.glob("model_*.pt") if (m := re.fullmatch(r"model_(\d+)\.pt", p.name))
    ]
    return [p for _, p in sorted(found)]


def _load_latest_readable(run_dir: Path, *, option: str = "--resume") -> tuple[Path, dict]:
    """The newest checkpoint that loads. A process killed while rsl-rl was writing one leaves a truncated
    file; on a resume that one is renamed to `*.pt.corrupt` (kept for inspection) and the one before it is
    used. A fork (`option` "--fork") only reads its source: it skips such a file and leaves it in place.
    """
    for path in reversed(_checkpoints(run_dir)):
        try:
            return path, torch.load(path, map_location="cpu", weights_only=False)
        except Exception as exc:  # noqa: BLE001 - any unreadable file: fall back to the previous one
            if option == "--fork":
                print(f"warning: {path.name} of {run_dir} is unreadable ({type(exc).__name__}: {exc}); "
                      "forking from the checkpoint before it", flush=True)
                continue
            bad = path.with_name(path.name + ".corrupt")
            path.replace(bad)
            print(f"warning: {path.name} is unreadable ({type(exc).__name__}: {exc}); moved to {bad.name}, "
                  "resuming from the checkpoint before it", flush=True)
    raise FileNotFoundError(f"{option}: no readable model_<k>.pt checkpoint in {run_dir}")


class CheckpointEvaluator:
    """Evaluates the current policy every `train.eval_interval` iterations (and after the last one) by
    `train.eval_protocol` on `train.eval_envs` environments, keeping the best by the search objective.

    The evaluation runs in the training process on the training device with its own environment; the
    random generators are restored afterwards, so enabling it does not change the training's own draws.
    """

    def __init__(self, runner, run_dir: Path, cfg: RaceConfig) -> None:
        self.runner, self.run_dir, self.cfg = runner, run_dir, cfg
        best = run_dir / "best.json"
        self.best = json.loads(best.read_text())["objective"] if best.exists() else float("inf")

    def due(self, it: int) -> bool:
        """Whether iteration `it` (0-based) ends with an evaluation."""
        k = self.cfg.train.eval_interval
        return k > 0 and ((it + 1) % k == 0 or it + 1 == self.cfg.train.iterations)

    def __call__(self, it: int) -> dict[str, float | str]:
        """Evaluate now; returns the metrics.csv columns of this evaluation."""
        from racelab.search.study import objective_value
        from racelab.train.evaluate import evaluate

        t = self.cfg.train
        candidate = self.run_dir / "policy_eval.pt"
        self.runner.export_policy_to_jit(str(self.run_dir), candidate.name)
        states = (random.getstate(), np.random.get_state(), torch.get_rng_state(),
                  torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None)
        try:
            result = evaluate(candidate, protocol=t.eval_protocol, num_envs=t.eval_envs, device=t.device)
        finally:
            random.setstate(states[0])
            np.random.set_state(states[1])
            torch.set_rng_state(states[2])
            if states[3] is not None:
                torch.cuda.set_rng_state_all(states[3])
        objective = objective_value([result.to_dict()])
        if objective < self.best:
            self.best = objective
            candidate.replace(self.run_dir / "policy_best.pt")
            summary = {"iteration": it + 1, "objective": objective, "evaluation": result.to_dict()}
            summary["evaluation"].pop("per_env_three_lap_s", None)
            (self.run_dir / "best.json").write_text(json.dumps(summary, indent=2))
        else:
            candidate.unlink(missing_ok=True)
        return {
            "Eval/three_lap_time_s": "" if result.three_lap_time_s is None else result.three_lap_time_s,
            "Eval/success_rate": result.success_rate,
            "Eval/gates_passed": result.gates_passed_mean,
            "Eval/objective": objective,
        }


class _ProgressLogger:
    """Wraps rsl-rl's logger: keeps its TensorBoard scalars, replaces its per-iteration console block with one
    line, and appends a row to metrics.csv.
    """

    def __init__(self, inner, run_dir: Path, total_iterations: int,
                 evaluator: CheckpointEvaluator | None = None, defer_episode_sync: bool = False,
                 label: str | None = None) -> None:
        self.inner = inner
        self.prefix = f"[{label}] " if label else ""
        self.defer_episode_sync = defer_episode_sync
        self.evaluator = evaluator
        self.csv_path = run_dir / "metrics.csv"
        self.total = total_iterations
        self.started = time.time()
        self.wall_offset = 0.0  # training time of the rows kept from before a resume
        self.first_it: int | None = None
        self.env_steps = 0
        self.fieldnames: list[str] | None = None
        self.purge_step: int | None = None  # set by resume_at
        self._ended: list[torch.Tensor] = []
        if self.csv_path.exists():
            with self.csv_path.open() as f:
                self.fieldnames = next(csv.reader(f), None)

    def __getattr__(self, name: str):
        return getattr(self.inner, name)

    def resume_at(self, iteration: int) -> None:
        """Continue metrics.csv at `iteration` (the checkpoint's next): rows the stopped run wrote after its
        last checkpoint are dropped, since those iterations are trained again, and the wall time and env
        steps go on from the last row kept, so both columns stay cumulative over the whole run.
        """
        self.purge_step = iteration
        rows = self._read_rows()
        kept = [r for r in rows if int(r["iteration"]) < iteration]
        if len(kept) < len(rows):
            self._write_rows(kept)
        if kept:
            self.wall_offset = float(kept[-1]["wall_s"] or 0.0)
            self.env_steps = int(float(kept[-1]["env_steps"] or 0))

    def init_logging_writer(self) -> None:
        """rsl-rl's writer; on a resume, a TensorBoard writer that purges the stopped run's events from the
        resume iteration on, so that the iterations trained again are not shown twice (the same rule as
        metrics.csv's in `resume_at`).
        """
        from torch.utils.tensorboard import SummaryWriter

        inner = self.inner
        inner.init_logging_writer()
        if self.purge_step is not None and type(inner.writer) is SummaryWriter:
            inner.writer.close()
            inner.writer = SummaryWriter(log_dir=inner.log_dir, flush_secs=10, purge_step=self.purge_step)

    def process_env_step(self, rewards: torch.Tensor, dones: torch.Tensor, extras: dict,
                         intrinsic_rewards: torch.Tensor | None = None) -> None:
        """rsl-rl's per-step bookkeeping without its host sync: rsl-rl moves the returns and lengths of the
        episodes that ended to the host at every step (`nonzero` + `.cpu()`); here they stay on the device
        (NaN where no episode ended) and reach its 100-episode buffers in one copy per iteration, in the
        same order, so the logged means are the same.
        """
        inner = self.inner
        if not self.defer_episode_sync or intrinsic_rewards is not None or inner.writer is None:
            return inner.process_env_step(rewards, dones, extras, intrinsic_rewards)
        if "episode" in extras:
            inner.ep_extras.append(extras["episode"])
        elif "log" in extras:
            inner.ep_extras.append(extras["log"])
        inner.cur_reward_sum += rewards
        inner.cur_episode_length += 1
        ended = dones > 0
        self._ended.append(torch.stack([torch.where(ended, inner.cur_reward_sum, torch.nan),
                                        torch.where(ended, inner.cur_episode_length, torch.nan)]))
        inner.cur_reward_sum.masked_fill_(ended, 0.0)
        inner.cur_episode_length.masked_fill_(ended, 0.0)

    def _flush_ended_episodes(self) -> None:
        if not self._ended:
            return
        ended = torch.stack(self._ended).cpu().numpy()  # steps × (return, length) × envs
        self._ended.clear()
        for returns, lengths in ended:
            keep = ~np.isnan(returns)
            self.inner.rewbuffer.extend(returns[keep].tolist())
            self.inner.lenbuffer.extend(lengths[keep].tolist())

    def log(self, *, it: int, collect_time: float, learn_time: float, loss_dict: dict, learning_rate: float,
            action_std: torch.Tensor, **kwargs) -> None:
        inner = self.inner
        self._flush_ended_episodes()
        extras: dict[str, list[float]] = {}
        for ep in inner.ep_extras:
            for k, v in ep.items():
                extras.setdefault(k, []).append(float(v.float().mean()) if isinstance(v, torch.Tensor) else float(v))
        steps = inner.cfg["num_steps_per_env"] * inner.num_envs
        self.env_steps += steps
        row: dict[str, Any] = {
            "iteration": it,
            "wall_s": round(self.wall_offset + time.time() - self.started, 3),
            "env_steps": self.env_steps,
            "steps_per_s": round(steps / max(collect_time + learn_time, 1e-9), 1),
            "collect_s": round(collect_time, 4),
            "learn_s": round(learn_time, 4),
            "mean_reward": statistics.mean(inner.rewbuffer) if inner.rewbuffer else "",
            "mean_episode_length": statistics.mean(inner.lenbuffer) if inner.lenbuffer else "",
            "learning_rate": learning_rate,
            "action_std": float(action_std.detach().mean()),
        }
        row.update({f"Loss/{k}": float(v) for k, v in loss_dict.items()})
        row.update({k: sum(v) / len(v) for k, v in extras.items()})
        with contextlib.redirect_stdout(io.StringIO()):  # keep the scalars, drop the 40-line block
            inner.log(it=it, collect_time=collect_time, learn_time=learn_time, loss_dict=loss_dict,
                      learning_rate=learning_rate, action_std=action_std, **kwargs)
        if self.evaluator is not None and self.evaluator.due(it):
            row.update(self.evaluator(it))
        self._write_row(row)
        if self.first_it is None:
            self.first_it = it
        done = it + 1 - self.first_it
        remaining = self.total - it - 1
        eta = (time.time() - self.started) / done * remaining
        # Episode statistics exist once an episode has ended: "-" until then (not "nan").
        def stat(key: str, spec: str, width: int) -> str:
            value = row.get(key, "")
            return "-".rjust(width) if value == "" or value != value else format(value, spec)

        print(
            f"{self.prefix}it {it + 1:5d}/{self.total} | {row['steps_per_s']:9.0f} steps/s | "
            f"reward {stat('mean_reward', '8.2f', 8)} | gates/ep {stat('Episode/gates_passed', '5.2f', 5)} | "
            f"death {stat('Episode/death_rate', '4.2f', 4)} | stage {int(row.get('Curriculum/stage', 0))} | "
            f"ETA {int(eta) // 60}:{int(eta) % 60:02d}",
            flush=True,
        )
        if "Eval/objective" in row:
            lap = row["Eval/three_lap_time_s"]
            print(f"   eval at it {it + 1}: {self.evaluator.cfg.train.eval_protocol}, success "
                  f"{100 * row['Eval/success_rate']:.1f} %, gates {row['Eval/gates_passed']:.2f}, three laps "
                  f"{'—' if lap == '' else f'{lap:.2f} s'}, objective {row['Eval/objective']:.2f} "
                  f"(best {self.evaluator.best:.2f})", flush=True)

    def _write_row(self, row: dict[str, Any]) -> None:
        new_file = self.fieldnames is None
        if new_file:
            self.fieldnames = list(row)
        for k in row:
            if k not in self.fieldnames:  # a key that appeared later (e.g. a curriculum stage's first log)
                self.fieldnames.append(k)
                self._rewrite_header()
        with self.csv_path.open("a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=self.fieldnames, restval="")
            if new_file:
                writer.writeheader()
            writer.writerow(row)

    def _rewrite_header(self) -> None:
        if self.csv_path.exists():
            self._write_rows(self._read_rows())

    def _read_rows(self) -> list[dict[str, str]]:
        if not self.csv_path.exists():
            return []
        with self.csv_path.open() as f:
            return list(csv.DictReader(f))

    def _write_rows(self, rows: list[dict[str, str]]) -> None:
        """Rewrite metrics.csv with the current header (self.fieldnames) and `rows`."""
        with self.csv_path.open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=self.fieldnames, restval="")
            writer.writeheader()
            writer.writerows(rows)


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
    path = Path(run_dir) / "fork.json"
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
    if not require_empty and _checkpoints(run_dir):
        raise FileExistsError(f"{run_dir} already holds checkpoints: it goes on from them, not from {source}")
    if not _checkpoints(source) and (source / "policy.pt").is_file():
        return _fork_actor(source, run_dir, cfg, 50 if critic_warmup is None else critic_warmup, learning_rate,
                           critic_warmup_lr, std_scale)
    checkpoint, saved = _load_latest_readable(source, option="--fork")  # raises when there is none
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
    if (source / "metrics.csv").is_file():
        # Rows after the checkpoint are dropped by the resume itself (MetricsLogger.resume_at). Without
        # the file the fork's wall_s and env_steps columns start again at 0.
        shutil.copy2(source / "metrics.csv", run_dir / "metrics.csv")
    # config.yaml before fork.json: a fork.json marks a fork that `train(..., resume=True)` can go on with.
    dump_config(cfg, run_dir / "config.yaml")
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
    (run_dir / "fork.json").write_text(json.dumps(record, indent=2))
    return record


def _last_logged(source: Path, columns: tuple[str, ...]) -> dict[str, float]:
    """The last logged value of each of `columns` in the source's metrics: its metrics.csv, else the
    metrics.csv.gz or metrics-summary.csv.gz a committed policy folder keeps (the first file that has a
    column wins; each file is read once). Columns none of them has are left out.
    """
    import gzip

    found: dict[str, float] = {}
    for name, opener in (("metrics.csv", open), ("metrics.csv.gz", gzip.open), ("metrics-summary.csv.gz", gzip.open)):
        path = source / name
        missing = [c for c in columns if c not in found]
        if not missing or not path.is_file():
            continue
        last: dict[str, float] = {}
        with opener(path, "rt", newline="") as f:
            for row in csv.DictReader(f):
                for column in missing:
                    if row.get(column):
                        last[column] = float(row[column])
        found.update(last)
    return found


def mlp_output_dim(state: dict[str, torch.Tensor]) -> int | None:
    """The output size of the rsl-rl MLPModel whose state dict is `state` (the rows of its last
    mlp.<k>.weight), or None when it holds no such layer.
    """
    layers = sorted((int(m.group(1)), k) for k in state if (m := re.fullmatch(r"mlp\.(\d+)\.weight", k)))
    return int(state[layers[-1][1]].shape[0]) if layers else None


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
        policy = torch.jit.load(str(source / "policy.pt"), map_location="cpu")
    except Exception as exc:  # noqa: BLE001 - a file that is not a TorchScript policy
        raise FileNotFoundError(f"--fork: {source}/policy.pt is not a TorchScript policy ({exc})") from exc
    actor = {k: v.clone() for k, v in policy.state_dict().items()}
    trained, saved_std = None, None
    if (source / "train.json").is_file():
        summary = json.loads((source / "train.json").read_text())
        trained, saved_std = summary.get("iterations"), summary.get("action_std")
    if trained is None and (source / "config.yaml").is_file():
        trained = load_config(source / "config.yaml").train.iterations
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
    checkpoint = run_dir / f"model_{iteration}.pt"
    torch.save({"actor_state_dict": actor, "iter": iteration, "infos": None}, checkpoint)
    dump_config(cfg, run_dir / "config.yaml")
    record = {
        "source": str(source.resolve()), "checkpoint": "policy.pt", "iteration": iteration, "actor_only": True,
        "action_std": [float(v) for v in actor["distribution.std_param"]],
        "action_std_from": std_from,
        "learning_rate": lr,
        "learning_rate_from": lr_from,
        "critic_warmup_until": trained + critic_warmup,
    }
    if critic_warmup_lr is not None:
        record["critic_warmup_lr"] = float(critic_warmup_lr)
    (run_dir / "fork.json").write_text(json.dumps(record, indent=2))
    return record


def cpu_has_native_bf16() -> bool:
    """Whether this CPU multiplies bfloat16 matrices in hardware (AVX512-BF16 or AMX), as oneDNN reports it."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):  # a torch built without oneDNN: no fast bfloat16 path either
        return False


def slow_precision_warning(cfg: RaceConfig, *, native_bf16: bool | None = None) -> str | None:
    """The warning for a bfloat16 critic on a CPU without hardware bfloat16, else None.

    Without AVX512-BF16 or AMX, torch emulates bfloat16 products: on an AVX2 host a 4096-env training runs
    about 20 times slower than in float32.
    """
    if cfg.train.device != "cpu" or cfg.ppo.critic_precision != "bfloat16":
        return None
    if cpu_has_native_bf16() if native_bf16 is None else native_bf16:
        return None
    return ("warning: ppo.critic_precision is bfloat16 but this CPU has no hardware bfloat16 (AVX512-BF16 or "
            "AMX); torch emulates it, ~20x slower than float32 here. Use --set ppo.critic_precision=float32.")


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
    dump_config(cfg, run_dir / "config.yaml")
    if cfg.env.reward.code:  # the same source, readable without digging it out of the YAML
        (run_dir / "reward.py").write_text(cfg.env.reward.code)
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
        checkpoint, saved = _load_latest_readable(run_dir)
        start_iteration = int(saved["iter"]) + 1
        actor_only = "critic_state_dict" not in saved  # the partial checkpoint of `_fork_actor`
        del saved
    fork = json.loads((run_dir / "fork.json").read_text()) if (run_dir / "fork.json").is_file() else {}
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
    runner.export_policy_to_jit(str(run_dir), "policy.pt")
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
    (run_dir / "train.json").write_text(json.dumps(summary, indent=2))
    return summary
