"""Vehicle parameters of the Crazyflie 2.x and their per-environment arrays.

`VehicleParams` is the typed configuration (defaults: REFERENCE §1–2). `EnvParams` holds the parameters
that may differ between environments (thrust-to-weight, mass, drag, PID gains) as torch tensors of shape
(num_envs, ...) on the simulator's device; the Warp kernel reads them through zero-copy views, so writing
into them (e.g. domain randomisation at reset) takes effect at the next step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field


class VehicleParams(BaseModel):
    """Nominal Crazyflie 2.x model and rate controller (REFERENCE §1–2)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    mass: float = Field(0.0282, gt=0, description="Total mass m [kg] (body 0.025 + 4 props × 0.0008).")
    gravity: float = Field(9.81, gt=0, description="Gravity [m/s²], acting along −z (z up).")
    inertia: tuple[float, float, float] = Field(
        (1.6572e-5, 1.6656e-5, 2.9262e-5), description="Diagonal body inertia J [kg·m²]."
    )
    body_size: tuple[float, float, float] = Field(
        (0.13, 0.13, 0.03), description="Collision box edge lengths [m] in the body frame."
    )
    arm_length: float = Field(0.043, gt=0, description="Arm length [m]; rotors at (±r, ±r, 0), r = l·√2/2.")
    k_eta: float = Field(2.3e-8, gt=0, description="Rotor thrust coefficient [N/(rad/s)²]: f = k_eta·ω².")
    k_m: float = Field(7.8e-10, gt=0, description="Rotor yaw-torque coefficient [N·m/(rad/s)²].")
    motor_speed_max: float = Field(2500.0, gt=0, description="Upper motor speed limit [rad/s] (lower is 0).")
    motor_tau: float = Field(0.005, gt=0, description="First-order motor time constant τ_m [s].")
    thrust_to_weight: float = Field(3.15, gt=0, description="Collective-thrust command scale (T/W).")
    drag_coef: tuple[float, float, float] = Field(
        (9.1785e-7, 9.1785e-7, 10.311e-7),
        description="Body-frame drag K: F = −(Σω_i)·K⊙v_body [N·s/(m·rad)].",
    )
    max_rate: tuple[float, float, float] = Field(
        (100.0, 100.0, 200.0), description="Body-rate command at |a|=1 for roll, pitch, yaw [deg/s]."
    )
    kp: tuple[float, float, float] = Field((250.0, 250.0, 120.0), description="Rate PID Kp (roll, pitch, yaw).")
    ki: tuple[float, float, float] = Field((500.0, 500.0, 16.7), description="Rate PID Ki (roll, pitch, yaw).")
    kd: tuple[float, float, float] = Field((2.5, 2.5, 0.0), description="Rate PID Kd on the measured rate.")
    integral_limit: tuple[float, float, float] = Field(
        (33.3, 33.3, 166.7), description="Clamp of the rate-error integral ∫e (roll, pitch, yaw)."
    )
    sim_dt: float = Field(0.002, gt=0, description="Physics step [s] (500 Hz); the PID runs at this rate.")
    decimation: int = Field(10, ge=1, description="Physics substeps per policy step (policy at 50 Hz).")

    @property
    def policy_dt(self) -> float:
        """Duration of one policy step [s]."""
        return self.sim_dt * self.decimation

    @property
    def rotor_positions(self) -> np.ndarray:
        """Rotor positions in the body frame, shape (4, 3), in the order (r,r), (r,−r), (−r,−r), (−r,r)."""
        r = self.arm_length * math.sqrt(2.0) / 2.0
        return np.array([[r, r, 0.0], [r, -r, 0.0], [-r, -r, 0.0], [-r, r, 0.0]])

    @property
    def spin_directions(self) -> np.ndarray:
        """Rotor spin directions s_i, shape (4,)."""
        return np.array([1.0, -1.0, 1.0, -1.0])

    def mixer(self) -> np.ndarray:
        """Allocation matrix A (4×4): rotor forces → [T, Mx, My, Mz].

        Row 0 is all ones, rows 1–2 are the x and y components of r_i × ẑ = (y_i, −x_i, 0), row 3 is k·s_i
        with k = k_m / k_eta.
        """
        pos = self.rotor_positions
        k = self.k_m / self.k_eta
        return np.stack([np.ones(4), pos[:, 1], -pos[:, 0], k * self.spin_directions])

    def max_total_thrust(self) -> float:
        """Thrust when all four motors run at their speed limit [N] (0.575 N nominal, ≈2.08× weight)."""
        return 4.0 * self.k_eta * self.motor_speed_max**2

    def hover_action(self) -> float:
        """Collective action a₀ whose commanded thrust equals the weight: 2/T_W − 1."""
        return 2.0 / self.thrust_to_weight - 1.0


@dataclass
class EnvParams:
    """Per-environment dynamics parameters, on the simulator's device.

    Attributes:
        thrust_to_weight: Collective-thrust scale. Shape: (num_envs,).
        inv_mass: 1/m of the rigid body [1/kg], m = the nominal mass × a payload factor. Only the
            translational dynamics see it: the collective command stays (a₀ + 1)/2 · m_nominal·g·T/W
            and the motors, rotor constants and inertia stay the nominal vehicle's, so a heavier drone
            has the same thrust limit and a smaller thrust-to-weight. Stored inverted so that the nominal
            value is the same float32 number the kernel multiplies by. Shape: (num_envs,).
        drag_coef: Body-frame drag K. Shape: (num_envs, 3).
        kp: Rate PID proportional gains (roll, pitch, yaw). Shape: (num_envs, 3).
        ki: Rate PID integral gains. Shape: (num_envs, 3).
        kd: Rate PID derivative gains. Shape: (num_envs, 3).
    """

    thrust_to_weight: torch.Tensor
    inv_mass: torch.Tensor
    drag_coef: torch.Tensor
    kp: torch.Tensor
    ki: torch.Tensor
    kd: torch.Tensor

    @classmethod
    def nominal(cls, vehicle: VehicleParams, num_envs: int, device: str | torch.device) -> EnvParams:
        """Every environment carries the nominal values of `vehicle`."""

        def rows(values: tuple[float, ...] | float) -> torch.Tensor:
            t = torch.tensor(values, dtype=torch.float32, device=device)
            return t.expand(num_envs, *t.shape).contiguous()

        return cls(
            thrust_to_weight=rows(vehicle.thrust_to_weight),
            inv_mass=rows(1.0 / vehicle.mass),
            drag_coef=rows(vehicle.drag_coef),
            kp=rows(vehicle.kp),
            ki=rows(vehicle.ki),
            kd=rows(vehicle.kd),
        )

    @property
    def mass(self) -> torch.Tensor:
        """Total mass per environment [kg]. Shape: (num_envs,)."""
        return 1.0 / self.inv_mass

    def fields(self) -> dict[str, torch.Tensor]:
        """The tensors by name."""
        return {
            "thrust_to_weight": self.thrust_to_weight,
            "inv_mass": self.inv_mass,
            "drag_coef": self.drag_coef,
            "kp": self.kp,
            "ki": self.ki,
            "kd": self.kd,
        }
