"""What a run queued through the API may cost: bounds on each cost multiplier of its configuration, a
budget per run (a recipe's over all its stages) and a quota on the queue (queued and waiting runs). All
limits are `Settings` fields read from RACELAB_API_* variables; the CLI is bound by none of them.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

from fastapi import HTTPException, status

from racelab.api.settings import Settings
from racelab.config import RaceConfig
from racelab.runs import Run, RunStore
from racelab.runs.store import PENDING
from racelab.train.recipe import StagePlan

#: One process queues at a time, so that two requests cannot both pass the quota's last free place.
QUEUE_LOCK = threading.Lock()

#: The keys whose product is a run's env steps.
COST_KEYS = ("env.num_envs", "train.iterations", "ppo.num_steps_per_env")


@dataclass
class LimitError(Exception):
    """A configuration beyond an API limit: the dotted key to blame and a message naming the limit."""

    key: str
    message: str


def run_env_steps(run: Run) -> int:
    """num_envs × iterations × num_steps_per_env of a queued or waiting run: a recipe stage's own iterations
    (its stage record's end − start), a plain run's train.iterations.
    """
    config, stage = run.config, run.stage
    iterations = (int(stage["end_iteration"]) - int(stage["start_iteration"]) if stage
                  else int(config["train"]["iterations"]))
    return int(config["env"]["num_envs"]) * iterations * int(config["ppo"]["num_steps_per_env"])


def plan_env_steps(plan: StagePlan) -> int:
    """num_envs × the stage's own iterations × num_steps_per_env of one stage (a plain run: all of it)."""
    return plan.config.env.num_envs * (plan.end_iteration - plan.start_iteration) * plan.config.ppo.num_steps_per_env


def _over(key: str, value: float, limit_name: str, settings: Settings, what: str = "") -> LimitError:
    limit = getattr(settings, limit_name)
    return LimitError(key, f"{what or key} is {value:,}; at most {limit:,} through the API "
                           f"(the server's {Settings.env_var(limit_name)})")


def check_config(cfg: RaceConfig, settings: Settings) -> None:
    """Raise LimitError for the first cost multiplier of `cfg` beyond the API's bounds (the env-step budget is
    `check_plans`', over all the stages of a recipe).
    """
    for key, value, limit_name in (
        ("env.num_envs", cfg.env.num_envs, "max_envs"),
        ("train.iterations", cfg.train.iterations, "max_iterations"),
        ("ppo.num_steps_per_env", cfg.ppo.num_steps_per_env, "max_steps_per_env"),
        ("ppo.num_learning_epochs", cfg.ppo.num_learning_epochs, "max_learning_epochs"),
        ("ppo.num_mini_batches", cfg.ppo.num_mini_batches, "max_mini_batches"),
        ("env.termination.episode_length_s", cfg.env.termination.episode_length_s, "max_episode_length_s"),
        ("train.eval_envs", cfg.train.eval_envs, "max_eval_envs"),
    ):
        if value > getattr(settings, limit_name):
            raise _over(key, value, limit_name, settings)
    for net in ("actor_hidden_dims", "critic_hidden_dims"):
        dims = getattr(cfg.ppo, net)
        if len(dims) > settings.max_hidden_layers:
            raise _over(f"ppo.{net}", len(dims), "max_hidden_layers", settings, f"the number of ppo.{net}")
        for i, size in enumerate(dims):
            if size > settings.max_hidden_size:
                raise _over(f"ppo.{net}.{i}", size, "max_hidden_size", settings)
            if size < 1:
                raise LimitError(f"ppo.{net}.{i}", f"ppo.{net}.{i} is {size}; a layer needs at least 1 unit")
    iterations = cfg.train.iterations
    checkpoints = iterations // cfg.train.save_interval
    if checkpoints > settings.max_checkpoints:
        least = math.ceil(iterations / max(settings.max_checkpoints, 1))
        raise LimitError("train.save_interval", (
            f"train.save_interval {cfg.train.save_interval} writes {checkpoints:,} checkpoints in {iterations:,} "
            f"iterations; at most {settings.max_checkpoints:,} through the API (the server's "
            f"{Settings.env_var('max_checkpoints')}): make it at least {least}"))
    if cfg.train.eval_interval:
        evaluations = iterations // cfg.train.eval_interval
        if evaluations > settings.max_evaluations:
            raise LimitError("train.eval_interval", (
                f"train.eval_interval {cfg.train.eval_interval} makes {evaluations:,} evaluations in {iterations:,} "
                f"iterations; at most {settings.max_evaluations:,} through the API (the server's "
                f"{Settings.env_var('max_evaluations')})"))


def check_plans(plans: list[StagePlan], settings: Settings) -> int:
    """Raise LimitError for a stage of `plans` (a recipe's stages, or a plain run as its one stage) beyond the
    API's bounds (naming the stage where there are several), or for the env steps of all its stages beyond
    the budget of one run; returns those env steps.
    """
    for plan in plans:
        try:
            check_config(plan.config, settings)
        except LimitError as exc:
            raise LimitError(exc.key, f"stage {plan.name!r}: {exc.message}" if len(plans) > 1 else exc.message) \
                from None
    steps = sum(plan_env_steps(p) for p in plans)
    if steps > settings.max_run_env_steps:
        if len(plans) == 1:
            cfg = plans[0].config
            what = (f"a run of {cfg.env.num_envs:,} envs × {cfg.train.iterations:,} iterations × "
                    f"{cfg.ppo.num_steps_per_env:,} steps per env")
        else:
            what = f"a recipe of {len(plans)} stages (" + ", ".join(
                f"{p.name}: {p.config.env.num_envs:,} envs × {p.end_iteration - p.start_iteration:,} iterations × "
                f"{p.config.ppo.num_steps_per_env:,} steps per env" for p in plans) + ")"
        raise LimitError(COST_KEYS[0], (
            f"{what} is {steps:,} env steps; at most {settings.max_run_env_steps:,} per run (a recipe: all its "
            f"stages) through the API (the server's {Settings.env_var('max_run_env_steps')})"))
    return steps


def check_quota(store: RunStore, settings: Settings, runs: int, steps: int) -> None:
    """429 if queueing `runs` more runs of `steps` env steps in all would pass the queue quota, which counts the
    runs that have not started: queued ones and the recipe stages waiting for theirs. Call it with QUEUE_LOCK
    held, and queue under the same lock.
    """
    # Pages one longer than the quota: when the count passes, the pages hold every pending run.
    queued, count = [], 0
    for pending in PENDING:
        page, n = store.list(status=pending, limit=settings.max_queued_runs + 1)
        queued, count = queued + page, count + n
    if count + runs > settings.max_queued_runs:
        raise _too_many(f"{count} runs are queued (recipe stages waiting for theirs included) and this would add "
                        f"{runs}; at most {settings.max_queued_runs} may be queued (the server's "
                        f"{Settings.env_var('max_queued_runs')})")
    total = sum(run_env_steps(r) for r in queued)
    if total + steps > settings.max_queued_env_steps:
        raise _too_many(f"the queued runs hold {total:,} env steps and this would add {steps:,}; at most "
                        f"{settings.max_queued_env_steps:,} may be queued (the server's "
                        f"{Settings.env_var('max_queued_env_steps')})")


def _too_many(message: str) -> HTTPException:
    return HTTPException(status_code=status.HTTP_429_TOO_MANY_REQUESTS,
                         detail=f"queue quota reached: {message}; wait for queued runs to start or finish",
                         headers={"Retry-After": "30"})
