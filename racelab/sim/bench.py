"""Throughput benchmark of `QuadSim` against the eager-torch twin, in one process on one device.

Both simulators start from the same states (drones spread over the track at 0.5–2.5 m, motors at hover)
and fly the same actions (hover thrust plus small random rate commands, redrawn every step from a fixed
seed), so both do the same work, including the collision tests near gate frames.
"""

from __future__ import annotations

import platform as _stdlib_platform
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
import warp as wp

from racelab.provenance import git_commit
from racelab.sim.quadsim import QuadSim
from racelab.sim.torch_reference import TorchQuadSim


@dataclass
class SimBenchResult:
    """One benchmark measurement (rates are per second of wall time)."""

    device: str
    device_name: str
    num_envs: int
    steps: int
    policy_steps_per_s: float
    substeps_per_s: float
    baseline_steps: int
    baseline_policy_steps_per_s: float | None
    baseline_substeps_per_s: float | None
    speedup: float | None
    cuda_graph: bool
    torch_threads: int
    warp_version: str
    torch_version: str
    commit: str

    def to_dict(self) -> dict:
        """Plain dict for JSON."""
        return asdict(self)


def cpu_name() -> str:
    """The CPU model from /proc/cpuinfo (Linux), else what the platform module reports."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return _stdlib_platform.processor() or "cpu"


def _initial_state(num_envs: int, device: torch.device, hover_speed: float, seed: int) -> dict[str, torch.Tensor]:
    g = torch.Generator(device="cpu").manual_seed(seed)
    lo = torch.tensor([-3.0, -4.5, 0.5])
    hi = torch.tensor([3.0, 4.5, 2.5])
    pos = lo + (hi - lo) * torch.rand(num_envs, 3, generator=g)
    return {
        "pos": pos.to(device),
        "quat": torch.tensor([1.0, 0.0, 0.0, 0.0], device=device).expand(num_envs, 4).contiguous(),
        "lin_vel": torch.zeros(num_envs, 3, device=device),
        "ang_vel": torch.zeros(num_envs, 3, device=device),
        "motor_speeds": torch.full((num_envs, 4), hover_speed, device=device),
    }


def _actions(num_envs: int, steps: int, device: torch.device, hover: float, seed: int) -> torch.Tensor:
    g = torch.Generator(device="cpu").manual_seed(seed + 1)
    a = 0.1 * torch.randn(min(steps, 64), num_envs, 4, generator=g)
    a[..., 0] += hover
    return a.to(device)


def _timed(step, actions: torch.Tensor, steps: int, device: torch.device) -> float:
    """Seconds for `steps` calls of step(actions[i % len])."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    start = time.perf_counter()
    for i in range(steps):
        step(actions[i % len(actions)])
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return time.perf_counter() - start


def run_sim_benchmark(
    *,
    device: str = "cpu",
    num_envs: int = 4096,
    steps: int = 200,
    baseline_steps: int | None = None,
    track: str = "powerloop",
    seed: int = 0,
    cuda_graph: bool = True,
) -> SimBenchResult:
    """Time `steps` policy steps of `QuadSim` and `baseline_steps` of the eager-torch twin (0: skip)."""
    dev = torch.device(device)
    # Decaying states (motor lag, PID integrals) reach denormal floats on the CPU, which are ~10× slower.
    torch.set_flush_denormal(True)
    sim = QuadSim(num_envs=num_envs, device=dev, track=track, use_cuda_graph=cuda_graph)
    state = _initial_state(num_envs, dev, sim.hover_motor_speed(), seed)
    actions = _actions(num_envs, steps, dev, sim.vehicle.hover_action(), seed)
    decimation = sim.vehicle.decimation

    sim.set_state(**state)
    _timed(sim.step, actions, 3, dev)  # compile / capture the graph
    sim.set_state(**state)
    elapsed = _timed(sim.step, actions, steps, dev)
    policy_rate = steps * num_envs / elapsed

    if baseline_steps is None:
        baseline_steps = max(2, min(steps, 20))
    base_policy_rate = None
    if baseline_steps > 0:
        ref = TorchQuadSim(num_envs=num_envs, device=dev, track=sim.track)
        ref.set_state(**state)
        _timed(ref.step, actions, 1, dev)
        ref.set_state(**state)
        base_policy_rate = baseline_steps * num_envs / _timed(ref.step, actions, baseline_steps, dev)

    return SimBenchResult(
        device=str(dev),
        device_name=torch.cuda.get_device_name(dev) if dev.type == "cuda" else cpu_name(),
        num_envs=num_envs,
        steps=steps,
        policy_steps_per_s=policy_rate,
        substeps_per_s=policy_rate * decimation,
        baseline_steps=baseline_steps,
        baseline_policy_steps_per_s=base_policy_rate,
        baseline_substeps_per_s=None if base_policy_rate is None else base_policy_rate * decimation,
        speedup=None if base_policy_rate is None else policy_rate / base_policy_rate,
        cuda_graph=cuda_graph and dev.type == "cuda",
        torch_threads=torch.get_num_threads(),
        warp_version=wp.__version__,
        torch_version=torch.__version__,
        commit=git_commit(),
    )
