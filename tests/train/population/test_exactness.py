"""The core of population training: member k of a population is the same run as its config trained alone
by the single-run trainer with the same seed (losses, learning rates, weights), members with other
hyper-parameters diverge, and a member that produces NaN fails alone."""

from __future__ import annotations

import contextlib
import csv
import io
import json

import pytest
import torch

from racelab.config import load_config
from racelab.train.evaluate import checkpoint_actor
from racelab.train.population import train_population
from racelab.train.population.batched_ppo import NAN_REWARDS
from racelab.train.trainer import train
from tests.train.population.conftest import tiny_member
from tests.train.population.test_members import PROGRAM_B

# Same seed as "base" but other PPO hyper-parameters and reward weights; "other" differs in nearly every
# per-member knob (curriculum, randomisation ranges, schedule, clip, initial std, death cost, progress
# measure, and six reward terms against base's three); "coded" computes its reward with a program of its own.
MEMBERS = {
    "base": {},
    "tuned": {"ppo.learning_rate": 1e-3, "ppo.entropy_coef": 0.01, "ppo.gamma": 0.98, "ppo.lam": 0.9,
              "ppo.value_loss_coef": 0.5, "ppo.max_grad_norm": 0.5, "ppo.desired_kl": 0.02,
              "env.reward.scales.speed": 0.5, "env.reward.scales.gate": 30.0},
    "other": {"train.seed": 2, "ppo.schedule": "fixed", "ppo.clip_param": 0.1, "ppo.init_noise_std": 0.5,
              "env.curriculum.enabled": False, "env.randomization.drag_xy": {"low": 0.9, "high": 1.1},
              "env.reward.scales.death": -20.0, "env.reward.clip_tight_pair_progress": False,
              "env.reward.progress": "projection", "env.reward.scales.smooth": -0.01, "env.reward.scales.entry": 1.0,
              "env.reward.scales.crash": -1.0},
    # its own reward program (the reward-code search trains a round's candidates as one population)
    "coded": {"train.seed": 1, "env.reward.code": PROGRAM_B},
}


def _members():
    return [tiny_member(name, 0, **overrides) for name, overrides in MEMBERS.items()]


def _rows(path):
    return list(csv.DictReader(path.open()))


def _weights(path):
    saved = torch.load(path, map_location="cpu", weights_only=False)
    return {f"{net}/{k}": v for net in ("actor_state_dict", "critic_state_dict") for k, v in saved[net].items()}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("population")
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        members = _members()
        lines: list[str] = []
        summaries = train_population(members, [root / "pop" / m.name for m in members], log=lines.append)
        with contextlib.redirect_stdout(io.StringIO()):
            for m in members:
                train(m, root / "alone" / m.name)
    finally:
        torch.set_num_threads(before)
    return root, members, summaries, lines


@pytest.mark.parametrize("name", list(MEMBERS))
def test_a_member_equals_its_config_trained_alone(runs, name):
    root, _, _, _ = runs
    pop, alone = root / "pop" / name, root / "alone" / name
    for it in range(3):
        a, b = _weights(pop / f"model_{it}.pt"), _weights(alone / f"model_{it}.pt")
        assert a.keys() == b.keys()
        for key in b:
            torch.testing.assert_close(a[key], b[key], rtol=0, atol=1e-5, msg=f"{name} iteration {it}: {key}")
    rows_pop, rows_alone = _rows(pop / "metrics.csv"), _rows(alone / "metrics.csv")
    assert list(rows_pop[0]) == list(rows_alone[0])  # the same columns, in the same order
    assert [r["iteration"] for r in rows_pop] == ["0", "1", "2"]
    for p, s in zip(rows_pop, rows_alone, strict=True):
        for column in ("Loss/value", "Loss/surrogate", "Loss/entropy", "learning_rate", "action_std"):
            assert float(p[column]) == pytest.approx(float(s[column]), rel=1e-5, abs=1e-5), column
        episode_columns = [c for c in s if c.startswith(("Episode", "Curriculum/", "Death/", "mean_"))]
        assert "Episode_Reward/death" in episode_columns
        for column in episode_columns:
            assert float(p[column]) == pytest.approx(float(s[column]), rel=1e-5, abs=1e-6), column
    # The checkpoint's optimiser state is a lone run's too (a member can go on alone).
    a = torch.load(pop / "model_2.pt", weights_only=False)["optimizer_state_dict"]
    b = torch.load(alone / "model_2.pt", weights_only=False)["optimizer_state_dict"]
    assert len(a["param_groups"]) == len(b["param_groups"]) == 1
    assert float(a["param_groups"][0]["lr"]) == pytest.approx(float(b["param_groups"][0]["lr"]), rel=1e-6)
    for i, state in b["state"].items():
        torch.testing.assert_close(a["state"][i]["exp_avg_sq"], state["exp_avg_sq"], rtol=1e-5, atol=1e-9)
    # The member's last checkpoint is what `platform eval RUN/model_<k>.pt` flies: its exported policy.
    exported = torch.jit.load(str(pop / "policy.pt"))
    obs = torch.randn(8, 36, generator=torch.Generator().manual_seed(0))
    assert torch.equal(checkpoint_actor(pop / "model_2.pt", load_config(pop / "config.yaml"))(obs), exported(obs))
    assert json.loads((pop / "train.json").read_text())["population"]["members"] == len(MEMBERS)


def test_members_with_other_hyperparameters_diverge(runs):
    root, _, summaries, lines = runs
    # "base" and "tuned" share the seed (the same initial networks and environment streams), not the knobs.
    base, tuned = _weights(root / "pop" / "base" / "model_2.pt"), _weights(root / "pop" / "tuned" / "model_2.pt")
    assert max(float((base[k] - tuned[k]).abs().max()) for k in base) > 1e-3
    lr = [[float(r["learning_rate"]) for r in _rows(root / "pop" / n / "metrics.csv")] for n in ("base", "tuned")]
    assert lr[0] != lr[1]
    assert "Episode_Reward/speed" in _rows(root / "pop" / "tuned" / "metrics.csv")[0]
    assert "Episode_Reward/speed" not in _rows(root / "pop" / "base" / "metrics.csv")[0]
    assert [s["name"] for s in summaries] == list(MEMBERS) and all("error" not in s for s in summaries)
    assert len(lines) == 3 and all("base" in line and "tuned" in line and "other" in line for line in lines)


@pytest.mark.parametrize("bad", [float("nan"), float("-inf")])
def test_a_member_that_produces_nan_fails_alone(runs, tmp_path, one_thread, bad):
    root, members, _, _ = runs
    broken = tiny_member("broken", 1, **{"env.reward.scales.time": bad})
    lines: list[str] = []
    summaries = train_population([members[0], broken], [tmp_path / "base", tmp_path / "broken"], log=lines.append)
    assert summaries[1]["error"] == NAN_REWARDS and summaries[1]["failed_at"] == 0
    failure = json.loads((tmp_path / "broken" / "failure.json").read_text())
    assert failure == {"iteration": 0, "error": NAN_REWARDS}
    assert not list((tmp_path / "broken").glob("model_*.pt")) and not (tmp_path / "broken" / "metrics.csv").exists()
    assert any("broken failed at iteration 1" in line for line in lines)
    # The other member went on, unchanged by its neighbour: still the lone run.
    a, b = _weights(tmp_path / "base" / "model_2.pt"), _weights(root / "alone" / "base" / "model_2.pt")
    for key in b:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=1e-5)
