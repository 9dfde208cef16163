"""Studies: spec validation, the objective's ranking, and a tiny CPU search that completes and resumes."""

from __future__ import annotations

from pathlib import Path

import optuna
import pytest
import yaml

from racelab.config import ConfigError, DeprecatedKeyWarning, load_config
from racelab.runs import RunStore
from racelab.search.runner import run_search
from racelab.search.study import available_studies, load_study, params_from_optuna
from racelab.train.objective import objective_value

TINY = {
    "env.num_envs": 4,
    "ppo.num_steps_per_env": 4,
    "ppo.num_mini_batches": 1,
    "train.iterations": 2,
    "train.save_interval": 1,
}


def test_shipped_studies_load_and_their_presets_resolve():
    from racelab.config import resolve
    from racelab.search.study import apply_preset, base_config
    from racelab.train.recipe import plan_recipe

    assert {"reward_weights", "curriculum", "reward_terms", "fast_policy"} <= set(available_studies())
    for name in ("reward_weights", "curriculum", "reward_terms", "fast_policy"):
        spec, _ = load_study(name)
        assert "quick" in spec.presets and "full" in spec.presets
        for preset in ("quick", "full"):
            budget, overrides = apply_preset(spec, preset)
            plan_recipe(resolve(overrides, base_config(budget)))
    # fast_policy's trials are its base recipe's three stages, the explore and settle lengths searched
    spec, _ = load_study("fast_policy")
    stages = plan_recipe(resolve(apply_preset(spec, "full")[1], base_config(spec)))
    assert [(p.name, p.end_iteration) for p in stages] == [("explore", 1500), ("settle", 1650), ("finetune", 1750)]
    assert {"train.stages.0.iterations", "train.stages.1.iterations"} <= set(spec.space)


def test_objective_ranks_any_completed_laps_above_partial_progress():
    completed_slow = objective_value([{"success_rate": 0.1, "three_lap_time_s": 29.9, "gates_passed_mean": 5}])
    partial_best = objective_value([{"success_rate": 0.0, "three_lap_time_s": None, "gates_passed_mean": 21.9}])
    partial_worse = objective_value([{"success_rate": 0.0, "three_lap_time_s": None, "gates_passed_mean": 3}])
    fast = objective_value([{"success_rate": 1.0, "three_lap_time_s": 15.0, "gates_passed_mean": 22}])
    assert fast < completed_slow < partial_best < partial_worse
    assert objective_value([{"success_rate": 0, "gates_passed_mean": 2}, {"success_rate": 0, "gates_passed_mean": 4}]) \
        == pytest.approx(1000 - 30)


def test_bad_study_file_names_the_key(tmp_path):
    f = tmp_path / "s.yaml"
    f.write_text(yaml.safe_dump({"name": "s", "space": {"env.reward.scales.gate": {"low": 5, "high": 1}}}))
    with pytest.raises(ConfigError, match="s.yaml: space.env.reward.scales.gate"):
        load_study(str(f))
    with pytest.raises(ConfigError, match="unknown study 'nope'"):
        load_study("nope")


def test_a_study_file_with_older_keys_searches_their_new_keys(tmp_path):
    f = tmp_path / "old.yaml"
    f.write_text(yaml.safe_dump({"name": "old", "space": {"env.reward.w_gate": {"low": 10.0, "high": 90.0}},
                                 "presets": {"quick": {"overrides": {"env.reward.c_death": -5.0}}}}))
    with pytest.warns(DeprecatedKeyWarning) as caught:
        spec, _ = load_study(str(f))
    assert [str(w.message) for w in caught] == [
        f"{f}: space: env.reward.w_gate is deprecated; read as env.reward.scales.gate (write that instead)",
        f"{f}: presets.quick overrides: env.reward.c_death is deprecated; read as env.reward.scales.death (write "
        "that instead)"]
    assert list(spec.space) == ["env.reward.scales.gate"]
    assert spec.presets["quick"].overrides == {"env.reward.scales.death": -5.0}
    # trials stored under the older key (an earlier study file) are read under the new one
    assert params_from_optuna(spec, {"env.reward.w_gate": 40.0}) == {"env.reward.scales.gate": 40.0}


@pytest.mark.slow
def test_tiny_search_completes_resumes_and_is_readable_by_optuna(tmp_path):
    study_file = tmp_path / "tiny.yaml"
    study_file.write_text(yaml.safe_dump({
        "name": "tiny",
        "base": "experiments/racing.yaml",
        "space": {"env.reward.scales.gate": {"low": 10.0, "high": 100.0}, "env.reward.scales.speed": {
            "low": 0.1, "high": 1.0, "optional": True}},
        "sampler": "random",
        "trials": 2,
        "evaluation": {"protocol": "flying", "num_envs": 2},
        "presets": {"quick": {"overrides": TINY}},
    }))
    url = f"sqlite:///{tmp_path / 'db.sqlite'}"
    store = RunStore(url)
    spec, _ = load_study(str(study_file))
    best_yaml = tmp_path / "best.yaml"
    out = run_search(spec, store=store, preset="quick", workspace=tmp_path / "ws", output=best_yaml, poll_s=0.2)
    assert out["best"] is not None
    runs, total = store.list(study="tiny")
    assert total == 2 and all(r.status == "succeeded" for r in runs)
    # Resume to three trials: the two finished ones stay, one more runs.
    spec, _ = load_study(str(study_file))
    run_search(spec, store=store, preset="quick", trials=3, workspace=tmp_path / "ws", output=best_yaml, poll_s=0.2)
    study = optuna.load_study(study_name="tiny", storage=url)
    states = [t.state for t in study.trials]
    assert len(states) == 3 and all(s == optuna.trial.TrialState.COMPLETE for s in states)
    assert store.list(study="tiny")[1] == 3
    # The best configuration is a loadable experiment with the searched value and the base's budget.
    best = load_config(best_yaml)
    assert best.env.reward.scales.gate == pytest.approx(study.best_trial.params["env.reward.scales.gate"])
    assert best.train.iterations == 1500 and best.env.num_envs == 4096


@pytest.mark.slow
def test_a_study_over_a_recipe_trains_each_trial_as_its_stages(tmp_path):
    """A study whose base is a recipe searches its stage lengths and a stage's overrides: each trial is the
    recipe's stages as runs (lineage in the store), told the objective of its last stage."""
    recipe = tmp_path / "recipe.yaml"
    recipe.write_text(yaml.safe_dump({
        "base": str(Path("experiments/racing.yaml").resolve()),
        "env": {"num_envs": 4}, "ppo": {"num_steps_per_env": 4, "num_mini_batches": 1},
        "train": {"save_interval": 1, "stages": [
            {"name": "explore", "iterations": 2, "overrides": {"ppo.desired_kl": 0.03}},
            {"name": "settle", "iterations": 1, "overrides": {"ppo.desired_kl": 0.01, "env.num_envs": 8}}]}}))
    study_file = tmp_path / "recipe_study.yaml"
    study_file.write_text(yaml.safe_dump({
        "name": "recipe_study", "base": str(recipe), "sampler": "random", "trials": 2,
        "space": {"train.stages.0.iterations": {"low": 1, "high": 3, "integer": True},
                  "train.stages.1.overrides.ppo.desired_kl": {"low": 0.005, "high": 0.02}},
        "evaluation": {"protocol": "flying", "num_envs": 2}}))
    url = f"sqlite:///{tmp_path / 'db.sqlite'}"
    store = RunStore(url)
    spec, _ = load_study(str(study_file))
    run_search(spec, store=store, workspace=tmp_path / "ws", output=tmp_path / "best.yaml", poll_s=0.2)
    study = optuna.load_study(study_name="recipe_study", storage=url)
    assert [t.state for t in study.trials] == [optuna.trial.TrialState.COMPLETE] * 2
    runs, total = store.list(study="recipe_study")
    assert total == 4 and all(r.status == "succeeded" for r in runs)
    for t in study.trials:
        explore, settle = sorted((r for r in runs if r.trial == t.number), key=lambda r: r.id)
        assert settle.parent_id == explore.id and settle.root_id == explore.id
        assert explore.config["name"] == settle.config["name"] == f"recipe_study-t{t.number}"
        assert explore.config["train"]["iterations"] == t.params["train.stages.0.iterations"]
        assert settle.config["train"]["iterations"] == t.params["train.stages.0.iterations"] + 1
        assert settle.config["ppo"]["desired_kl"] == pytest.approx(t.params["train.stages.1.overrides.ppo.desired_kl"])
        assert settle.config["env"]["num_envs"] == 8 and explore.config["ppo"]["desired_kl"] == 0.03
        assert t.value == pytest.approx(objective_value([settle.results]))
    best = load_config(tmp_path / "best.yaml")  # the recipe with the best trial's stages
    assert [s.name for s in best.train.stages] == ["explore", "settle"]
    assert best.train.stages[0].iterations == study.best_trial.params["train.stages.0.iterations"]


def test_trial_lines_name_each_parameter_by_its_shortest_own_ending():
    from racelab.search.runner import short_keys

    assert short_keys(["train.stages.0.iterations", "train.stages.1.iterations", "ppo.gamma",
                       "train.stages.0.overrides.ppo.desired_kl"]) == {
        "train.stages.0.iterations": "stages.0.iterations", "train.stages.1.iterations": "stages.1.iterations",
        "ppo.gamma": "gamma", "train.stages.0.overrides.ppo.desired_kl": "desired_kl"}
