"""Batched rotation helpers in torch, (w, x, y, z) quaternions: the eager twin, the task and its resets."""

from __future__ import annotations

import torch


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """(w, x, y, z) unit quaternions → body-to-world rotation matrices. Shape: (N, 4) → (N, 3, 3)."""
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(*q.shape[:-1], 3, 3)


def quat_from_euler_zyx(roll: torch.Tensor, pitch: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """Q = q_z(yaw) ⊗ q_y(pitch) ⊗ q_x(roll), (w, x, y, z). Shape: (N,) each → (N, 4)."""
    cr, sr = torch.cos(roll / 2), torch.sin(roll / 2)
    cp, sp = torch.cos(pitch / 2), torch.sin(pitch / 2)
    cy, sy = torch.cos(yaw / 2), torch.sin(yaw / 2)
    return torch.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        dim=-1,
    )


def quat_from_matrix(m: torch.Tensor) -> torch.Tensor:
    """Rotation matrices → (w, x, y, z) quaternions with w ≥ 0 (Shepperd's method). Shape: (N, 3, 3) → (N, 4)."""
    m00, m11, m22 = m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]
    trace = m00 + m11 + m22
    candidates = torch.stack([trace, m00, m11, m22], dim=1)
    which = candidates.argmax(dim=1)
    q = torch.zeros(m.shape[0], 4, dtype=m.dtype, device=m.device)
    # Each branch divides by its largest component, which is ≥ 1/2, so it stays well conditioned.
    s0 = torch.sqrt((1 + trace).clamp(min=1e-12)) * 2
    s1 = torch.sqrt((1 + m00 - m11 - m22).clamp(min=1e-12)) * 2
    s2 = torch.sqrt((1 + m11 - m00 - m22).clamp(min=1e-12)) * 2
    s3 = torch.sqrt((1 + m22 - m00 - m11).clamp(min=1e-12)) * 2
    b0 = torch.stack([0.25 * s0, (m[:, 2, 1] - m[:, 1, 2]) / s0, (m[:, 0, 2] - m[:, 2, 0]) / s0,
                      (m[:, 1, 0] - m[:, 0, 1]) / s0], dim=1)
    b1 = torch.stack([(m[:, 2, 1] - m[:, 1, 2]) / s1, 0.25 * s1, (m[:, 0, 1] + m[:, 1, 0]) / s1,
                      (m[:, 0, 2] + m[:, 2, 0]) / s1], dim=1)
    b2 = torch.stack([(m[:, 0, 2] - m[:, 2, 0]) / s2, (m[:, 0, 1] + m[:, 1, 0]) / s2, 0.25 * s2,
                      (m[:, 1, 2] + m[:, 2, 1]) / s2], dim=1)
    b3 = torch.stack([(m[:, 1, 0] - m[:, 0, 1]) / s3, (m[:, 0, 2] + m[:, 2, 0]) / s3,
                      (m[:, 1, 2] + m[:, 2, 1]) / s3, 0.25 * s3], dim=1)
    for k, b in enumerate((b0, b1, b2, b3)):
        q = torch.where((which == k)[:, None], b, q)
    q = q * torch.where(q[:, :1] < 0, -1.0, 1.0)
    return q / q.norm(dim=1, keepdim=True)
