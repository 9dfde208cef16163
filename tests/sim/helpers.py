"""Shared set-ups for the simulator tests."""

from __future__ import annotations

import torch

from racelab.sim import QuadSim

#: A point of the powerloop track far from every gate frame (gates span x ∈ [−2.2, 2.7], y ∈ [−4.2, 4.2]).
OPEN_AIR = (6.0, 0.0, 1.5)


def hovering(num_envs: int = 1, *, pos=OPEN_AIR, device: str = "cpu", **state) -> QuadSim:
    """A simulator with every drone level at `pos`, motors at hover speed."""
    sim = QuadSim(num_envs=num_envs, device=device)
    full = {"pos": torch.tensor(pos), "motor_speeds": torch.full((4,), sim.hover_motor_speed())}
    full.update(state)
    sim.set_state(**full)
    return sim


def action(sim: QuadSim, thrust: float | None = None, roll=0.0, pitch=0.0, yaw=0.0) -> torch.Tensor:
    a0 = sim.vehicle.hover_action() if thrust is None else thrust
    return torch.tensor([a0, roll, pitch, yaw], dtype=torch.float32).expand(sim.num_envs, 4).contiguous()
