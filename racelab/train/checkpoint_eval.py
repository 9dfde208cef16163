"""Evaluations during training (`train.eval_interval`): the best policy so far as policy_best.pt and best.json."""

from __future__ import annotations

import json
import random
from pathlib import Path

import numpy as np
import torch

from racelab.config import RaceConfig
from racelab.run_layout import BEST, POLICY_BEST, POLICY_EVAL
from racelab.train.evaluate import evaluate
from racelab.train.objective import objective_value


class CheckpointEvaluator:
    """Evaluates the current policy every `train.eval_interval` iterations (and after the last one) by
    `train.eval_protocol` on `train.eval_envs` environments, keeping the best by `objective_value`.

    The evaluation runs in the training process on the training device with its own environment; the
    random generators are restored afterwards, so enabling it does not change the training's own draws.
    """

    def __init__(self, runner, run_dir: Path, cfg: RaceConfig) -> None:
        self.runner, self.run_dir, self.cfg = runner, run_dir, cfg
        best = run_dir / BEST
        self.best = json.loads(best.read_text())["objective"] if best.exists() else float("inf")

    def due(self, it: int) -> bool:
        """Whether iteration `it` (0-based) ends with an evaluation."""
        k = self.cfg.train.eval_interval
        return k > 0 and ((it + 1) % k == 0 or it + 1 == self.cfg.train.iterations)

    def __call__(self, it: int) -> dict[str, float | str]:
        """Evaluate now; returns the metrics.csv columns of this evaluation."""
        t = self.cfg.train
        candidate = self.run_dir / POLICY_EVAL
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
            candidate.replace(self.run_dir / POLICY_BEST)
            summary = {"iteration": it + 1, "objective": objective, "evaluation": result.to_dict()}
            summary["evaluation"].pop("per_env_three_lap_s", None)
            (self.run_dir / BEST).write_text(json.dumps(summary, indent=2))
        else:
            candidate.unlink(missing_ok=True)
        return {
            "Eval/three_lap_time_s": "" if result.three_lap_time_s is None else result.three_lap_time_s,
            "Eval/success_rate": result.success_rate,
            "Eval/gates_passed": result.gates_passed_mean,
            "Eval/objective": objective,
        }
