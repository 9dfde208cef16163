"""The same policy step as the Warp kernel, written as plain eager torch over the batch.

Two uses: the baseline of `platform bench sim` (what a straightforward PyTorch simulator costs on the same
device), and a second implementation the tests compare the kernel against. It follows the model and the
choices listed in `quadsim.py` operation for operation, but vectorises collisions over every bar of every
frame instead of the kernel's per-environment broad phase.
"""

from __future__ import annotations

import math

import torch

from racelab.sim.params import EnvParams, VehicleParams
from racelab.sim.quadsim import _FRICTION, frame_bars
from racelab.sim.rotations import quat_to_matrix
from racelab.sim.track import Track


def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product of (w, x, y, z) quaternions."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        dim=-1,
    )


def _resolve(normal: torch.Tensor, v: torch.Tensor, friction: float) -> torch.Tensor:
    """Inelastic contact with Coulomb friction; rows where v·n ≥ 0 are unchanged."""
    vn = (v * normal).sum(-1, keepdim=True)
    v_t = v - vn * normal
    speed_t = v_t.norm(dim=-1, keepdim=True)
    scale = torch.where(speed_t > 1e-9, (speed_t + friction * vn).clamp(min=0.0) / speed_t.clamp(min=1e-9), 1.0)
    return torch.where(vn < 0, v_t * scale, v)


class TorchQuadSim:
    """Eager-torch twin of `QuadSim` with the same state tensors (pos, quat, lin_vel, ang_vel,
    motor_speeds, contact, contact_count) and `step(actions)`.
    """

    def __init__(
        self,
        *,
        num_envs: int,
        device: str | torch.device,
        track: Track,
        params: VehicleParams | None = None,
        env_params: EnvParams | None = None,
    ) -> None:
        self.num_envs = num_envs
        self.device = torch.device(device)
        self.vehicle = v = params or VehicleParams()
        self.params = env_params or EnvParams.nominal(v, num_envs, self.device)
        f32 = {"dtype": torch.float32, "device": self.device}
        self.pos = torch.zeros(num_envs, 3, **f32)
        self.quat = torch.zeros(num_envs, 4, **f32)
        self.quat[:, 0] = 1.0
        self.lin_vel = torch.zeros(num_envs, 3, **f32)
        self.ang_vel = torch.zeros(num_envs, 3, **f32)
        self.motor_speeds = torch.zeros(num_envs, 4, **f32)
        self.contact = torch.zeros(num_envs, dtype=torch.int32, device=self.device)
        self.contact_count = torch.zeros(num_envs, dtype=torch.int32, device=self.device)
        self.rate_integral = torch.zeros(num_envs, 3, **f32)
        self.prev_rate = torch.zeros(num_envs, 3, **f32)

        a = v.mixer()
        self._mixer_inv = torch.linalg.inv(torch.tensor(a, dtype=torch.float64)).to(**f32)
        self._torque_rows = torch.tensor(a[1:], **f32)  # (3, 4)
        self._inertia = torch.tensor(v.inertia, **f32)
        self._half = torch.tensor(v.body_size, **f32) / 2
        self._max_rate = torch.tensor([math.radians(r) for r in v.max_rate], **f32)
        self._int_lim = torch.tensor(v.integral_limit, **f32)
        self._gravity = torch.tensor([0.0, 0.0, -v.gravity], **f32)
        ids = track.frame_ids
        centers, halves = frame_bars(track)
        # Every bar of every frame as one flat list (frame-major, as the kernel visits them).
        self._bar_pos = torch.tensor(track.positions[ids], **f32).repeat_interleave(4, 0)  # (B, 3)
        self._bar_rot = torch.tensor(track.rotations[ids], **f32).repeat_interleave(4, 0)  # (B, 3, 3)
        self._bar_center = torch.tensor(centers, **f32).repeat(len(ids), 1)
        self._bar_half = torch.tensor(halves, **f32).repeat(len(ids), 1)

    def set_state(self, **state: torch.Tensor) -> None:
        """Set every environment's state (keys as `QuadSim.set_state`) and reset the controller."""
        for name, value in state.items():
            getattr(self, name)[:] = torch.as_tensor(value, dtype=torch.float32, device=self.device)
        self.quat /= self.quat.norm(dim=-1, keepdim=True)
        self.rate_integral.zero_()
        self.prev_rate.copy_(self.ang_vel)
        self.contact.zero_()
        self.contact_count.zero_()

    def step(self, actions: torch.Tensor) -> None:
        """One policy step, `decimation` substeps, as in the kernel."""
        v = self.vehicle
        dt = v.sim_dt
        a = actions.clamp(-1.0, 1.0)
        rate_des = a[:, 1:] * self._max_rate
        thrust_cmd = (a[:, 0] + 1) * 0.5 * v.mass * v.gravity * self.params.thrust_to_weight
        p, q, lv, w = self.pos, self.quat, self.lin_vel, self.ang_vel
        rotor, integ, w_prev = self.motor_speeds, self.rate_integral, self.prev_rate
        touched = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
        for _ in range(v.decimation):
            err = rate_des - w
            integ = torch.maximum(torch.minimum(integ + err * dt, self._int_lim), -self._int_lim)
            d_rate = (w - w_prev) / dt
            w_prev = w
            alpha = self.params.kp * err + self.params.ki * integ - self.params.kd * d_rate
            moment = self._inertia * alpha
            wrench = torch.cat([thrust_cmd[:, None], moment], dim=1)
            f_des = wrench @ self._mixer_inv.T
            w_cmd = (torch.sign(f_des) * torch.sqrt(f_des.abs() / v.k_eta)).clamp(0.0, v.motor_speed_max)
            rotor = rotor + (w_cmd - rotor) * (dt / v.motor_tau)
            f_rot = v.k_eta * rotor * rotor
            thrust = f_rot.sum(-1)
            torque = f_rot @ self._torque_rows.T
            rot = quat_to_matrix(q)
            v_body = torch.einsum("nij,ni->nj", rot, lv)
            f_body = -rotor.sum(-1, keepdim=True) * self.params.drag_coef * v_body
            f_body[:, 2] += thrust
            acc = torch.einsum("nij,nj->ni", rot, f_body) * self.params.inv_mass[:, None] + self._gravity
            w_dot = (torque - torch.cross(w, self._inertia * w, dim=-1)) / self._inertia
            p_start = p
            lv = lv + acc * dt
            p = p + lv * dt
            w = w + w_dot * dt
            omega = torch.cat([torch.zeros_like(w[:, :1]), w], dim=-1)
            q = q + (0.5 * dt) * quat_mul(q, omega)
            q = q / q.norm(dim=-1, keepdim=True)
            p, lv, hit = self._collide_frames(p, p_start, lv, quat_to_matrix(q))
            p, lv, hit_ground = self._collide_ground(p, lv, quat_to_matrix(q))
            touched |= hit | hit_ground
        self.pos, self.quat, self.lin_vel, self.ang_vel = p, q, lv, w
        self.motor_speeds, self.rate_integral, self.prev_rate = rotor, integ, w_prev
        self.contact = touched.int()
        self.contact_count = self.contact_count + self.contact

    def _collide_frames(self, p, p_start, lv, rot):
        """First overlapping bar per environment, pushed out along its least-penetration axis."""
        rg_t = self._bar_rot.transpose(1, 2)  # (B, 3, 3)
        p_loc = torch.einsum("bij,nbj->nbi", rg_t, p[:, None, :] - self._bar_pos)  # (N, B, 3)
        p_old = torch.einsum("bij,nbj->nbi", rg_t, p_start[:, None, :] - self._bar_pos)
        m = torch.einsum("bij,njk->nbik", rg_t, rot)  # body → gate rotation
        ext = (m.abs() * self._half).sum(-1)  # (N, B, 3)
        hb = self._bar_half + ext
        d = p_loc - self._bar_center
        o = hb - d.abs()
        inside = (o > 0).all(-1)  # (N, B)
        hit = inside.any(-1)
        first = inside.int().argmax(-1)  # first overlapping bar
        n_idx = torch.arange(self.num_envs, device=self.device)
        o1, d1, c1 = o[n_idx, first], d[n_idx, first], self._bar_center[first]
        old1, hb1, ploc1 = p_old[n_idx, first], hb[n_idx, first], p_loc[n_idx, first]
        # Least penetration axis, ties to the lower axis (as the kernel's strict comparisons).
        axis = torch.zeros(self.num_envs, dtype=torch.long, device=self.device)
        axis = torch.where(o1[:, 1] < o1[n_idx, axis], 1, axis)
        axis = torch.where(o1[:, 2] < o1[n_idx, axis], 2, axis)
        old_rel = old1[n_idx, axis] - c1[n_idx, axis]
        side = torch.where(old_rel == 0, torch.sign(d1[n_idx, axis]), torch.sign(old_rel))
        normal = torch.nn.functional.one_hot(axis, 3).float() * side[:, None]
        new_loc = ploc1.clone()
        new_loc[n_idx, axis] = c1[n_idx, axis] + side * hb1[n_idx, axis]
        rg = self._bar_rot[first]
        p_hit = self._bar_pos[first] + torch.einsum("nij,nj->ni", rg, new_loc)
        v_loc = torch.einsum("nji,nj->ni", rg, lv)
        v_hit = torch.einsum("nij,nj->ni", rg, _resolve(normal, v_loc, _FRICTION))
        return torch.where(hit[:, None], p_hit, p), torch.where(hit[:, None], v_hit, lv), hit

    def _collide_ground(self, p, lv, rot):
        ext_z = (rot[:, 2, :].abs() * self._half).sum(-1)
        hit = p[:, 2] < ext_z
        p_hit = torch.cat([p[:, :2], ext_z[:, None]], dim=-1)
        up = torch.tensor([0.0, 0.0, 1.0], device=self.device).expand_as(lv)
        v_hit = _resolve(up, lv, _FRICTION)
        return torch.where(hit[:, None], p_hit, p), torch.where(hit[:, None], v_hit, lv), hit
