"""SyncFreePPO is rsl-rl's PPO: same losses, same parameters, same learning-rate schedule, same logs."""

from __future__ import annotations

import copy
import csv

import pytest
import torch
from tensordict import TensorDict

from racelab.config import RaceConfig
from racelab.train.ppo import SyncFreePPO
from racelab.train.trainer import cpu_has_native_bf16, slow_precision_warning, train


def tiny(update: str, iterations: int = 3) -> RaceConfig:
    cfg = RaceConfig()
    cfg.env.num_envs = 16
    cfg.ppo.num_steps_per_env = 16
    cfg.ppo.num_mini_batches = 2
    cfg.ppo.num_learning_epochs = 3
    cfg.ppo.update = update
    cfg.env.termination.episode_length_s = 0.2  # 10 steps: episodes end in every rollout, so the logs fill
    cfg.train.iterations = iterations
    cfg.train.save_interval = 1
    return cfg


def test_same_training_as_rsl_rl_ppo(tmp_path):
    """Three iterations of the real task with each update loop from the same seed: the losses, learning rates
    (the adaptive schedule moves it), logged episode statistics and the final weights agree to float
    rounding (fused Adam and a float32 learning rate against rsl-rl's per-parameter Adam and a Python float).
    """
    runs = {u: tmp_path / u for u in ("rsl_rl", "sync_free")}
    for update, run in runs.items():
        train(tiny(update), run)
    rows = {u: list(csv.DictReader((run / "metrics.csv").open())) for u, run in runs.items()}
    assert len(rows["rsl_rl"]) == len(rows["sync_free"]) == 3
    assert all(r["mean_reward"] != "" and r["mean_episode_length"] != "" for r in rows["sync_free"])
    rates = [float(r["learning_rate"]) for r in rows["rsl_rl"]]
    assert len(set(rates)) > 1, "the adaptive schedule should have moved the learning rate"
    for ref, new in zip(rows["rsl_rl"], rows["sync_free"], strict=True):
        for key in ("Loss/value", "Loss/surrogate", "Loss/entropy", "learning_rate", "mean_reward",
                    "mean_episode_length", "Episode/gates_passed"):
            if ref.get(key, "") == "":
                assert new.get(key, "") == "", key
                continue
            assert float(new[key]) == pytest.approx(float(ref[key]), rel=1e-3, abs=1e-5), key
    ref = torch.load(runs["rsl_rl"] / "model_2.pt", weights_only=False)
    new = torch.load(runs["sync_free"] / "model_2.pt", weights_only=False)
    for part in ("actor_state_dict", "critic_state_dict"):
        for name, tensor in ref[part].items():
            torch.testing.assert_close(new[part][name], tensor, rtol=1e-3, atol=1e-5, msg=f"{part}.{name}")


def test_resume_across_update_loops(tmp_path):
    """A checkpoint written by either loop resumes under the other (the learning rate is a number in one
    and a tensor in the other) and carries its learning rate over."""
    run = tmp_path / "run"
    train(tiny("rsl_rl", 2), run)
    train(tiny("sync_free", 3), run, resume=True)
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    assert [int(r["iteration"]) for r in rows] == [0, 1, 2]
    saved = torch.load(run / "model_2.pt", weights_only=False)
    lr = saved["optimizer_state_dict"]["param_groups"][0]["lr"]
    assert float(lr) == pytest.approx(float(rows[-1]["learning_rate"]))
    train(tiny("rsl_rl", 4), run, resume=True)
    assert len(list(csv.DictReader((run / "metrics.csv").open()))) == 4


def _tiny_parts():
    """4 environments, 3-D observations, 2 actions, 2 steps per rollout: rsl-rl's models and storage."""
    from rsl_rl.models import MLPModel
    from rsl_rl.storage import RolloutStorage

    obs = TensorDict({"policy": torch.zeros(4, 3)}, batch_size=[4])
    groups = {"actor": ["policy"], "critic": ["policy"]}
    actor = MLPModel(obs, groups, "actor", 2, hidden_dims=[8],
                     distribution_cfg={"class_name": "GaussianDistribution", "init_std": 1.0})
    critic = MLPModel(obs, groups, "critic", 1, hidden_dims=[8])
    storage = RolloutStorage("rl", 4, 2, obs, [2], "cpu")
    return obs, actor, critic, storage


@pytest.mark.parametrize("bad", [torch.nan, torch.inf, -torch.inf])
def test_nan_from_the_environment_is_reported(tmp_path, bad):
    """The check is deferred to the end of the rollout but still raises, naming what held the NaN (or the
    infinite reward, which would make every return and loss after it NaN)."""
    obs, actor, critic, storage = _tiny_parts()
    alg = SyncFreePPO(actor, critic, storage, num_mini_batches=1, num_learning_epochs=1)
    for step in range(2):
        alg.act(obs)
        rewards = torch.zeros(4)
        if step == 1:
            rewards[2] = bad
        alg.process_env_step(obs, rewards, torch.zeros(4), {})
    alg.compute_returns(obs)
    with pytest.raises(ValueError, match="rewards returned by the environment contain NaN"):
        alg.update()


def test_rejects_what_it_does_not_implement():
    _, actor, critic, storage = _tiny_parts()
    with pytest.raises(ValueError, match="use ppo.update: rsl_rl"):
        SyncFreePPO(actor, critic, storage, optimizer="sgd")


def test_cuda_graph_loop_on_the_cpu_is_the_sync_free_loop(tmp_path):
    """`ppo.update: cuda_graph` trains on a CPU device too (no graph there): the same run as sync_free."""
    runs = {u: tmp_path / u for u in ("sync_free", "cuda_graph")}
    for update, run in runs.items():
        train(tiny(update, 2), run)
    rows = {u: list(csv.DictReader((run / "metrics.csv").open())) for u, run in runs.items()}
    for ref, new in zip(rows["sync_free"], rows["cuda_graph"], strict=True):
        for key in ("Loss/value", "Loss/surrogate", "learning_rate", "mean_reward"):
            assert new[key] == ref[key], key


def _rollout(alg, obs) -> None:
    g = torch.Generator().manual_seed(3)
    for _ in range(2):
        alg.act(obs)
        alg.process_env_step(obs, torch.randn(4, generator=g), torch.zeros(4), {})
    alg.compute_returns(obs)


def test_a_checkpoint_of_rsl_rl_keeps_this_optimizers_implementation():
    """Loading rsl-rl's checkpoint (plain Adam, step counters on the CPU) must not turn the fused Adam with a
    tensor learning rate into plain Adam: the loaded param groups' flags are this optimizer's own."""
    from rsl_rl.algorithms import PPO

    obs, actor, critic, storage = _tiny_parts()
    ref = PPO(actor, critic, storage, num_mini_batches=1, num_learning_epochs=1)
    _rollout(ref, obs)
    ref.update()
    saved = ref.save()
    assert saved["optimizer_state_dict"]["param_groups"][0]["fused"] in (None, False)

    obs, actor, critic, storage = _tiny_parts()
    alg = SyncFreePPO(actor, critic, storage, num_mini_batches=1, num_learning_epochs=1)
    own = {k: alg.optimizer.param_groups[0][k] for k in ("fused", "foreach", "capturable")}
    alg.load(saved, None, strict=True)
    group = alg.optimizer.param_groups[0]
    assert {k: group[k] for k in own} == own
    assert group["lr"] is alg._lr
    steps = [alg.optimizer.state[p]["step"] for p in group["params"]]
    assert all(s.dtype == torch.float32 and float(s) == 1.0 for s in steps)
    if own["fused"]:
        assert all(s.device == group["params"][0].device for s in steps)
    _rollout(alg, obs)
    alg.update()  # steps with the loaded moments
    assert all(float(alg.optimizer.state[p]["step"]) == 2.0 for p in group["params"])


def _critic_moves(held: int, rewards: tuple[float, ...]) -> list[float]:
    """How far the (input-independent) value prediction moves in each update, one update per reward level:
    returns equal the rewards (γ = 0), 100 epochs at lr 3e-2 on them; the actor held for `held` updates."""
    torch.manual_seed(0)
    obs, actor, critic, storage = _tiny_parts()
    alg = SyncFreePPO(actor, critic, storage, num_mini_batches=1, num_learning_epochs=100, learning_rate=3e-2,
                      schedule="fixed", gamma=0.0, lam=0.0)
    if held:
        alg.hold_actor(held, release_lr=3e-2)
    moves = []
    for reward in rewards:
        before = float(critic(obs).mean().detach())
        for _ in range(2):
            alg.act(obs)
            alg.process_env_step(obs, torch.full((4,), reward), torch.zeros(4), {})
        alg.compute_returns(obs)
        alg.update()
        moves.append(float(critic(obs).mean().detach()) - before)
    assert not alg.actor_held
    return moves


def test_a_held_actors_critic_fits_without_value_clipping():
    """While the actor is held (a fork's new critic), the value loss is unclipped: rsl-rl's clipped loss
    lets the critic move only about clip_param (0.2; Adam's momentum carries it a little past) from the
    rollout's predictions per update, far too little for returns 50 units away. On release the clipping
    is back."""
    (clipped,) = _critic_moves(held=0, rewards=(50.0,))
    assert 0.0 < clipped < 2.0
    fitted, after_release = _critic_moves(held=1, rewards=(50.0, 100.0))
    _, still_held = _critic_moves(held=2, rewards=(50.0, 100.0))
    assert fitted > 20.0 and still_held > 20.0
    assert 0.0 < after_release < still_held / 4


def test_bfloat16_critic_leaves_the_actor_step_exact_and_values_inside_the_clip():
    """`critic_precision` bfloat16: the actor's step reads only float32 actor outputs and the float32 rollout,
    so one update leaves exactly the float32 run's actor; the critic's values differ by the rounding of
    its bfloat16 hidden layers, far inside the value clip (0.2) at values of order 100."""
    from rsl_rl.models import MLPModel
    from rsl_rl.storage import RolloutStorage

    torch.manual_seed(0)
    obs = TensorDict({"policy": torch.randn(64, 6)}, batch_size=[64])
    groups = {"actor": ["policy"], "critic": ["policy"]}
    template = (MLPModel(obs, groups, "actor", 2, hidden_dims=[32, 32],
                         distribution_cfg={"class_name": "GaussianDistribution", "init_std": 1.0}),
                MLPModel(obs, groups, "critic", 1, hidden_dims=[128, 64]))
    with torch.no_grad():
        template[1].mlp[-1].bias.fill_(100.0)  # values of order 100, as the racing task's
    after = {}
    for precision in ("float32", "bfloat16"):
        actor, critic = copy.deepcopy(template)
        storage = RolloutStorage("rl", 64, 4, obs, [2], "cpu")
        alg = SyncFreePPO(actor, critic, storage, num_mini_batches=2, num_learning_epochs=2,
                          critic_precision=precision)
        torch.manual_seed(1)
        g = torch.Generator().manual_seed(3)
        for _ in range(4):
            alg.act(obs)
            alg.process_env_step(obs, 100.0 + torch.randn(64, generator=g), torch.zeros(64), {})
        alg.compute_returns(obs)
        if precision == "bfloat16":
            batch = next(iter(storage.mini_batch_generator(1, 1)))
            exact = critic(batch.observations).detach()
            rounded = alg._critic_values(batch).detach()
            assert rounded.dtype == torch.float32
            assert 0.0 < (rounded - exact).abs().max() < 0.05
        torch.manual_seed(2)  # the same mini-batch permutation in both runs
        alg.update()
        after[precision] = (actor.state_dict(), critic.state_dict())
    for name, tensor in after["float32"][0].items():
        assert torch.equal(after["bfloat16"][0][name], tensor), name
    moved = [not torch.equal(after["bfloat16"][1][k], v) for k, v in after["float32"][1].items()]
    assert any(moved)


def test_bfloat16_critic_is_refused_where_it_is_not_implemented():
    with pytest.raises(ValueError, match="critic_precision bfloat16 needs ppo.update sync_free or cuda_graph"):
        RaceConfig.model_validate({"ppo": {"update": "rsl_rl", "critic_precision": "bfloat16"}})
    _, actor, critic, storage = _tiny_parts()
    with pytest.raises(ValueError, match="critic_precision must be"):
        SyncFreePPO(actor, critic, storage, critic_precision="float16")


def test_training_with_a_bfloat16_critic(tmp_path):
    """The trainer passes the option through: the first update's actor side (surrogate loss, adaptive learning
    rate, action std) is the float32 run's, the value loss differs by rounding only; the run resumes."""
    runs = {p: tmp_path / p for p in ("float32", "bfloat16")}
    for precision, run in runs.items():
        cfg = tiny("sync_free", 2)
        cfg.ppo.critic_precision = precision
        train(cfg, run)
    first = {p: next(csv.DictReader((run / "metrics.csv").open())) for p, run in runs.items()}
    for key in ("Loss/surrogate", "learning_rate", "action_std"):
        assert first["bfloat16"][key] == first["float32"][key], key
    assert float(first["bfloat16"]["Loss/value"]) == pytest.approx(float(first["float32"]["Loss/value"]), rel=0.05)
    cfg = tiny("sync_free", 3)
    cfg.ppo.critic_precision = "bfloat16"
    train(cfg, runs["bfloat16"], resume=True)
    assert len(list(csv.DictReader((runs["bfloat16"] / "metrics.csv").open()))) == 3


def test_a_bfloat16_critic_on_a_cpu_without_hardware_bfloat16_is_warned_about(tmp_path, capsys):
    """Emulated bfloat16 makes a CPU training ~20x slower (docs/PERFORMANCE.md); `platform train` says so."""
    cfg = tiny("sync_free", 1)
    assert slow_precision_warning(cfg, native_bf16=False) is None  # float32: nothing to say
    cfg.ppo.critic_precision = "bfloat16"
    assert "ppo.critic_precision=float32" in slow_precision_warning(cfg, native_bf16=False)
    assert slow_precision_warning(cfg, native_bf16=True) is None
    cfg.train.device = "cuda"
    assert slow_precision_warning(cfg, native_bf16=False) is None
    cfg.train.device = "cpu"
    train(cfg, tmp_path / "run")
    warned = "no hardware bfloat16" in capsys.readouterr().err
    assert warned == (not cpu_has_native_bf16())
