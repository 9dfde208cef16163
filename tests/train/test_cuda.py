"""The task kernels and the training loop on CUDA against the CPU (skipped without a GPU)."""

from __future__ import annotations

import csv

import pytest
import torch

from racelab.config import RaceConfig
from racelab.tasks import RacingEnv
from racelab.train.trainer import train

from ..conftest import cuda_devices

CUDA = cuda_devices() or [pytest.param("cuda", marks=pytest.mark.skip("no CUDA"))]


@pytest.mark.parametrize("device", CUDA)
def test_racing_env_on_cuda_matches_cpu(device):
    """Same seed, same actions: the curriculum resets (per-environment Warp RNG), observations, rewards and
    dones of the CUDA task kernels agree with the CPU's, up to float rounding."""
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


@pytest.mark.parametrize("device", CUDA)
def test_training_on_cuda_sync_free_matches_rsl_rl(device, tmp_path):
    """The sync-free update (fused Adam, learning rate on the device) against rsl-rl's loop on the GPU."""
    rows = {}
    for update in ("rsl_rl", "sync_free"):
        cfg = RaceConfig()
        cfg.env.num_envs = 256
        cfg.env.termination.episode_length_s = 0.2
        cfg.ppo.num_steps_per_env = 16
        cfg.ppo.update = update
        cfg.train.iterations = 3
        cfg.train.device = device
        train(cfg, tmp_path / update)
        rows[update] = list(csv.DictReader((tmp_path / update / "metrics.csv").open()))
    for ref, new in zip(rows["rsl_rl"], rows["sync_free"], strict=True):
        for key in ("Loss/value", "Loss/surrogate", "learning_rate", "mean_reward"):
            assert float(new[key]) == pytest.approx(float(ref[key]), rel=1e-2, abs=1e-4), key
