"""One tiny two-stage recipe, trained once per test session (about a minute on two cores), shared by the
policy-folder export and the run transfer tests.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import pytest
from typer.testing import CliRunner

from racelab.cli import app

ROOT = Path(__file__).resolve().parents[2]

RECIPE = f"""
base: {ROOT / "experiments" / "racing.yaml"}
env: {{num_envs: 16}}
ppo: {{num_steps_per_env: 8, num_mini_batches: 2, num_learning_epochs: 1}}
train:
  save_interval: 2
  stages:
    - {{name: explore, iterations: 3, overrides: {{ppo.desired_kl: 0.03}}}}
    - {{name: polish, iterations: 2, learning_rate: 5.0e-5, action_std_scale: 0.5, overrides: {{ppo.schedule: fixed}}}}
"""


@dataclass(frozen=True)
class TrainedRecipe:
    folder: Path  # the training folder (recipe.json, 1-explore/, 2-polish/)
    db: str
    ids: list[int]


def cli(*args: str):
    result = CliRunner().invoke(app, list(args), catch_exceptions=False)
    return result


@pytest.fixture(scope="session")
def trained_recipe(tmp_path_factory) -> TrainedRecipe:
    base = tmp_path_factory.mktemp("recipe")
    (base / "r.yaml").write_text(RECIPE)
    db = f"sqlite:///{base / 'source.db'}"
    result = cli("train", "--config", str(base / "r.yaml"), "--run-dir", str(base / "r"), "--db", db)
    assert result.exit_code == 0, result.output
    record = json.loads((base / "r" / "recipe.json").read_text())
    return TrainedRecipe(folder=base / "r", db=db, ids=record["runs"])
