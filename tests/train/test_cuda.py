"""The task kernels and the training loop on CUDA against the CPU (skipped without a GPU)."""

from __future__ import annotations

import csv

import pytest
import torch

from racelab.config import RaceConfig

from ..conftest import cuda_devices

CUDA = cuda_devices() or [pytest.param("cuda", marks=pytest.mark.skip("no CUDA"))]


@pytest.mark.parametrize("device", CUDA)
def test_racing_env_on_cuda_matches_cpu(device):
    """Same seed, same actions: the curriculum resets (per-environment Warp RNG), observations, rewards and
    dones of the CUDA task kernels agree with the CPU's, up to float rounding."""
    from racelab.tasks import RacingEnv  # here, not at the top: the PPO-only test below runs without warp

    cfg = RaceConfig().env
    cfg.num_envs = 512
    cfg.termination.episode_length_s = 0.2  # time-outs every 10 steps: the reset kernel runs twice
    envs = {d: RacingEnv(cfg, device=d, seed=3, total_iterations=100, start_iteration=60) for d in ("cpu", device)}
    obs = {d: e.get_observations() for d, e in envs.items()}
    for group in ("policy", "privileged"):
        torch.testing.assert_close(obs[device][group].cpu(), obs["cpu"][group], atol=1e-4, rtol=1e-4)
    g = torch.Generator().manual_seed(0)
    ended = 0
    for _ in range(20):
        a = torch.rand(cfg.num_envs, 4, generator=g) * 0.4 - 0.2
        out = {d: e.step(a.to(d)) for d, e in envs.items()}
        same = out["cpu"][2] == out[device][2].cpu()
        ended += int(out["cpu"][2].sum())
        assert int((~same).sum()) <= cfg.num_envs // 100  # rare flips at a termination threshold
        torch.testing.assert_close(out[device][1].cpu()[same], out["cpu"][1][same], atol=2e-3, rtol=1e-3)
        torch.testing.assert_close(out[device][0]["policy"].cpu()[same], out["cpu"][0]["policy"][same],
                                   atol=2e-3, rtol=1e-3)
    assert ended >= cfg.num_envs


def _train_briefly(update: str, device: str, run_dir) -> list[dict]:
    """3 iterations of the real task, 256 envs, 16 steps each, checkpoint every iteration: metrics.csv rows."""
    from racelab.train.trainer import train

    cfg = RaceConfig()
    cfg.env.num_envs = 256
    cfg.env.termination.episode_length_s = 0.2
    cfg.ppo.num_steps_per_env = 16
    cfg.ppo.update = update
    cfg.train.iterations = 3
    cfg.train.save_interval = 1
    cfg.train.device = device
    train(cfg, run_dir)
    return list(csv.DictReader((run_dir / "metrics.csv").open()))


@pytest.mark.parametrize("device", CUDA)
def test_training_on_cuda_sync_free_matches_rsl_rl(device, tmp_path):
    """The sync-free update (fused Adam, learning rate on the device) against rsl-rl's loop on the GPU."""
    rows = {update: _train_briefly(update, device, tmp_path / update) for update in ("rsl_rl", "sync_free")}
    for ref, new in zip(rows["rsl_rl"], rows["sync_free"], strict=True):
        for key in ("Loss/value", "Loss/surrogate", "learning_rate", "mean_reward"):
            assert float(new[key]) == pytest.approx(float(ref[key]), rel=1e-2, abs=1e-4), key


@pytest.mark.parametrize(("obs_normalization", "held", "critic_precision"),
                         [(False, 0, "float32"), (True, 0, "float32"), (False, 2, "float32"), (False, 0, "bfloat16")])
@pytest.mark.parametrize("device", CUDA)
def test_cuda_graph_update_replays_the_sync_free_step(device, obs_normalization, held, critic_precision):
    """GraphedPPO (mini-batch step captured once, then replayed) against SyncFreePPO's eager steps from the
    same weights, rollouts and generator state: same parameters, Adam moments, learning rate and losses.
    With observation normalisers too: rsl-rl's replaces its `_std` tensor at every update, which a graph
    captured before would not see. With `held`, the first updates train the critic alone (`hold_actor`, a
    fork of a policy folder): the actor stays as it was, and the graph is captured again on release. With a
    bfloat16 critic the autocast region is captured too: the replays must cast the weights Adam just changed."""
    import copy

    from rsl_rl.models import MLPModel
    from rsl_rl.storage import RolloutStorage
    from tensordict import TensorDict

    from racelab.train.ppo import GraphedPPO, SyncFreePPO

    n, steps = 64, 8
    obs = TensorDict({"policy": torch.zeros(n, 5, device=device), "privileged": torch.zeros(n, 2, device=device)},
                     batch_size=[n], device=device)
    groups = {"actor": ["policy"], "critic": ["policy", "privileged"]}
    torch.manual_seed(0)
    actor = MLPModel(obs, groups, "actor", 3, hidden_dims=[16, 16], obs_normalization=obs_normalization,
                     distribution_cfg={"class_name": "racelab.train.ppo:SyncFreeGaussianDistribution",
                                       "init_std": 1.0}).to(device)
    critic = MLPModel(obs, groups, "critic", 1, hidden_dims=[16], obs_normalization=obs_normalization).to(device)
    algs = {}
    for cls in (SyncFreePPO, GraphedPPO):
        storage = RolloutStorage("rl", n, steps, obs, [3], device)
        algs[cls.__name__] = cls(copy.deepcopy(actor), copy.deepcopy(critic), storage, num_mini_batches=4,
                                 num_learning_epochs=2, schedule="adaptive", desired_kl=0.001, device=device,
                                 critic_precision=critic_precision)
    losses = {}
    start = [p.detach().clone() for p in actor.parameters()]
    for name, alg in algs.items():
        torch.manual_seed(1)
        g = torch.Generator(device=device).manual_seed(2)
        losses[name] = []
        if held:
            alg.hold_actor(held, release_lr=5e-4)
        for update in range(3):  # 3 updates x 8 mini-batches: 2 warm-up steps, 1 capture, 21 replays
            with torch.inference_mode():  # as rsl-rl's runner collects
                for _ in range(steps):
                    o = TensorDict({k: torch.randn(n, v.shape[1], device=device, generator=g)
                                    for k, v in obs.items()}, batch_size=[n], device=device)
                    alg.act(o)
                    alg.process_env_step(o, torch.randn(n, device=device, generator=g),
                                         torch.rand(n, device=device, generator=g) < 0.1, {})
                alg.compute_returns(o)
            losses[name].append(alg.update())
            # what the runner logs as the action std after an update
            losses[name][-1]["action_std"] = float(alg.actor.output_std.mean())
            if update < held:
                assert all(torch.equal(p, q) for p, q in zip(alg.actor.parameters(), start, strict=True))
                assert alg.actor_held == (update + 1 < held)
        if held:
            assert not torch.equal(next(alg.actor.parameters()), start[0]), "released: the actor learns"
    graphed, eager = algs["GraphedPPO"], algs["SyncFreePPO"]
    assert graphed._graph is not None
    for ref, new in zip(losses["SyncFreePPO"], losses["GraphedPPO"], strict=True):
        assert new == pytest.approx(ref, rel=1e-5, abs=1e-7)
    assert graphed.learning_rate == pytest.approx(eager.learning_rate, rel=1e-6)
    assert len({round(x["value"], 6) for x in losses["GraphedPPO"]}) == 3, "the updates should differ"
    for (name, p), q in zip(eager.actor.named_parameters(), graphed.actor.parameters(), strict=True):
        torch.testing.assert_close(q, p, rtol=1e-5, atol=1e-6, msg=name)
    if obs_normalization:
        std = graphed.actor.obs_normalizer._std
        torch.testing.assert_close(std, eager.actor.obs_normalizer._std)
        assert any(std is buf for _, _, buf in graphed._captured_buffers), "the graph's own tensor holds the std"
    for p, q in zip(eager.critic.parameters(), graphed.critic.parameters(), strict=True):
        torch.testing.assert_close(q, p, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(graphed.optimizer.state[q]["exp_avg_sq"], eager.optimizer.state[p]["exp_avg_sq"],
                                   rtol=1e-5, atol=1e-9)


@pytest.mark.parametrize("device", CUDA)
def test_training_on_cuda_cuda_graph_matches_sync_free(device, tmp_path):
    """The whole trainer with `ppo.update: cuda_graph` on the GPU: the sync-free run's logs and weights."""
    rows, weights = {}, {}
    for update in ("sync_free", "cuda_graph"):
        rows[update] = _train_briefly(update, device, tmp_path / update)
        weights[update] = torch.load(tmp_path / update / "model_2.pt", weights_only=False)["actor_state_dict"]
    for ref, new in zip(rows["sync_free"], rows["cuda_graph"], strict=True):
        for key in ("Loss/value", "Loss/surrogate", "learning_rate", "mean_reward", "action_std"):
            assert float(new[key]) == pytest.approx(float(ref[key]), rel=1e-4, abs=1e-6), key
    for name, tensor in weights["sync_free"].items():
        torch.testing.assert_close(weights["cuda_graph"][name], tensor, rtol=1e-4, atol=1e-6, msg=name)
