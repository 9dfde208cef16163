"""`QuadSim`: N Crazyflie quadrotors on one device, stepped by one fused Warp kernel per policy step.

On CUDA the kernel runs one environment per thread (replayed as a captured CUDA graph); on the CPU an
8-lane variant runs eight environments per thread so that the compiler can use SIMD. Both run the same
physics functions (`kernels.py`), so on the CPU their results are bit-equal.

Model (REFERENCE §1–2), per physics substep (dt = 0.002 s, 10 per policy step):

1. rate PID on the body rates: e = ω_des − ω; ∫e += e·dt (clamped); α = Kp·e + Ki·∫e − Kd·dω/dt, where
   dω/dt is the finite difference of the *measured* rate over one substep; M = J·α;
2. mixer: [T, M] → A⁻¹ → rotor forces → ω_des = sign(f)·√(|f|/k_eta), clamped to [0, 2500] rad/s;
3. motor lag: ω_i += (ω_des − ω_i)/τ_m · dt;
4. forces from the lagged rotors: thrust Σ k_eta·ω_i² along body z, torques through the rows of A,
   body-frame drag −(Σω_i)·K⊙v_body, gravity;
5. rigid body with the gyroscopic term, J·ω̇ = τ − ω × Jω;
6. collisions of the 0.13 × 0.13 × 0.03 m body box with the ground plane and the gate frames.

Choices the reference leaves open (an independent implementation needs these to match):

- Integrator: semi-implicit (symplectic) Euler, as PhysX: v and ω are updated from the forces at the
  start of the substep, then p ← p + v_new·dt and q ← normalise(q + dt/2 · q ⊗ (0, ω_new)) (first-order
  quaternion update with renormalisation; it differs from the exact exponential map by O((|ω|dt)³)).
- The forces of a substep use the rotor speeds *after* that substep's motor-lag update.
- The PID derivative uses the previous substep's measured rate; after `set_state` the previous rate is
  the new rate (zero derivative kick) and the integral is zero.
- The mixer uses the nominal A for every environment; the per-environment thrust-to-weight scales the
  collective command only (domain randomisation of T/W, REFERENCE §7).
- A per-environment mass (`EnvParams.inv_mass`, a payload) enters the translational dynamics only,
  a = R·F/m + g: the collective command keeps the nominal m·g scale and the motors, the rotor constants
  and the inertia stay the nominal vehicle's, so a heavier drone has the same thrust limit and a lower
  thrust-to-weight.
- Collisions are a response, not a rigid-body contact solver: the body box (oriented) is tested
  against each bar box and the ground along their axes (separating-axis test on the three axes of the
  static box). The first overlapping bar is pushed out along its axis of least penetration, toward the
  side the body was on at the start of the substep (so a fast body cannot tunnel through a 4 cm bar);
  the inward normal velocity is removed (restitution 0) and the tangential velocity loses μ·|Δv_n|
  (Coulomb, μ = 0.5). Contacts do not change the attitude or angular velocity. `contact` says whether a
  substep of the last policy step touched anything; `contact_count` counts such policy steps since the
  environment's last `set_state`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
import warp as wp

wp.config.log_level = wp.LOG_WARNING  # no banner or per-module build messages on stdout

from racelab.sim import kernels  # noqa: E402
from racelab.sim.params import EnvParams, VehicleParams  # noqa: E402
from racelab.sim.track import Track, load_track  # noqa: E402

_FRICTION = 0.5


_WARP_READY = False
_NO_DRIVER = "Could not find or load the NVIDIA CUDA driver"


def _init_warp(device: str | torch.device = "cpu") -> None:
    """Initialise Warp once. For a CPU run, Warp's native library would print "Could not find or load the
    NVIDIA CUDA driver" on a machine without one (straight to file descriptor 2, so warnings filters do not
    reach it): that line is held back; anything else it writes there is passed on.
    """
    global _WARP_READY
    if _WARP_READY:
        return
    _WARP_READY = True
    if torch.device(device).type != "cpu":
        wp.init()
        return
    import os
    import sys
    import tempfile

    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as captured:
        os.dup2(captured.fileno(), 2)
        try:
            wp.init()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            captured.seek(0)
            text = captured.read().decode(errors="replace")
    kept = [line for line in text.splitlines(keepends=True) if _NO_DRIVER not in line]
    if kept:
        sys.stderr.write("".join(kept))
        sys.stderr.flush()


def _warp_device(device: torch.device) -> str:
    if device.type == "cuda":
        return f"cuda:{device.index if device.index is not None else torch.cuda.current_device()}"
    return "cpu"


def vehicle_struct(vehicle: VehicleParams) -> kernels.Vehicle:
    """Pack the shared vehicle constants for the kernel."""
    a = vehicle.mixer()
    s = kernels.Vehicle()
    s.mass = vehicle.mass
    s.gravity = vehicle.gravity
    s.inertia = wp.vec3(*vehicle.inertia)
    s.inv_inertia = wp.vec3(*(1.0 / j for j in vehicle.inertia))
    s.half_extents = wp.vec3(*(0.5 * e for e in vehicle.body_size))
    s.k_eta = vehicle.k_eta
    s.motor_max = vehicle.motor_speed_max
    s.dt_over_tau = vehicle.sim_dt / vehicle.motor_tau
    s.speed_sq_mixer = wp.mat44(*(np.linalg.inv(a) / vehicle.k_eta).astype(np.float32).flatten())
    s.torque_x = wp.vec4(*a[1])
    s.torque_y = wp.vec4(*a[2])
    s.torque_z = wp.vec4(*a[3])
    s.max_rate = wp.vec3(*(math.radians(r) for r in vehicle.max_rate))
    s.integral_limit = wp.vec3(*vehicle.integral_limit)
    s.sim_dt = vehicle.sim_dt
    s.decimation = vehicle.decimation
    s.friction = _FRICTION
    return s


def frame_bars(track: Track) -> tuple[np.ndarray, np.ndarray]:
    """Centres and half extents (gate frame) of the four solid bars of a gate frame, shape (4, 3) each.

    Top and bottom bars span the full outer width; the side bars span the opening's height.
    """
    g = track.geometry
    h, w, d = g.opening / 2.0, g.frame_width, g.depth
    centers = np.array([[0, 0, h + w / 2], [0, 0, -(h + w / 2)], [0, h + w / 2, 0], [0, -(h + w / 2), 0]])
    halves = np.array([[d / 2, h + w, w / 2], [d / 2, h + w, w / 2], [d / 2, w / 2, h], [d / 2, w / 2, h]])
    return centers, halves


class QuadSim:
    """Batched Crazyflie simulator.

    State tensors are torch views of the Warp arrays (no copies); reading them after `step` sees the new
    state, and writing them (or calling `set_state`) changes what the next `step` starts from.

    Attributes:
        pos: World position [m]. Shape: (num_envs, 3).
        quat: Attitude, body → world, (w, x, y, z). Shape: (num_envs, 4).
        lin_vel: World-frame linear velocity [m/s]. Shape: (num_envs, 3).
        ang_vel: Body-frame angular velocity [rad/s]. Shape: (num_envs, 3).
        motor_speeds: Rotor speeds [rad/s], in the rotor order of REFERENCE §1. Shape: (num_envs, 4).
        contact: 1 where the body touched the ground or a gate frame in the last policy step.
            Shape: (num_envs,), int32.
        contact_count: Policy steps with contact since the environment's last `set_state`.
            Shape: (num_envs,), int32.
        params: Per-environment dynamics parameters (`EnvParams`), writable in place.
    """

    def __init__(
        self,
        *,
        num_envs: int,
        device: str | torch.device = "cpu",
        track: str | Track = "powerloop",
        params: VehicleParams | None = None,
        env_params: EnvParams | None = None,
        use_cuda_graph: bool = True,
        cpu_lanes: bool = True,
    ) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be at least 1 (got {num_envs})")
        _init_warp(device)
        self.num_envs = num_envs
        self.device = torch.device(device)
        if self.device.type == "cuda":
            if not torch.cuda.is_available():
                raise RuntimeError("device 'cuda' was requested but torch sees no CUDA device")
            if self.device.index is None:  # tensors report cuda:N; compare like with like
                self.device = torch.device("cuda", torch.cuda.current_device())
        self.wp_device = _warp_device(self.device)
        self.vehicle = params or VehicleParams()
        self.track = track if isinstance(track, Track) else load_track(track)
        self.params = env_params or EnvParams.nominal(self.vehicle, num_envs, self.device)
        for name, t in self.params.fields().items():
            if t.shape[0] != num_envs or t.device != self.device or t.dtype != torch.float32:
                raise ValueError(f"env_params.{name} must be float32 on {self.device} with {num_envs} rows")
            if not t.is_contiguous():
                raise ValueError(f"env_params.{name} must be contiguous")

        def zeros(*shape: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
            return torch.zeros(num_envs, *shape, dtype=dtype, device=self.device)

        self.pos = zeros(3)
        self.quat = zeros(4)
        self.quat[:, 0] = 1.0
        self.lin_vel = zeros(3)
        self.ang_vel = zeros(3)
        self.motor_speeds = zeros(4)
        self.contact = zeros(dtype=torch.int32)
        self.contact_count = zeros(dtype=torch.int32)
        # Controller state: the rate-error integral and the previous measured rate.
        self._rate_integral = zeros(3)
        self._prev_rate = zeros(3)
        self._actions = zeros(4)

        self._vehicle = vehicle_struct(self.vehicle)
        self._frames = self._frames_struct()
        # Gate geometry in flight order, for the task layer (gate-frame coordinates, observations).
        self.gate_pos = torch.as_tensor(self.track.positions, dtype=torch.float32, device=self.device)
        self.gate_rot = torch.as_tensor(self.track.rotations, dtype=torch.float32, device=self.device)
        self.gate_corners = torch.as_tensor(self.track.corners, dtype=torch.float32, device=self.device)
        self._env_inputs, self._env_state = self._bind_step()
        self._use_graph = use_cuda_graph and self.device.type == "cuda"
        # On the CPU the 8-lane kernel is the fast one; the one-environment-per-thread kernel (the CUDA
        # kernel) stays available on the CPU for tests that compare the two.
        self._lanes = cpu_lanes and self.device.type == "cpu"
        self._graph = None

    # ------------------------------------------------------------------ construction helpers
    def _frames_struct(self) -> kernels.Frames:
        ids = self.track.frame_ids
        centers, halves = frame_bars(self.track)
        g = self.track.geometry
        outer = g.opening / 2.0 + g.frame_width
        s = kernels.Frames()
        s.pos = wp.array(self.track.positions[ids].astype(np.float32), dtype=wp.vec3, device=self.wp_device)
        s.rot = wp.array(self.track.rotations[ids].astype(np.float32), dtype=wp.mat33, device=self.wp_device)
        s.bar_center = wp.array(centers.astype(np.float32), dtype=wp.vec3, device=self.wp_device)
        s.bar_half = wp.array(halves.astype(np.float32), dtype=wp.vec3, device=self.wp_device)
        s.half_depth = g.depth / 2.0
        s.inner = g.opening / 2.0
        s.outer = outer
        s.count = len(ids)
        if s.count > 31:
            raise ValueError(f"track {self.track.name!r} has {s.count} distinct frames; at most 31 are supported")
        return s

    def _bind_step(self) -> tuple[kernels.EnvInputs, kernels.EnvState]:
        """The step kernels' `EnvInputs` and `EnvState`: Warp views (no copies) of the tensors."""

        def view(t: torch.Tensor, dtype=None):
            return wp.from_torch(t, dtype=dtype) if dtype is not None else wp.from_torch(t)

        p = self.params
        # Named views of what the task layer may write (see `warp_state`), named as the fields of EnvState.
        self._state_views = {
            "pos": view(self.pos, wp.vec3),
            "quat": view(self.quat),
            "lin_vel": view(self.lin_vel, wp.vec3),
            "ang_vel": view(self.ang_vel, wp.vec3),
            "motor_speeds": view(self.motor_speeds, wp.vec4),
            "rate_integral": view(self._rate_integral, wp.vec3),
            "prev_rate": view(self._prev_rate, wp.vec3),
            "contact": view(self.contact),
            "contact_count": view(self.contact_count),
        }
        self._actions_view = view(self._actions, wp.vec4)
        inputs = kernels.EnvInputs()
        inputs.actions = self._actions_view
        inputs.thrust_to_weight = view(p.thrust_to_weight)
        inputs.inv_mass = view(p.inv_mass)
        inputs.drag_coef = view(p.drag_coef, wp.vec3)
        inputs.kp = view(p.kp, wp.vec3)
        inputs.ki = view(p.ki, wp.vec3)
        inputs.kd = view(p.kd, wp.vec3)
        state = kernels.EnvState()
        for name, array in self._state_views.items():
            setattr(state, name, array)
        return inputs, state

    # ------------------------------------------------------------------ public API
    @property
    def policy_dt(self) -> float:
        """Duration of one policy step [s]."""
        return self.vehicle.policy_dt

    def hover_motor_speed(self) -> float:
        """Rotor speed at which the nominal vehicle's four rotors carry its weight [rad/s]."""
        v = self.vehicle
        return math.sqrt(v.mass * v.gravity / (4.0 * v.k_eta))

    def set_state(
        self,
        env_ids: torch.Tensor | Sequence[int] | None = None,
        *,
        pos: torch.Tensor | None = None,
        quat: torch.Tensor | None = None,
        lin_vel: torch.Tensor | None = None,
        ang_vel: torch.Tensor | None = None,
        motor_speeds: torch.Tensor | None = None,
    ) -> None:
        """Overwrite the state of `env_ids` (all environments if None) and reset their controllers.

        Each given tensor has shape (len(env_ids), k) or (k,) (broadcast); fields not given keep their
        values. The rate-error integral is zeroed, the previous rate becomes the new angular velocity, and
        the contact flag and count are cleared. Quaternions are normalised.
        """
        ids = self._env_ids(env_ids)
        for name, value, target in (
            ("pos", pos, self.pos),
            ("quat", quat, self.quat),
            ("lin_vel", lin_vel, self.lin_vel),
            ("ang_vel", ang_vel, self.ang_vel),
            ("motor_speeds", motor_speeds, self.motor_speeds),
        ):
            if value is None:
                continue
            value = torch.as_tensor(value, dtype=torch.float32, device=self.device)
            if value.shape[-1] != target.shape[1]:
                raise ValueError(f"set_state: {name} must have {target.shape[1]} columns (got {tuple(value.shape)})")
            if name == "quat":
                value = value / value.norm(dim=-1, keepdim=True)
            target[ids] = value.expand(len(ids), target.shape[1])
        self._rate_integral[ids] = 0.0
        self._prev_rate[ids] = self.ang_vel[ids]
        self.contact[ids] = 0
        self.contact_count[ids] = 0

    def step(self, actions: torch.Tensor) -> None:
        """Advance every environment by one policy step (10 physics substeps) under `actions`.

        Args:
            actions: Normalised commands in [−1, 1] (clamped): collective thrust and roll, pitch, yaw
                rate. Shape: (num_envs, 4).
        """
        if actions.shape != (self.num_envs, 4):
            raise ValueError(f"actions must have shape ({self.num_envs}, 4), got {tuple(actions.shape)}")
        self._actions.copy_(actions)
        if not self._use_graph:
            self._launch()
            return
        # Warp works on its own stream; order it after torch's pending work (the action copy) and make
        # torch wait for the step before it reads the state.
        torch_stream = wp.stream_from_torch(torch.cuda.current_stream(self.device))
        warp_stream = wp.get_stream(self.wp_device)
        warp_stream.wait_stream(torch_stream)
        if self._graph is None:
            with wp.ScopedCapture(device=self.wp_device, stream=warp_stream) as capture:
                self._launch()
            self._graph = capture.graph
        wp.capture_launch(self._graph, stream=warp_stream)
        torch_stream.wait_stream(warp_stream)

    def _launch(self) -> None:
        args = [self._vehicle, self._frames, self._env_inputs, self._env_state]
        if self._lanes:
            # CPU: eight environments per thread in SIMD lanes (see kernels.step_policy_lanes).
            dim = (self.num_envs + kernels.CPU_LANES - 1) // kernels.CPU_LANES
            wp.launch(kernels.step_policy_lanes, dim=dim, inputs=args, device=self.wp_device)
        else:
            wp.launch(kernels.step_policy, dim=self.num_envs, inputs=args, device=self.wp_device)

    def warp_state(self) -> dict[str, wp.array]:
        """Warp views (no copies) of the state, the controller memory and the applied actions, for task
        kernels that reset environments in place. Writing them is what `set_state` does: a reset must
        also zero `rate_integral`, set `prev_rate` to the new body rate and clear both contact fields.
        """
        views = {"actions": self._actions_view, **self._state_views}
        views["quat"] = wp.from_torch(self.quat, dtype=wp.vec4)  # the task kernels read it as a vector
        return views

    def gate_frame_positions(self, gate_ids: torch.Tensor | int) -> torch.Tensor:
        """Each drone's position in the frame of gate `gate_ids[i]`: R_gᵀ (p − p_g).

        Args:
            gate_ids: Gate index per environment (Shape: (num_envs,)) or one index for all.

        Returns:
            Gate-frame coordinates (x along the gate normal). Shape: (num_envs, 3).
        """
        if isinstance(gate_ids, int):
            gate_ids = torch.full((self.num_envs,), gate_ids, dtype=torch.long, device=self.device)
        rel = self.pos - self.gate_pos[gate_ids]
        # (R_gᵀ·rel)_j = Σ_i R_g[i, j]·rel_i
        return torch.einsum("nij,ni->nj", self.gate_rot[gate_ids], rel)

    def _env_ids(self, env_ids: torch.Tensor | Sequence[int] | None) -> torch.Tensor:
        if env_ids is None:
            return torch.arange(self.num_envs, device=self.device)
        ids = torch.as_tensor(env_ids, dtype=torch.long, device=self.device).reshape(-1)
        if ids.numel() and (int(ids.min()) < 0 or int(ids.max()) >= self.num_envs):
            raise ValueError(f"env_ids must lie in [0, {self.num_envs - 1}]")
        return ids
