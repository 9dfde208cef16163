"""The configuration documents itself, and the reward weights' older keys are read as the scales they name."""

from __future__ import annotations

import inspect
import re
import warnings
from pathlib import Path

import pytest
import yaml
from pydantic import BaseModel

import racelab.config as config_module
from racelab.config import (
    ConfigError,
    DeprecatedKeyWarning,
    RaceConfig,
    RewardScales,
    canonical_key,
    config_keys,
    load_config,
    resolve,
    suggest_key,
)
from racelab.reward_terms import LEGACY_KEYS, REWARD_TERMS
from racelab.train.population.config import load_population

ROOT = Path(__file__).resolve().parents[1]


def config_models() -> list[type[BaseModel]]:
    """Every pydantic model of racelab/config.py (the generated RewardScales included)."""
    return [m for _, m in inspect.getmembers(config_module, inspect.isclass)
            if issubclass(m, BaseModel) and m.__module__ == config_module.__name__ and m.model_fields]


def descriptions() -> list[tuple[str, str | None]]:
    return [(f"{m.__name__}.{name}", f.description) for m in config_models() for name, f in m.model_fields.items()]


def test_the_walk_finds_every_model():
    names = {m.__name__ for m in config_models()}
    assert {"RaceConfig", "EnvConfig", "RewardConfig", "RewardScales", "PPOConfig", "RandomizationConfig",
            "RangeFactor", "StageConfig", "TrainConfig", "CurriculumStage", "MidLoopConfig"} <= names


def test_every_field_of_every_config_model_has_a_description():
    missing = [field for field, text in descriptions() if not (text and text.strip())]
    assert not missing, f"fields without a description: {', '.join(missing)}"


def test_no_description_quotes_a_lap_time():
    timed = [(field, text) for field, text in descriptions() if re.search(r"\d+\.\d+ s\b", text or "")]
    assert not timed, f"descriptions with a lap time (results belong in docs, with their command): {timed}"


def test_the_lap_time_check_would_catch_one():
    assert re.search(r"\d+\.\d+ s\b", "the best policy flies 14.84 s")


def test_the_scales_are_the_registry():
    assert list(RewardScales.model_fields) == [t.name for t in REWARD_TERMS]
    defaults = RaceConfig().env.reward.scales
    for term in REWARD_TERMS:
        field = RewardScales.model_fields[term.name]
        assert getattr(defaults, term.name) == term.default_scale
        assert term.description in field.description and term.log_key in field.description
        assert term.config_key in config_keys()
    # the seed's table I
    assert (defaults.progress, defaults.gate, defaults.time, defaults.death) == (15.0, 55.0, -0.08, -80.0)


@pytest.mark.parametrize(("name", "bad"), [("smooth", 0.1), ("crash", 1.0), ("entry", -1.0)])
def test_a_scale_of_the_wrong_sign_is_refused(name, bad):
    with pytest.raises(ConfigError, match=rf"env\.reward\.scales\.{name}"):
        resolve({f"env.reward.scales.{name}": bad})


def test_an_unknown_term_names_the_terms():
    with pytest.raises(ConfigError, match=r"env\.reward\.scales\.spead: unknown reward term \(terms: progress, gate, "
                                          r"time, speed, smooth, crash, entry, death\) \(did you mean "
                                          r"env\.reward\.scales\.speed\?\)"):
        resolve({"env.reward.scales.spead": 1.0})


def test_every_legacy_key_names_its_scale():
    assert {canonical_key(f"env.reward.{old}") for old in LEGACY_KEYS} == {t.config_key for t in REWARD_TERMS}
    assert canonical_key("env.reward.sigma_d") == "env.reward.sigma_d"
    assert canonical_key("w_prog") == "w_prog"  # only under env.reward
    assert suggest_key("env.reward.w_gat") == "env.reward.scales.gate"


# ---------------------------------------------------------------- the older keys, by every way in

def test_a_yaml_file_with_the_older_keys_loads_as_the_same_config_with_a_warning_per_key(tmp_path):
    f = tmp_path / "old.yaml"
    f.write_text(yaml.safe_dump({"env": {"reward": {"w_gate": 40.0, "w_prog": 12.0, "w_time": -0.2, "c_death": -50.0,
                                                    "w_speed": 1.0, "w_smooth": -0.1, "w_crash": -1.0,
                                                    "w_entry": 20.0}}}))
    with pytest.warns(DeprecatedKeyWarning) as caught:
        cfg = load_config(f)
    messages = [str(w.message) for w in caught]
    assert f"{f}: env.reward.w_prog is deprecated; read as env.reward.scales.progress (write that instead)" in messages
    assert len(messages) == 8
    new = tmp_path / "new.yaml"
    new.write_text(yaml.safe_dump({"env": {"reward": {"scales": {
        "gate": 40.0, "progress": 12.0, "time": -0.2, "death": -50.0, "speed": 1.0, "smooth": -0.1, "crash": -1.0,
        "entry": 20.0}}}}))
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecatedKeyWarning)  # the new keys warn of nothing
        assert load_config(new) == cfg


def test_an_older_key_in_a_file_on_a_base_overrides_the_base(tmp_path):
    child = tmp_path / "child.yaml"
    child.write_text(f"base: {ROOT / 'experiments' / 'racing.yaml'}\nenv:\n  reward:\n"
                     "    w_prog: 25\n")
    with pytest.warns(DeprecatedKeyWarning, match=r"child\.yaml: env\.reward\.w_prog is deprecated"):
        cfg = load_config(child)
    assert cfg.env.reward.scales.progress == 25.0 and cfg.env.reward.scales.gate == 55.0


def test_a_file_giving_one_weight_under_both_names_is_refused(tmp_path):
    f = tmp_path / "both.yaml"
    f.write_text("env:\n  reward:\n    w_prog: 25\n    scales: {progress: 20}\n")
    with pytest.raises(ConfigError, match=r"both\.yaml: env\.reward\.w_prog \(25\) and env\.reward\.scales\.progress "
                                          r"\(20\) are both given; keep env\.reward\.scales\.progress"):
        load_config(f)


def test_an_override_with_an_older_key_is_mapped_with_a_warning_naming_its_source():
    with pytest.warns(DeprecatedKeyWarning, match=r"^--set: env\.reward\.c_death is deprecated; read as "
                                                  r"env\.reward\.scales\.death \(write that instead\)$"):
        cfg = resolve({"env.reward.c_death": -10.0}, source="--set")
    assert cfg.env.reward.scales.death == -10.0
    assert "c_death" not in cfg.model_dump()["env"]["reward"]


def test_an_override_given_under_both_names_is_refused():
    with pytest.raises(ConfigError, match=r"env\.reward\.w_time and env\.reward\.scales\.time both set"):
        resolve({"env.reward.w_time": -0.1, "env.reward.scales.time": -0.2})


def test_a_stored_config_mapping_with_the_older_keys_validates_with_a_warning():
    """A run's config from the run store or a checkpoint (a plain mapping, no file)."""
    with pytest.warns(DeprecatedKeyWarning, match=r"config: env\.reward\.w_gate is deprecated"):
        cfg = RaceConfig.model_validate({"env": {"reward": {"w_gate": 30.0}}})
    assert cfg.env.reward.scales.gate == 30.0


def test_a_recipe_stage_override_with_an_older_key_is_stored_under_the_new_key():
    with pytest.warns(DeprecatedKeyWarning, match=r"train\.stages \(fine\) overrides: env\.reward\.w_time"):
        cfg = RaceConfig.model_validate({"train": {"stages": [
            {"name": "a", "iterations": 2},
            {"name": "fine", "iterations": 2, "overrides": {"env.reward.w_time": -0.3}},
        ]}})
    assert cfg.train.stages[1].overrides == {"env.reward.scales.time": -0.3}


def test_the_shipped_files_use_the_new_keys():
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecatedKeyWarning)
        for path in sorted((ROOT / "experiments").glob("**/*.yaml")):
            if path.parent.name in ("studies", "tracks"):
                continue
            if path.parent.name == "populations":
                load_population(path)
            else:
                load_config(path)
