"""Benchmark baseline: the torch task layer of commit b4040c5 (~560 small ops and host syncs per step),
kept only so that benchmarks/train_throughput.py can time it against the Warp task kernels in one run.
Not used by the platform.
"""  # noqa: D400

from __future__ import annotations

import math

import torch
from tensordict import TensorDict

from racelab.config import EnvConfig
from racelab.sim.rotations import quat_from_euler_zyx, quat_from_matrix, quat_to_matrix

# The reward terms, StepTransition, the set-up, the curriculum schedule and the gate geometry are shared
# with the current task (unchanged since b4040c5).
from racelab.tasks.racing_env import (
    GATE_X,
    RacingTaskBase,
    StepTransition,
    VecEnv,
    weighted_terms,
)
from racelab.tasks.reward_program import check_finite, evaluate_program, load_reward_program


class RacingEnv(RacingTaskBase, VecEnv):
    """Drone racing through the gates of a track, N environments at once.

    Attributes:
        num_envs: Number of environments.
        num_actions: 4 (collective thrust, roll, pitch, yaw rate), each in [−1, 1].
        max_episode_length: Policy steps per episode (1500 = 30 s).
        episode_length_buf: Policy steps since each environment's reset. Shape: (num_envs,), long.
        target: Index of each environment's target gate. Shape: (num_envs,), long.
        gates_passed: Gates passed in the current episode. Shape: (num_envs,), long.
        sim: The simulator.
    """

    num_actions = 4

    def __init__(
        self,
        cfg: EnvConfig,
        *,
        device: str = "cpu",
        seed: int = 0,
        total_iterations: int = 1500,
        num_steps_per_env: int = 24,
        start_iteration: int = 0,
        race_starts_only: bool = False,
    ) -> None:
        super().__init__(cfg, device=device, seed=seed, total_iterations=total_iterations,
                         num_steps_per_env=num_steps_per_env, start_iteration=start_iteration,
                         race_starts_only=race_starts_only)

        n, dev = self.num_envs, self.device
        self.episode_length_buf = torch.zeros(n, dtype=torch.long, device=dev)
        self.target = torch.zeros(n, dtype=torch.long, device=dev)
        self.gates_passed = torch.zeros(n, dtype=torch.long, device=dev)
        self.crash_count = torch.zeros(n, dtype=torch.long, device=dev)
        self.prev_gate_x = torch.zeros(n, device=dev)
        self.prev_progress = torch.zeros(n, device=dev)
        self.prev_actions = torch.zeros(n, 4, device=dev)
        self.entry_given = torch.zeros(n, dtype=torch.bool, device=dev)
        self.reset_kind = torch.zeros(n, dtype=torch.long, device=dev)  # 0 take-off, 1 gate, 2 mid-loop
        r = cfg.reward
        self.terms = weighted_terms(r)
        self.reward_program = load_reward_program(r.code) if r.code else None
        self.episode_sums = {k: torch.zeros(n, device=dev) for k in self.terms}
        self.reset_idx(torch.arange(n, device=dev))
        if self.reward_program is not None:  # numeric check on the start states; it also names the terms
            probe = self._transition(torch.zeros(n, dtype=torch.bool, device=dev), torch.zeros(n, device=dev),
                                     torch.zeros(n, dtype=torch.bool, device=dev),
                                     torch.zeros(n, 4, device=dev), torch.zeros(n, dtype=torch.bool, device=dev),
                                     torch.zeros(n, dtype=torch.bool, device=dev),
                                     self._gate_frame(self.sim.pos, self.target))
            self.episode_sums = {k: torch.zeros(n, device=dev) for k in check_finite(self.reward_program, probe)}
        self.episode_sums["death"] = torch.zeros(n, device=dev)
        self._obs = self._compute_observations()

    # ------------------------------------------------------------------ resets
    def _uniform(self, n: int, low: float, high: float) -> torch.Tensor:
        return low + (high - low) * torch.rand(n, generator=self.generator, device=self.device)

    def reset_idx(self, env_ids: torch.Tensor) -> None:
        """Reset `env_ids`: pick take-off, gate or mid-loop starts by the curriculum and place the drones."""
        n = len(env_ids)
        if n == 0:
            return
        if self.race_starts_only or not self.cfg.curriculum.enabled:
            gates = torch.zeros(n, dtype=torch.long, device=self.device)
            loop = torch.zeros(n, dtype=torch.bool, device=self.device)
        else:
            _, unlocked, p0 = self.curriculum_stage()
            other = torch.randint(1, max(2, unlocked), (n,), generator=self.generator, device=self.device)
            take_off = (torch.rand(n, generator=self.generator, device=self.device) < p0) | (unlocked <= 1)
            gates = torch.where(take_off, 0, other)
            loop = torch.rand(n, generator=self.generator, device=self.device) < self.midloop_share()
        pos, quat, vel, motors = self._gate_starts(gates)
        if loop.any():
            lp, lq, lv, lm = self._midloop_starts(int(loop.sum()))
            pos[loop], quat[loop], vel[loop], motors[loop] = lp, lq, lv, lm
            gates = torch.where(loop, self.loop_pair, gates)
        self.sim.set_state(env_ids, pos=pos, quat=quat, lin_vel=vel, ang_vel=torch.zeros_like(vel), motor_speeds=motors)
        self.reset_kind[env_ids] = torch.where(loop, 2, torch.where(gates == 0, 0, 1))
        self.target[env_ids] = gates
        self.gates_passed[env_ids] = 0
        self.crash_count[env_ids] = 0
        self.episode_length_buf[env_ids] = 0
        self.prev_actions[env_ids] = 0.0
        self.entry_given[env_ids] = False
        for v in self.episode_sums.values():
            v[env_ids] = 0.0
        local = self._gate_frame(self.sim.pos[env_ids], gates)
        self.prev_gate_x[env_ids] = local[:, 0]
        self.prev_progress[env_ids] = self._progress_measure(env_ids, gates, torch.zeros_like(gates))

    def _gate_starts(self, gates: torch.Tensor):
        """Seed section IV: 0.5–3.0 m behind gate g along its normal, lateral ±1 m, facing the gate with
        attitude noise. Gate 0 starts are race starts (on the ground, REFERENCE §5); later gates start in
        the air at the gate's height ± 0.3 m with v0 ~ U(1.5, 4) m/s along −n and motors at hover.
        """
        rc = self.cfg.resets
        n = len(gates)
        normal = self.gate_normals[gates]
        lateral_axis = self.gate_rot[gates][:, :, 1]
        dist = self._uniform(n, *rc.distance)
        lat = self._uniform(n, -rc.lateral, rc.lateral)
        pos = self.gate_pos[gates] + dist[:, None] * normal + lat[:, None] * lateral_axis
        airborne = gates > 0
        height = self.gate_pos[gates][:, 2] + self._uniform(n, -rc.height_noise, rc.height_noise)
        pos[:, 2] = torch.where(airborne, height, torch.full_like(height, rc.start_height))
        yaw_face = torch.atan2(-normal[:, 1], -normal[:, 0])
        noise = [self._uniform(n, -a, a) for a in rc.attitude_noise]
        roll = torch.where(airborne, noise[0], 0.0)
        pitch = torch.where(airborne, noise[1], 0.0)
        quat = quat_from_euler_zyx(roll, pitch, yaw_face + noise[2])
        speed = torch.where(airborne, self._uniform(n, *rc.speed), 0.0)
        vel = -speed[:, None] * normal
        motors = torch.where(airborne, self.sim.hover_motor_speed(), 0.0)[:, None].expand(n, 4).contiguous()
        return pos, quat, vel, motors

    def _midloop_starts(self, n: int):
        """Seed section IV, powerloop branch: phase α ~ U(0, 1) from just after the first gate of the pair
        (α = 0) to the apex (α = 1); z = 0.8 + 1.5α ± 0.15 m, loop pitch ϑ = α·ϑ_max, speed
        v = 2(1 − 0.7α) ± 0.3 m/s along the loop. The loop lies in the plane of the pair's normal n and
        the vertical: leaving the first gate along −n, climbing, over the top along +n (upside down), down
        on the approach side of the second gate. Laterally it drifts from the first gate to the second.
        """
        m = self.cfg.curriculum.midloop
        j = self.loop_pair
        i = (j - 1) % self.num_gates
        alpha = self._uniform(n, 0.0, 1.0)
        theta_max = m.theta_max_early if self.progress_ratio < m.theta_switch else m.theta_max
        theta = alpha * theta_max
        n_axis = self.gate_normals[j].expand(n, 3)
        up = torch.tensor([0.0, 0.0, 1.0], device=self.device).expand(n, 3)
        radius = m.height_span / 2.0
        c_i, c_j = self.gate_pos[i], self.gate_pos[j]
        pos = c_i + (c_j - c_i) * (theta / (2 * math.pi))[:, None] - (radius * torch.sin(theta))[:, None] * n_axis
        pos[:, 2] = m.height_base + m.height_span * alpha + self._uniform(n, -m.height_noise, m.height_noise)
        # Body x along the loop tangent, body z toward the loop centre, body y completing the frame.
        bx = -torch.cos(theta)[:, None] * n_axis + torch.sin(theta)[:, None] * up
        bz = torch.sin(theta)[:, None] * n_axis + torch.cos(theta)[:, None] * up
        by = torch.cross(bz, bx, dim=1)
        quat = quat_from_matrix(torch.stack([bx, by, bz], dim=2))
        speed = m.speed * (1 - m.speed_drop * alpha) + self._uniform(n, -m.speed_noise, m.speed_noise)
        vel = speed.clamp(min=0.0)[:, None] * bx
        motors = torch.full((n, 4), self.sim.hover_motor_speed(), device=self.device)
        return pos, quat, vel, motors

    # ------------------------------------------------------------------ VecEnv
    def get_observations(self) -> TensorDict:
        """Observation groups: "policy" (36-D) and, if configured, "privileged" (6-D)."""
        return self._obs

    def _compute_observations(self) -> TensorDict:
        sim = self.sim
        rot = quat_to_matrix(sim.quat)  # R_bw, body → world
        rot_t = rot.transpose(1, 2)
        v_body = torch.einsum("nij,nj->ni", rot_t, sim.lin_vel)
        nxt = (self.target + 1) % self.num_gates
        corners = torch.cat([self.gate_corners[self.target], self.gate_corners[nxt]], dim=1)  # (N, 8, 3)
        corners_body = torch.einsum("nij,nkj->nki", rot_t, corners - sim.pos[:, None, :])  # eq. 6
        policy = torch.cat([v_body, rot.reshape(-1, 9), corners_body.reshape(-1, 24)], dim=1)
        groups = {"policy": policy}
        if self.cfg.privileged_critic:
            groups["privileged"] = torch.cat([sim.ang_vel, sim.pos], dim=1)
        return TensorDict(groups, batch_size=[self.num_envs], device=self.device)

    def step(self, actions: torch.Tensor) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict]:
        """Apply actions for one policy step, compute rewards and terminations, reset finished envs.

        Args:
            actions: Shape: (num_envs, 4), clamped to [−1, 1].

        Returns:
            Observations, rewards (num_envs,), dones (num_envs,), extras with "time_outs" (num_envs,),
            "gate_passed" (num_envs,) and "log" (scalars of the episodes that ended).
        """
        actions = actions.clamp(-1.0, 1.0)
        sim, cfg = self.sim, self.cfg
        sim.step(actions)
        self.episode_length_buf += 1
        self.common_step_counter += 1
        all_ids = slice(None)

        # Gate pass (eq. 4) in the target gate's frame.
        target_before = self.target
        local = self._gate_frame(sim.pos, target_before)
        inside = (local[:, 1].abs() < 0.5) & (local[:, 2].abs() < 0.5)
        passed = (self.prev_gate_x > GATE_X) & (local[:, 0] <= GATE_X) & inside
        wrong_way = (self.prev_gate_x < -GATE_X) & (local[:, 0] >= -GATE_X) & inside
        self.gates_passed += passed.long()
        self.target = torch.where(passed, (self.target + 1) % self.num_gates, self.target)
        local_new = torch.where(passed[:, None], self._gate_frame(sim.pos, self.target), local)
        tight = self.tight_second[target_before]

        # Progress (eqs. 2–3) against the target after the pass: G jumps by one there, but that step's
        # progress reward is zeroed anyway.
        progress = self._progress_measure(all_ids, self.target, self.gates_passed)
        delta = progress - self.prev_progress

        # Entry half-plane: once per visit of the pair's second gate as target, back on its approach side.
        r = cfg.reward
        entry = self.tight_second[self.target] & ~self.entry_given & (local_new[:, 0] > r.entry_threshold)
        self.entry_given = torch.where(passed, False, self.entry_given | entry)

        warm = self.episode_length_buf > cfg.termination.crash_warmup_steps
        crash = (sim.contact > 0) & warm
        self.crash_count += crash.long()

        transition = self._transition(passed, delta, tight, actions, crash, entry, local_new)

        # Terminations (REFERENCE §4): deaths, then time-outs that are not deaths.
        t = cfg.termination
        z = sim.pos[:, 2]
        time_s = self.episode_length_buf.float() * self.dt
        finite = torch.isfinite(sim.pos).all(dim=1) & torch.isfinite(sim.lin_vel).all(dim=1)
        causes = {
            "too_high": z > t.z_max,
            "too_low": (z < t.z_min) & (time_s > t.z_min_after_s),
            "crashed": self.crash_count > t.crash_threshold,
            "non_finite": ~finite,
        }
        if t.wrong_way:
            causes["wrong_way"] = wrong_way
        died = torch.stack(list(causes.values())).any(dim=0)
        time_out = (self.episode_length_buf >= self.max_episode_length) & ~died

        reward = torch.zeros(self.num_envs, device=self.device)
        for name, value in self._reward_terms(transition).items():
            value = torch.where(died, 0.0, value)
            self.episode_sums[name] += value
            reward += value
        death = torch.where(died, r.scales.death, 0.0)
        self.episode_sums["death"] += death
        reward = torch.where(died, death, reward)

        self.prev_gate_x = local_new[:, 0]
        self.prev_progress = progress
        self.prev_actions = actions

        dones = died | time_out
        # "gate_passed": the crossing test fired this step (before any reset), for lap timing.
        extras = {"time_outs": time_out, "gate_passed": passed, "log": {}}
        done_ids = dones.nonzero(as_tuple=False).squeeze(-1)
        if len(done_ids) > 0:
            extras["log"] = self._episode_log(done_ids, died, causes)
            self.reset_idx(done_ids)
        self._obs = self._compute_observations()
        return self._obs, reward, dones, extras

    def _transition(self, passed, delta, tight, actions, crash, entry, local) -> StepTransition:
        sim = self.sim
        t = StepTransition(
            passed=passed,
            progress_delta=delta,
            tight_pair=tight,
            speed=sim.lin_vel.norm(dim=1),
            action_delta_sq=((actions - self.prev_actions) ** 2).sum(dim=1),
            crash=crash,
            entry=entry,
            dt=self.dt,
        )
        if self.reward_program is not None:
            t.pos, t.lin_vel, t.ang_vel, t.quat, t.actions = sim.pos, sim.lin_vel, sim.ang_vel, sim.quat, actions
            t.gate_pos = self.gate_pos[self.target]
            t.gate_normal = self.gate_normals[self.target]
            t.next_gate_pos = self.gate_pos[(self.target + 1) % self.num_gates]
            t.gate_local = local
        return t

    def _reward_terms(self, t: StepTransition) -> dict[str, torch.Tensor]:
        """Weighted reward terms of a step: the reward program's, or the built-in terms of the config."""
        if self.reward_program is not None:
            terms = evaluate_program(self.reward_program, t)
            if terms.keys() != self.episode_sums.keys() - {"death"}:
                raise RuntimeError(f"reward program changed its term names to {sorted(terms)}")
            return terms
        return {name: weight * fn(t) for name, (weight, fn) in self.terms.items()}

    def _episode_log(
        self, done_ids: torch.Tensor, died: torch.Tensor, causes: dict[str, torch.Tensor]
    ) -> dict[str, torch.Tensor | float]:
        log: dict[str, torch.Tensor | float] = {
            f"Episode_Reward/{k}": v[done_ids].mean() for k, v in self.episode_sums.items()
        }
        log["Episode/gates_passed"] = self.gates_passed[done_ids].float().mean()
        log["Episode/death_rate"] = died[done_ids].float().mean()
        for cause, mask in causes.items():
            log[f"Death/{cause}"] = mask[done_ids].float().mean()
        log["Episode/length_s"] = self.episode_length_buf[done_ids].float().mean() * self.dt
        stage, _, _ = self.curriculum_stage()
        log["Curriculum/rho"] = self.progress_ratio
        log["Curriculum/stage"] = float(stage)
        log["Curriculum/midloop_share"] = self.midloop_share()
        return log
