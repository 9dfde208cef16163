"""Training recipes: `train.stages` expanded into one run configuration per stage, and the hand-over from a
stage's parent run to the stage's own run directory.

A recipe of stages s_1 … s_n trains s_1.iterations, then goes on from the last checkpoint for
s_2.iterations, and so on. Stage k's run configuration is the recipe's with s_k.overrides applied,
`train.iterations` = the iteration it ends at (the sum of the iterations up to it), and
`train.recipe_iterations` = the whole recipe's, so that the curriculum's ρ = k / recipe_iterations counts over
the recipe. The hand-over is `racelab.train.trainer.fork_run` with the stage's transition options.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from racelab.config import ConfigError, RaceConfig, apply_override, format_errors
from racelab.run_layout import CHECKPOINT_GLOB, CONFIG, METRICS

#: Keys that fix the networks' shapes: a stage goes on with its parent's weights, so they cannot change.
SHAPE_KEYS = ("ppo.actor_hidden_dims", "ppo.critic_hidden_dims", "ppo.activation", "ppo.obs_normalization",
              "env.privileged_critic")
#: Keys the recipe itself sets on its stages.
RECIPE_KEYS = ("train.stages", "train.iterations", "train.recipe_iterations")
TRANSITION_KEYS = ("critic_warmup", "critic_warmup_lr", "learning_rate", "action_std_scale", "critic")


@dataclass(frozen=True)
class StagePlan:
    """One stage of a recipe, ready to become a run.

    Attributes:
        name: The stage's name.
        index: Its position (0 for the first).
        count: Stages in the recipe.
        config: The stage run's configuration (no stages of its own).
        start_iteration: The first iteration it trains (0-based; its parent's end).
        end_iteration: The iteration count it trains to (its `config.train.iterations`).
        transition: How it takes over its parent's checkpoint (the `StageConfig` options; empty for the first).
    """

    name: str
    index: int
    count: int
    config: RaceConfig
    start_iteration: int
    end_iteration: int
    transition: dict[str, Any]

    def record(self) -> dict[str, Any]:
        """The run store's `stage` column for this stage."""
        return {"name": self.name, "index": self.index, "count": self.count,
                "start_iteration": self.start_iteration, "end_iteration": self.end_iteration,
                "transition": dict(self.transition)}


def store_stages(plans: list[StagePlan]) -> list[dict[str, Any]]:
    """The `stages` argument of `RunStore.create_recipe` for `plans`."""
    return [{"name": p.name, "config": p.config.model_dump(mode="json"), "stage": p.record()} for p in plans]


def is_recipe(cfg: RaceConfig) -> bool:
    """Whether `cfg` has stages (else it is one plain run)."""
    return bool(cfg.train.stages)


def plan_recipe(cfg: RaceConfig, *, origin: str = "the configuration") -> list[StagePlan]:
    """The stages of `cfg` as run configurations; a configuration without stages is one stage of itself.

    Every stage's overrides are applied and validated here, before anything trains; an error is a
    `ConfigError` naming `origin` (the recipe file), the stage and the key.
    """
    if not cfg.train.stages:
        return [StagePlan(name=cfg.name, index=0, count=1, config=cfg, start_iteration=0,
                          end_iteration=cfg.train.iterations, transition={})]
    base = cfg.model_dump(mode="json")
    base["train"]["stages"] = []
    total = cfg.train.iterations
    plans: list[StagePlan] = []
    end = 0
    for index, stage in enumerate(cfg.train.stages):
        where = f"{origin}: train.stages.{index} ({stage.name!r})"
        raw = copy.deepcopy(base)
        for key, value in stage.overrides.items():
            if any(key == k or key.startswith(k + ".") for k in RECIPE_KEYS):
                raise ConfigError(f"{where}: overrides {key!r}: a recipe sets it (use the stage's iterations)")
            if any(key == k or key.startswith(k + ".") for k in SHAPE_KEYS):
                raise ConfigError(f"{where}: overrides {key!r}: a stage cannot change a network shape (it goes "
                                  "on with the previous stage's weights)")
            try:
                apply_override(raw, key, value)
            except ConfigError as exc:
                raise ConfigError(f"{where}: {exc}") from None
        start, end = end, end + stage.iterations
        raw["train"]["iterations"] = end
        raw["train"]["recipe_iterations"] = total
        try:
            stage_cfg = RaceConfig.model_validate(raw)
        except ValidationError as exc:
            raise ConfigError(f"{where}: overrides: {format_errors(exc, suggest=True)}") from None
        transition = {k: getattr(stage, k) for k in TRANSITION_KEYS}
        _check_transition(where, index, stage.iterations, transition, stage_cfg)
        plans.append(StagePlan(name=stage.name, index=index, count=len(cfg.train.stages), config=stage_cfg,
                               start_iteration=start, end_iteration=end,
                               transition={} if index == 0 else transition))
    return plans


def _check_transition(where: str, index: int, iterations: int, t: dict[str, Any], cfg: RaceConfig) -> None:
    changed = [k for k in TRANSITION_KEYS if t[k] not in (None, 0, "parent")]
    if index == 0:
        if changed:
            raise ConfigError(f"{where}: {', '.join(changed)}: the first stage has no previous stage to go on from")
        return
    if t["critic"] == "new" and t["critic_warmup"] < 1:
        raise ConfigError(f"{where}: critic_warmup: a new critic needs at least 1 iteration of critic warm-up")
    if t["critic_warmup_lr"] is not None and not t["critic_warmup"]:
        raise ConfigError(f"{where}: critic_warmup_lr applies to the critic warm-up: set critic_warmup too")
    if t["critic_warmup"] >= iterations:
        raise ConfigError(f"{where}: critic_warmup ({t['critic_warmup']}) must be less than the stage's "
                          f"iterations ({iterations})")
    if t["critic_warmup"] and cfg.ppo.update == "rsl_rl":
        raise ConfigError(f"{where}: critic_warmup needs ppo.update sync_free or cuda_graph (not rsl_rl)")


def start_stage(parent_dir: Path, run_dir: Path, cfg: RaceConfig, transition: dict[str, Any]) -> dict[str, Any]:
    """Hand the parent run's last checkpoint over to the stage's run directory (once): afterwards
    `train(cfg, run_dir, resume=True)` trains the stage. A hand-over that a crash interrupted (no
    fork.json yet) is made again from the start; one that completed is left as it is (the stage resumes
    from its own checkpoints). Returns the fork record.
    """
    from racelab.train.fork import fork_run, read_fork_record

    record = read_fork_record(run_dir)
    if record is not None:
        return record
    if not parent_dir.is_dir():
        raise FileNotFoundError(f"the parent run's directory {parent_dir} is missing: the stage cannot start")
    for stale in run_dir.glob(CHECKPOINT_GLOB):
        stale.unlink()
    for name in (METRICS, CONFIG):
        (run_dir / name).unlink(missing_ok=True)
    record = fork_run(parent_dir, run_dir, cfg, critic_warmup=transition.get("critic_warmup") or None,
                      learning_rate=transition.get("learning_rate"),
                      critic_warmup_lr=transition.get("critic_warmup_lr"),
                      std_scale=transition.get("action_std_scale"),
                      new_critic=transition.get("critic") == "new", require_empty=False)
    std = " ".join(f"{v:.3g}" for v in record.get("action_std", []))
    print(f"forked {parent_dir} ({record['checkpoint']}) into {run_dir}: training goes on from iteration "
          f"{record['iteration'] + 1}" + (" with a new critic" if record.get("actor_only") else "")
          + (f", action std {std}" if std else ""), flush=True)
    return record
