"""The Warp kernel against the eager-torch twin, and the CPU against CUDA."""

from __future__ import annotations

import pytest
import torch

from racelab.sim import QuadSim
from racelab.sim.torch_reference import TorchQuadSim

from ..conftest import cuda_devices


def random_flights(num_envs: int, seed: int) -> tuple[dict[str, torch.Tensor], list[torch.Tensor]]:
    """Random starts over the powerloop track (many near or inside gate frames) and random actions."""
    g = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor([-3.0, -4.5, 0.05]), torch.tensor([3.0, 4.5, 2.5])
    quat = torch.randn(num_envs, 4, generator=g) * 0.15
    quat[:, 0] = 1.0
    state = {
        "pos": lo + (hi - lo) * torch.rand(num_envs, 3, generator=g),
        "quat": quat / quat.norm(dim=1, keepdim=True),
        "lin_vel": torch.randn(num_envs, 3, generator=g) * 3.0,
        "ang_vel": torch.randn(num_envs, 3, generator=g),
        "motor_speeds": torch.full((num_envs, 4), 1734.0),
    }
    actions = []
    for _ in range(60):
        a = torch.rand(num_envs, 4, generator=g) * 2 - 1
        a[:, 0] = a[:, 0] * 0.4 - 0.1
        actions.append(a)
    return state, actions


def with_payloads(sims, num_envs: int, seed: int) -> None:
    """The same random mass (× U(0.9, 1.1)) per environment in every simulator of `sims`."""
    g = torch.Generator().manual_seed(seed)
    inv_mass = 1.0 / (sims[0].vehicle.mass * (0.9 + 0.2 * torch.rand(num_envs, generator=g)))
    for sim in sims:
        sim.params.inv_mass.copy_(inv_mass)


def test_kernel_matches_the_eager_torch_twin():
    n = 256
    state, actions = random_flights(n, seed=5)
    sim = QuadSim(num_envs=n)
    ref = TorchQuadSim(num_envs=n, device="cpu", track=sim.track)
    with_payloads([sim, ref], n, seed=6)
    sim.set_state(**state)
    ref.set_state(**state)
    for a in actions:
        sim.step(a)
        ref.step(a)
    # Same contact decisions; trajectories equal up to float32 rounding (amplified by contacts).
    assert int(sim.contact_count.sum()) > 100
    assert torch.equal(sim.contact_count, ref.contact_count)
    assert torch.allclose(sim.pos, ref.pos, atol=2e-3)
    assert torch.allclose(sim.quat, ref.quat, atol=1e-3)
    assert torch.allclose(sim.ang_vel, ref.ang_vel, atol=1e-2)
    assert torch.allclose(sim.motor_speeds, ref.motor_speeds, rtol=1e-3, atol=1.0)


@pytest.mark.parametrize("device", cuda_devices() or [pytest.param("cuda", marks=pytest.mark.skip("no CUDA"))])
@pytest.mark.parametrize("graph", [True, False])
def test_cuda_matches_cpu(device, graph):
    n = 512
    state, actions = random_flights(n, seed=9)
    cpu = QuadSim(num_envs=n)
    gpu = QuadSim(num_envs=n, device=device, use_cuda_graph=graph)
    cpu.set_state(**state)
    gpu.set_state(**{k: v.to(device) for k, v in state.items()})
    mismatched_contacts = 0
    for a in actions:
        cpu.step(a)
        gpu.step(a.to(device))
    mismatched_contacts = int((cpu.contact_count != gpu.contact_count.cpu()).sum())
    assert int(cpu.contact_count.sum()) > 100
    assert mismatched_contacts <= n // 100  # rare float-rounding flips at the edge of a contact
    same = (cpu.contact_count == gpu.contact_count.cpu())
    assert torch.allclose(cpu.pos[same], gpu.pos.cpu()[same], atol=5e-3)
    assert torch.allclose(cpu.quat[same], gpu.quat.cpu()[same], atol=5e-3)


@pytest.mark.parametrize("num_envs", [13, 64])
def test_cpu_lane_kernel_equals_the_one_env_per_thread_kernel(num_envs):
    """The CPU's 8-lane kernel against the kernel CUDA runs (here on the CPU), including a partial lane.

    Both run the same lane functions, one lane per thread or eight, so every float is the same.
    """
    state, actions = random_flights(num_envs, seed=21)
    lanes = QuadSim(num_envs=num_envs)
    plain = QuadSim(num_envs=num_envs, cpu_lanes=False)
    with_payloads([lanes, plain], num_envs, seed=22)
    lanes.set_state(**state)
    plain.set_state(**state)
    for a in actions:
        lanes.step(a)
        plain.step(a)
    assert int(plain.contact_count.sum()) > 0
    for name in ("pos", "quat", "lin_vel", "ang_vel", "motor_speeds", "contact", "contact_count"):
        assert torch.equal(getattr(lanes, name), getattr(plain, name)), name
    assert torch.equal(lanes._rate_integral, plain._rate_integral)
    assert torch.equal(lanes._prev_rate, plain._prev_rate)
