"""The ablations' definition: experiments/studies/ablations.yaml and its loader."""

from __future__ import annotations

import pytest
import yaml

from racelab.config import ConfigError, DeprecatedKeyWarning, RaceConfig, resolve
from racelab.search.ablation_study import ablation_variants, load_ablation_study
from racelab.search.study import available_studies, load_study


def write(folder, variants, name="ablations"):
    path = folder / f"{name}.yaml"
    path.write_text(yaml.safe_dump({"name": name, "kind": "ablations", "variants": variants}, sort_keys=False))
    return path


def test_the_shipped_ablations_are_the_papers():
    spec, path = load_ablation_study()
    assert path.name == "ablations.yaml" and spec.kind == "ablations"
    names = [v.name for v in spec.variants]
    assert names == ["baseline", "speed bonus", "smoothness", "crash penalty", "entry half-plane",
                     "projection progress"]
    base = spec.variants[0]
    assert base.overrides == {} and base.claim is None
    default = RaceConfig()
    for v in spec.variants[1:]:
        assert v.claim and resolve(v.overrides) != default, v.name  # each changes one thing the paper names
    assert spec.variants[1].overrides == {"env.reward.scales.speed": 1.0}


def test_an_ablations_file_is_not_an_optuna_study():
    assert "ablations" not in available_studies() and "ablations" in available_studies(None)
    with pytest.raises(ConfigError, match="a ablations study, not an Optuna study"):
        load_study("ablations")


def test_the_report_reads_the_variants_from_the_file_on_the_study_path(tmp_path, monkeypatch):
    write(tmp_path, [{"name": "baseline", "change": "none"},
                     {"name": "slow", "change": "time ×2", "overrides": {"env.reward.scales.time": -0.16},
                      "claim": "a larger time penalty flies faster"}])
    monkeypatch.setenv("RACELAB_STUDIES", str(tmp_path))
    assert [(v.name, v.overrides) for v in ablation_variants()] == [("baseline", {}),
                                                                    ("slow", {"env.reward.scales.time": -0.16})]


def test_an_older_key_in_a_variant_is_read_as_its_new_key(tmp_path):
    path = write(tmp_path, [{"name": "baseline", "change": "none"},
                            {"name": "fast", "change": "speed", "overrides": {"env.reward.w_speed": 1.0}}])
    with pytest.warns(DeprecatedKeyWarning, match=rf"{path}: variants\.1 overrides: env\.reward\.w_speed is "
                                                  r"deprecated; read as env\.reward\.scales\.speed"):
        spec, _ = load_ablation_study(str(path))
    assert spec.variants[1].overrides == {"env.reward.scales.speed": 1.0}


@pytest.mark.parametrize(("variants", "message"), [
    ([{"name": "baseline", "change": "x"}, {"name": "b", "change": "y", "overrides": {"env.reward.scales.sped": 1}}],
     r"variants\.1 \(b\): env\.reward\.scales\.sped: unknown reward term"),
    ([{"name": "baseline", "change": "x"}, {"name": "b", "change": "y", "overrides": {"env.reward.scales.crash": 1}}],
     r"variants\.1 \(b\): env\.reward\.scales\.crash: Input should be less than or equal to 0"),
    ([{"name": "first", "change": "x", "overrides": {"ppo.gamma": 0.9}}],
     r"the first variant is the baseline, with no overrides"),
    ([{"name": "baseline", "change": "x"}, {"name": "baseline", "change": "y"}], r"names must differ"),
    ([{"name": "baseline", "change": "x", "claims": "typo"}], r"variants\.0\.claims: Extra inputs"),
])
def test_a_bad_ablations_file_names_the_file_the_variant_and_the_key(tmp_path, variants, message):
    path = write(tmp_path, variants)
    with pytest.raises(ConfigError, match=rf"{path}: .*{message}"):
        load_ablation_study(str(path))
