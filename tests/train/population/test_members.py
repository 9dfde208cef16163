"""The up-front check of a population's configurations, and its environment: slice k is a lone env."""

from __future__ import annotations

import pytest
import torch

from racelab.config import ConfigError
from racelab.tasks import RacingEnv
from racelab.tasks.population_env import PopulationEnv
from racelab.train.population import check_members
from tests.train.population.conftest import beside_a_good_member, tiny_member


def step_side_by_side(pop: PopulationEnv, alone: list[RacingEnv], steps: int = 16) -> None:
    """Step the population and each member's lone env under the same random actions: member k's slice has
    the lone env's observations, rewards, dones, reset kinds and episode sums at every step, and its log at
    the end of every 8-step rollout.
    """
    g = torch.Generator().manual_seed(0)
    for step in range(steps):
        actions = [torch.rand(16, 4, generator=g) * 2 - 1 for _ in alone]
        obs, rew, done, extras = pop.step(torch.cat(actions))
        for k, env in enumerate(alone):
            o, r, d, e = env.step(actions[k])
            rows = pop.member_slice(k)
            assert torch.equal(obs["policy"][rows], o["policy"]) and torch.equal(rew[rows], r), (step, k)
            assert torch.equal(done[rows], d) and torch.equal(pop.reset_kind[rows], env.reset_kind), (step, k)
            for term in env._term_names:
                assert torch.equal(pop.episode_sums[term][rows], env.episode_sums[term]), (step, k, term)
            if (step + 1) % 8 == 0:
                assert extras["log"][k].keys() == e["log"].keys()
                for name, value in e["log"].items():
                    assert float(extras["log"][k][name]) == pytest.approx(float(value), rel=1e-6), name


@pytest.mark.parametrize(("key", "value", "named"), [
    ("env.num_envs", 32, "env.num_envs"),
    ("env.termination.z_max", 4.0, "env.termination"),
    ("ppo.actor_hidden_dims", [64, 64], "ppo.actor_hidden_dims"),
    ("ppo.num_mini_batches", 4, "ppo.num_mini_batches"),
    ("train.iterations", 5, "train.iterations"),
])
def test_a_shared_key_that_differs_is_named_with_the_members(key, value, named):
    members = [tiny_member("a", 0), tiny_member("b", 1), tiny_member("c", 2, **{key: value})]
    with pytest.raises(ConfigError, match=rf"^{named} must be the same .*member 0 \(a\).*member 2 \(c\)") as err:
        check_members(members)
    assert "member 1" not in str(err.value)


def test_per_member_knobs_pass_and_unsupported_settings_are_refused():
    check_members([tiny_member("a", 0), tiny_member("b", 5, **{
        "ppo.learning_rate": 1e-3, "ppo.gamma": 0.9, "env.reward.scales.gate": 1.0, "env.curriculum.enabled": False,
        "env.randomization.kp_yaw": {"low": 1.0, "high": 1.0}, "ppo.init_noise_std": 0.3})])
    with pytest.raises(ConfigError, match="train.eval_interval: member 1 \\(b\\) sets 5; a population needs 0"):
        check_members([tiny_member("a", 0), tiny_member("b", 0, **{"train.eval_interval": 5})])
    with pytest.raises(ConfigError, match="distinct names"):
        check_members([tiny_member("a", 0), tiny_member("a", 1)])


def test_each_slice_of_the_population_env_steps_as_a_lone_env():
    """Rewards, dones, observations and the curriculum's resets of member k equal those of a lone RacingEnv
    with member k's config and seed, under the same actions."""
    members = [tiny_member("a", 0), tiny_member("b", 1, **{
        "env.reward.scales.speed": 0.5, "env.reward.scales.death": -10.0,
        "env.randomization.drag_xy": {"low": 1.5, "high": 2.0},
        "env.curriculum.stages": [{"until": 1.0, "unlocked": 7, "p0": 0.0}], "env.reward.progress": "projection",
        "env.reward.entry_threshold": 0.3, "env.reward.scales.entry": 1.0}),
        tiny_member("c", 2, **{"env.reward.sigma_d": 1.0, "env.reward.scales.entry": 2.0})]
    seeds = [3, 4, 5]
    pop = PopulationEnv([m.env for m in members], seeds=seeds, total_iterations=2, num_steps_per_env=8)
    alone = [RacingEnv(m.env, seed=s, total_iterations=2, num_steps_per_env=8)
             for m, s in zip(members, seeds, strict=True)]
    step_side_by_side(pop, alone)
    assert torch.equal(pop.sim.params.drag_coef[16:32], alone[1].sim.params.drag_coef)
    assert "speed" in pop.member_term_names[1] and "speed" not in pop.member_term_names[0]


def test_a_population_that_cannot_fit_the_device_is_refused_with_the_estimate():
    from racelab.config import RaceConfig
    from racelab.train.population.memory import check_fits, estimate_bytes

    members = [RaceConfig() for _ in range(16)]  # the seed's 4096 envs each
    one = estimate_bytes(members[:1])
    assert estimate_bytes(members) > 15 * one  # grows with K (the same per member)
    check_fits(members, free_bytes=80 * 2**30)
    with pytest.raises(ConfigError, match=r"16 members × 4096 envs needs at least \d+\.\d GiB .* at most 3 such"):
        check_fits(members, free_bytes=int(3.5 * one))


#: Two reward programs with other terms than the built-in ones and than each other (one shares "gate").
PROGRAM_A = """def reward_terms(s):
    to_gate = s.gate_pos - s.pos
    align = (s.lin_vel * to_gate).sum(dim=1) / (to_gate.norm(dim=1) + 1e-6)
    return {"progress": torch.clamp(s.progress_delta, -1.0, 1.0) * 15.0, "gate": s.passed.float() * 55.0,
            "align": torch.tanh(align / 3.0) * 0.5}
"""
PROGRAM_B = """def reward_terms(s):
    return {"height": -0.1 * torch.abs(s.pos[:, 2] - 1.0), "rates": -0.01 * (s.ang_vel ** 2).sum(dim=1),
            "time": -0.08 * s.dt}
"""


def test_members_with_their_own_reward_programs_step_as_lone_envs():
    """A member's program sees its own N rows, as a lone run's program does: the rewards, episode sums and
    logs of each slice are the lone env's, beside a member with the built-in terms."""
    members = [tiny_member("a", 0, **{"env.reward.code": PROGRAM_A}), tiny_member("b", 1),
               tiny_member("c", 2, **{"env.reward.code": PROGRAM_B})]
    check_members(members)  # a program is a per-member knob
    seeds = [3, 4, 5]
    pop = PopulationEnv([m.env for m in members], seeds=seeds, total_iterations=2, num_steps_per_env=8)
    alone = [RacingEnv(m.env, seed=s, total_iterations=2, num_steps_per_env=8)
             for m, s in zip(members, seeds, strict=True)]
    assert pop.member_term_names == [env._term_names for env in alone]
    assert pop.member_term_names[2] == ["height", "rates", "time"]
    step_side_by_side(pop, alone)


def test_a_members_program_that_fails_on_the_start_states_fails_that_member_alone():
    """A lone run of it fails on construction; in a population its rows get NaN rewards, with the reason."""
    from racelab.tasks.reward_check import RewardCodeError

    broken = "def reward_terms(s):\n    return {'x': s.pos.sum(dim=1) / 0.0}\n"
    members = [tiny_member("a", 0), tiny_member("b", 1, **{"env.reward.code": broken})]
    with pytest.raises(RewardCodeError, match=r"term 'x' is not finite in 16 of 16 states"):
        RacingEnv(members[1].env, seed=1, total_iterations=2, num_steps_per_env=8)
    pop = PopulationEnv([m.env for m in members], seeds=[0, 1], total_iterations=2, num_steps_per_env=8)
    assert pop.member_errors == {1: "reward program, on the start states: term 'x' is not finite in 16 of 16 "
                                    "states"}
    alone = RacingEnv(members[0].env, seed=0, total_iterations=2, num_steps_per_env=8)
    actions = torch.full((16, 4), 0.5)
    _, rew, _, _ = pop.step(torch.cat([actions, actions]))
    _, r, _, _ = alone.step(actions)
    assert torch.equal(rew[:16], r) and torch.isnan(rew[16:]).all()


#: Passes the checks on the start states (all at rest), then changes its term names once the drones move.
PROGRAM_CHANGES_TERMS = """def reward_terms(s):
    if float(s.speed.sum()) > 1e-3:
        return {"still": s.speed * 0.0, "moving": s.speed}
    return {"still": s.speed * 0.0}
"""


def test_a_program_that_fails_while_training_fails_its_member_alone(tmp_path, one_thread):
    from racelab.train.population import train_population

    members, pop, step = beside_a_good_member(**{"env.reward.code": PROGRAM_CHANGES_TERMS})
    assert torch.isnan(step()).any()
    assert pop.member_errors == {1: "reward program: the reward program changed its term names to ['moving', "
                                    "'still']"}
    summaries = train_population(members, [tmp_path / "a", tmp_path / "bad"], log=lambda _line: None)
    assert "error" not in summaries[0] and summaries[1]["error"].startswith("reward program: ")
    assert (tmp_path / "a" / "model_2.pt").is_file()
