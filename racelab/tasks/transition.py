"""What the reward terms and reward programs see of one policy step (no simulator import: the reward-code
check process loads this without Warp).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class StepTransition:
    """What the reward terms see of one policy step. Shapes: (num_envs,) unless noted."""

    passed: torch.Tensor  # bool, the target gate was passed (eq. 4)
    progress_delta: torch.Tensor  # G(t) − G(t−1) of the active progress measure, before clamping
    tight_pair: torch.Tensor  # bool, the target (before the pass) is the 2nd gate of a tight pair
    speed: torch.Tensor  # |v| [m/s]
    action_delta_sq: torch.Tensor  # ‖a_t − a_{t−1}‖²
    crash: torch.Tensor  # bool, contact after the warm-up
    entry: torch.Tensor  # bool, the one-time entry half-plane bonus fires
    # Filled only for reward programs (racelab.tasks.reward_program), which may read any of these:
    pos: torch.Tensor | None = None  # (N, 3) world position [m]
    lin_vel: torch.Tensor | None = None  # (N, 3) world velocity [m/s]
    ang_vel: torch.Tensor | None = None  # (N, 3) body rates [rad/s]
    quat: torch.Tensor | None = None  # (N, 4) attitude (w, x, y, z), body → world
    actions: torch.Tensor | None = None  # (N, 4) this step's actions in [−1, 1]
    gate_pos: torch.Tensor | None = None  # (N, 3) centre of the target gate (after a pass: the new one)
    gate_normal: torch.Tensor | None = None  # (N, 3) its normal (pointing toward the approach side)
    next_gate_pos: torch.Tensor | None = None  # (N, 3) centre of the gate after the target
    gate_local: torch.Tensor | None = None  # (N, 3) position in the target gate's frame [m]
    dt: float = 0.02  # policy step [s]
