"""The racing task as an rsl-rl-lib `VecEnv` on top of `QuadSim`.

Observation (seed table II, eq. 5, 36-D): body-frame velocity v^b = R_bwᵀ v (3), R_bw flattened
row-major (9), the four corners of the current and of the next target gate in the body frame,
c^b = R_bwᵀ (c^w − p) (eq. 6; 2 × 12), corners in the order of `racelab.sim.track`. The optional
privileged group adds body angular velocity and world position (critic: 42-D).

Reward (eq. 1): r = Σ scales.<name> · r_<name> over the terms of `racelab.reward_terms` (seed:
progress, gate and time; the paper's ablated terms at scale 0), replaced by scales.death on a failure step.
Each term is a named function below (`TERM_FUNCTIONS`); per-episode sums are logged as
`Episode_Reward/<name>`.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
import warp as wp
from tensordict import TensorDict

from racelab.config import EnvConfig, RandomizationConfig, RewardConfig
from racelab.reward_terms import SUMMED_TERMS, log_key
from racelab.sim import QuadSim
from racelab.tasks import task_kernels
from racelab.tasks.reward_program import call_time_limit_s, check_finite, evaluate_program, load_reward_program
from racelab.tasks.transition import StepTransition

try:  # rsl-rl-lib's abstract base; the env works without it (evaluation of an exported policy)
    from rsl_rl.env import VecEnv
except ImportError:  # pragma: no cover - rsl-rl-lib is a dependency
    VecEnv = object  # type: ignore[assignment,misc]

#: Gate-pass test of eq. 4: x(t−1) > GATE_X and x(t) ≤ GATE_X in the target gate's frame.
GATE_X = 0.1


def reward_progress(t: StepTransition, *, clip_tight_pair: bool | torch.Tensor) -> torch.Tensor:
    """r_prog = clamp(G(t) − G(t−1), −1, 1) (eq. 3); 0 on a gate-pass step (no double counting with the
    gate bonus); negative increments clipped to 0 while flying the tight same-direction pair
    (`clip_tight_pair`: one flag, or one per environment, shape (num_envs,), bool).
    """
    r = t.progress_delta.clamp(-1.0, 1.0)
    if isinstance(clip_tight_pair, torch.Tensor):
        r = torch.where(t.tight_pair & clip_tight_pair, r.clamp(min=0.0), r)
    elif clip_tight_pair:
        r = torch.where(t.tight_pair, r.clamp(min=0.0), r)
    return torch.where(t.passed, torch.zeros_like(r), r)


def reward_gate(t: StepTransition) -> torch.Tensor:
    """r_gate ∈ {0, 1}: the crossing test of eq. 4 fired."""
    return t.passed.float()


def reward_time(t: StepTransition) -> torch.Tensor:
    """r_time = 1 every step (scale < 0: a time penalty)."""
    return torch.ones_like(t.speed)


def reward_speed(t: StepTransition, *, scale: float | torch.Tensor) -> torch.Tensor:
    """Ablated speed bonus tanh(|v| / scale) (`scale` [m/s]: one, or one per environment)."""
    return torch.tanh(t.speed / scale)


def reward_smooth(t: StepTransition) -> torch.Tensor:
    """Ablated action smoothness term ‖a(t) − a(t−1)‖² (scale ≤ 0)."""
    return t.action_delta_sq


def reward_crash(t: StepTransition) -> torch.Tensor:
    """Ablated crash term: 1 on a contact after the warm-up (scale ≤ 0)."""
    return t.crash.float()


def reward_entry(t: StepTransition) -> torch.Tensor:
    """Ablated entry half-plane bonus: 1 once per lap when the drone is back on the approach side
    (x_g > threshold) of the second gate of a tight same-direction pair.
    """
    return t.entry.float()


#: The torch function of each summed term of the registry (racelab.reward_terms), by name: the
#: unweighted per-environment term of a step, shape (num_envs,), from the step and the reward config.
TERM_FUNCTIONS: dict[str, Callable[[StepTransition, RewardConfig], torch.Tensor]] = {
    "progress": lambda t, r: reward_progress(t, clip_tight_pair=r.clip_tight_pair_progress),
    "gate": lambda t, r: reward_gate(t),
    "time": lambda t, r: reward_time(t),
    "speed": lambda t, r: reward_speed(t, scale=r.speed_scale),
    "smooth": lambda t, r: reward_smooth(t),
    "crash": lambda t, r: reward_crash(t),
    "entry": lambda t, r: reward_entry(t),
}


def weighted_terms(r: RewardConfig) -> dict[str, tuple[float, Callable[[StepTransition], torch.Tensor]]]:
    """The built-in terms a config switches on: name → (scale, fn(step)), the registry's summed terms with a
    non-zero scale in its order (the order the step reward sums them in).
    """
    out = {}
    for term in SUMMED_TERMS:
        scale = getattr(r.scales, term.name)
        if scale != 0.0:
            fn = TERM_FUNCTIONS[term.name]
            out[term.name] = (scale, lambda t, fn=fn: fn(t, r))
    return out


def tight_pairs(positions: torch.Tensor, normals: torch.Tensor, max_distance: float = 3.0) -> list[int]:
    """Indices j of gates whose predecessor j−1 faces the same way and stands within `max_distance`
    (powerloop: gate 3 after gate 2). Flying such a pair forces the drone away from the second gate.
    """
    n = len(positions)
    out = []
    for j in range(n):
        i = (j - 1) % n
        same = float(normals[i] @ normals[j]) > 0.99
        if same and float((positions[j] - positions[i]).norm()) < max_distance:
            out.append(j)
    return out


def sample_env_params(sim: QuadSim, cfg: RandomizationConfig, generator: torch.Generator, *,
                      envs: slice = slice(None)) -> None:
    """Domain randomisation of seed table IV (and the mass factor of a payload), per environment, written
    into `sim.params` in place (the environments `envs`, by default all: a population randomises each
    member's slice with its own generator).

    The factors are drawn by `generator` on the CPU and then copied to the simulator's device: torch's CUDA
    generator draws other numbers than its CPU generator from the same seed, and the same seed must give
    the same vehicles on every device (a robust evaluation on the CPU reproduces the GPU's; the CUDA task
    kernels are tested against the CPU's). It runs once per environment set, so the copy costs nothing.
    """
    n, dev = len(range(sim.num_envs)[envs]), sim.device
    v = sim.vehicle

    def factor(r) -> torch.Tensor:
        return (r.low + (r.high - r.low) * torch.rand(n, generator=generator)).to(dev)

    p = sim.params
    p.thrust_to_weight[envs] = v.thrust_to_weight * factor(cfg.thrust_to_weight)
    p.drag_coef[envs, 0] = v.drag_coef[0] * (xy := factor(cfg.drag_xy))
    p.drag_coef[envs, 1] = v.drag_coef[1] * xy
    p.drag_coef[envs, 2] = v.drag_coef[2] * factor(cfg.drag_z)
    kp_rp, ki_rp, kd_rp = factor(cfg.kp_roll_pitch), factor(cfg.ki_roll_pitch), factor(cfg.kd_roll_pitch)
    for axis in (0, 1):
        p.kp[envs, axis] = v.kp[axis] * kp_rp
        p.ki[envs, axis] = v.ki[axis] * ki_rp
        p.kd[envs, axis] = v.kd[axis] * kd_rp
    p.kp[envs, 2] = v.kp[2] * factor(cfg.kp_yaw)
    p.ki[envs, 2] = v.ki[2] * factor(cfg.ki_yaw)
    # Drawn last, so that the table-IV factors of a seed are the same with or without a payload range. In
    # float64: a factor of exactly 1 gives the nominal 1/m, bit for bit.
    mass = v.mass * (cfg.mass.low + (cfg.mass.high - cfg.mass.low) * torch.rand(n, generator=generator,
                                                                                dtype=torch.float64))
    p.inv_mass[envs] = (1.0 / mass).to(dev)


class RacingTaskBase:
    """What `RacingEnv` and the torch task layer kept as the benchmark baseline share: the simulator and
    the track's gates, domain randomisation, the curriculum schedule (seed table III, the mid-loop
    share) and the torch gate geometry.
    """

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
        """The simulator, the gates and the schedule's counters (the config is read here, once)."""
        self.cfg = cfg
        self.device = torch.device(device)
        self.num_envs = cfg.num_envs
        self.sim = QuadSim(num_envs=cfg.num_envs, device=self.device, track=cfg.track)
        self.device = self.sim.device  # cuda → cuda:N
        self.dt = self.sim.policy_dt
        self.max_episode_length = int(round(cfg.termination.episode_length_s / self.dt))
        self.generator = torch.Generator(device=self.device).manual_seed(seed)  # the torch task layer's resets
        self.params_generator = torch.Generator().manual_seed(seed)  # on the CPU: see sample_env_params
        self.total_iterations = total_iterations
        self.num_steps_per_env = num_steps_per_env
        self.start_iteration = start_iteration
        self.race_starts_only = race_starts_only
        self.common_step_counter = 0
        self._randomize()

        track = self.sim.track
        self.num_gates = track.num_gates
        self.gate_pos = self.sim.gate_pos
        self.gate_rot = self.sim.gate_rot
        self.gate_normals = self.gate_rot[:, :, 0]
        self.gate_corners = self.sim.gate_corners  # (G, 4, 3)
        pairs = tight_pairs(self.gate_pos.cpu(), self.gate_normals.cpu())
        self.tight_second = torch.zeros(self.num_gates, dtype=torch.bool, device=self.device)
        self.tight_second[pairs] = True
        self.loop_pair = pairs[0] if pairs else None  # the gate reached through a mid-loop reset

    def _randomize(self) -> None:
        """Domain randomisation of every environment from `params_generator` (when the config enables it)."""
        if self.cfg.randomization.enabled:
            sample_env_params(self.sim, self.cfg.randomization, self.params_generator)

    @property
    def iteration(self) -> int:
        """The training iteration this step belongs to (for ρ)."""
        return self.start_iteration + self.common_step_counter // self.num_steps_per_env

    @property
    def progress_ratio(self) -> float:
        """ρ = k / K of seed section IV, in [0, 1]."""
        return min(1.0, self.iteration / max(1, self.total_iterations))

    def curriculum_stage(self, rho: float | None = None, cfg: EnvConfig | None = None) -> tuple[int, int, float]:
        """(stage number from 1, unlocked gates U, p0) at ρ (default: now), seed table III, of `cfg`'s
        curriculum (default: this task's; a population member's own).
        """
        rho = self.progress_ratio if rho is None else rho
        stages = (cfg or self.cfg).curriculum.stages
        for k, s in enumerate(stages):
            if rho < s.until:
                return k + 1, min(s.unlocked, self.num_gates), s.p0
        s = stages[-1]
        return len(stages), min(s.unlocked, self.num_gates), s.p0

    def midloop_share(self, rho: float | None = None, cfg: EnvConfig | None = None) -> float:
        """Share of resets given to the mid-loop branch at ρ: 0 until `start`, linear up to `fraction` (of
        `cfg`'s curriculum, default this task's).
        """
        curriculum = (cfg or self.cfg).curriculum
        m = curriculum.midloop
        rho = self.progress_ratio if rho is None else rho
        if not (m.enabled and curriculum.enabled) or self.loop_pair is None or rho <= m.start:
            return 0.0
        if m.full_at <= m.start:
            return m.fraction
        return m.fraction * min(1.0, (rho - m.start) / (m.full_at - m.start))

    # geometry (torch: tests, reward programs, the benchmark baseline)
    def _gate_frame(self, pos: torch.Tensor, gates: torch.Tensor) -> torch.Tensor:
        """Positions in the frames of `gates`: R_gᵀ (p − p_g). Shape: (n, 3)."""
        gates = gates.long()
        return torch.einsum("nij,ni->nj", self.gate_rot[gates], pos - self.gate_pos[gates])

    def _progress_measure(self, env_ids, target: torch.Tensor, passed: torch.Tensor) -> torch.Tensor:
        """G = n_passed + 1 − tanh(d/σ_d) (eq. 2), or the projection-based measure n_passed + s with
        s ∈ [0, 1] the advancement along the segment from the previous gate to the target.
        """
        pos = self.sim.pos[env_ids]
        target = target.long()
        r = self.cfg.reward
        if r.progress == "global":
            d = (pos - self.gate_pos[target]).norm(dim=1)
            return passed.float() + 1.0 - torch.tanh(d / r.sigma_d)
        start = self.gate_pos[(target - 1) % self.num_gates]
        seg = self.gate_pos[target] - start
        length = seg.norm(dim=1).clamp(min=1e-6)
        s = ((pos - start) * seg).sum(dim=1) / length**2
        return passed.float() + s.clamp(0.0, 1.0)


class RacingEnv(RacingTaskBase, VecEnv):
    """Drone racing through the gates of a track, N environments at once.

    The per-step work runs in two Warp kernels (`racelab.tasks.task_kernels`); the reward terms are torch
    functions of a `StepTransition` (or a reward program). Nothing in `step` waits for the device, except
    once per training iteration to emit the episode log. The config is read at construction.

    Attributes:
        num_envs: Number of environments.
        num_actions: 4 (collective thrust, roll, pitch, yaw rate), each in [−1, 1].
        max_episode_length: Policy steps per episode (1500 = 30 s).
        episode_length_buf: The episode clock for time-outs, in policy steps. Shape: (num_envs,), int32.
        steps_since_reset: Policy steps since the reset, for the take-off grace and the crash warm-up
            (equal to the clock unless the trainer started the clock at random values). Shape: (num_envs,).
        target: Index of each environment's target gate. Shape: (num_envs,), int32.
        gates_passed: Gates passed in the current episode. Shape: (num_envs,), int32.
        reset_kind: How each episode started: 0 take-off, 1 gate, 2 mid-loop. Shape: (num_envs,), int32.
        sim: The simulator.
    """

    num_actions = 4
    #: Death causes, in the column order of the kernel's `causes` output.
    CAUSES = ("too_high", "too_low", "crashed", "non_finite", "wrong_way")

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

        def buf(*shape: int, dtype=torch.float32) -> torch.Tensor:
            return torch.zeros(n, *shape, dtype=dtype, device=dev)

        i32, b = torch.int32, torch.bool
        self._episode_length = buf(dtype=i32)
        self.steps_since_reset = buf(dtype=i32)  # the episode clock may start at random values; this not
        self.target, self.gates_passed, self.crash_count = buf(dtype=i32), buf(dtype=i32), buf(dtype=i32)
        self.entry_given, self.reset_kind = buf(dtype=i32), buf(dtype=i32)
        self.prev_gate_x, self.prev_progress, self.prev_actions = buf(), buf(), buf(4)
        # Outputs of the step kernel (overwritten every step; what leaves `step` is copied).
        self._passed, self._tight, self._crash, self._entry = buf(dtype=b), buf(dtype=b), buf(dtype=b), buf(dtype=b)
        self._died, self._time_out, self._done = buf(dtype=b), buf(dtype=b), buf(dtype=b)
        self._progress_delta, self._speed, self._action_delta_sq = buf(), buf(), buf()
        self._local, self._causes = buf(3), buf(len(self.CAUSES))
        self._obs_buf, self._priv_buf = buf(36), buf(6)
        self._knobs = buf(4)  # per environment: unlocked, p0, mid-loop share, ϑ_max (see _set_knobs)
        self._knob_values: tuple[float, ...] | None = None
        self._rng = wp.array(self._initial_rng_states(seed), dtype=wp.uint32, device=self.sim.wp_device)
        wp.synchronize_device(self.sim.wp_device)  # the upload ran on Warp's stream; the kernels use torch's

        r = cfg.reward
        self.terms = self._make_terms()
        self._death_cost: float | torch.Tensor = r.scales.death  # per environment in a population
        self._load_reward_programs()
        self._bind_kernels()
        self._done.fill_(True)  # every environment starts with a reset
        self._launch_reset()
        if self.reads_state:  # the fields programs read, on the start states (for their numeric check)
            self._local.copy_(self._gate_frame(self.sim.pos, self.target))
            self._speed.copy_(self.sim.lin_vel.norm(dim=1))
        names = self._start_term_names()
        # Per-episode sums of each term and of the death cost, one column each; `episode_sums` views them.
        self._sums = buf(len(names) + 1)
        self._term_names = names
        self.episode_sums = {k: self._sums[:, j] for j, k in enumerate([*names, "death"])}
        stat_names = [log_key(k) for k in self.episode_sums]
        stat_names += ["Episode/gates_passed", "Episode/death_rate"]
        stat_names += [f"Death/{c}" for c in self.CAUSES if c != "wrong_way" or cfg.termination.wrong_way]
        stat_names += ["Episode/length_s"]
        self._stat_names = stat_names
        self._log_sum = torch.zeros(len(stat_names), device=dev)
        self._log_count = torch.zeros((), device=dev)
        self._obs = self._observations()

    @property
    def episode_length_buf(self) -> torch.Tensor:
        """The episode clock for time-outs, in policy steps. Shape: (num_envs,), int32."""
        return self._episode_length

    @episode_length_buf.setter
    def episode_length_buf(self, value: torch.Tensor) -> None:
        # rsl-rl assigns a new tensor (init_at_random_ep_len); the kernels hold views of this one.
        self._episode_length.copy_(value)

    def _make_terms(self) -> dict[str, tuple[float | torch.Tensor, Callable[[StepTransition], torch.Tensor]]]:
        """The built-in reward terms of the config: name → (scale, term function)."""
        return weighted_terms(self.cfg.reward)

    def _load_reward_programs(self) -> None:
        """Load (and statically check) the config's reward program, if it has one."""
        code = self.cfg.reward.code
        self.reward_program = load_reward_program(code) if code else None

    @property
    def reads_state(self) -> bool:
        """Whether a reward program runs, so the transition carries the state fields programs read."""
        return self.reward_program is not None

    def _start_term_names(self) -> list[str]:
        """The reward terms' names, the columns of the episode sums: the program's (after its numeric check
        on the start states) or the built-in terms' ("none" when every built-in scale is 0, see `_reward_terms`).
        """
        if self.reward_program is not None:
            t = self._transition()
            names = list(check_finite(self.reward_program, t))
            self.reward_program.time_limit_s = call_time_limit_s(t)  # from here on each call is timed
            return names
        return list(self.terms) or ["none"]

    def _term_params(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The task kernels' per-environment term parameters: (projection progress 0/1 int32, σ_d [m], entry
        threshold [m]), each of shape (num_envs,).
        """
        r, n, dev = self.cfg.reward, self.num_envs, self.device
        return (torch.full((n,), int(r.progress == "projection"), dtype=torch.int32, device=dev),
                torch.full((n,), r.sigma_d, device=dev), torch.full((n,), r.entry_threshold, device=dev))

    def _initial_rng_states(self, seed: int) -> np.ndarray:
        """The Warp RNG state of each environment at construction. Shape: (num_envs,), uint32."""
        return np.random.default_rng(seed).integers(0, 2**32, self.num_envs, dtype=np.uint64).astype(np.uint32)

    def _bind_kernels(self) -> None:
        cfg, sim = self.cfg, self.sim
        t, rc, m = cfg.termination, cfg.resets, cfg.curriculum.midloop
        prm = task_kernels.TaskParams()
        prm.num_gates = self.num_gates
        prm.gate_x = GATE_X
        prm.half_opening = 0.5
        prm.crash_warmup = t.crash_warmup_steps
        prm.crash_threshold = t.crash_threshold
        prm.z_max, prm.z_min, prm.z_min_after_s = t.z_max, t.z_min, t.z_min_after_s
        prm.dt = self.dt
        prm.max_episode_length = self.max_episode_length
        prm.wrong_way = int(t.wrong_way)
        rp = task_kernels.ResetParams()
        rp.dist_low, rp.dist_high = rc.distance
        rp.lateral, rp.height_noise = rc.lateral, rc.height_noise
        rp.attitude_noise = wp.vec3(*rc.attitude_noise)
        rp.speed_low, rp.speed_high = rc.speed
        rp.start_height = rc.start_height
        rp.hover_motor_speed = sim.hover_motor_speed()
        rp.loop_pair = -1 if self.loop_pair is None else self.loop_pair
        rp.loop_height_base, rp.loop_height_span, rp.loop_height_noise = m.height_base, m.height_span, m.height_noise
        rp.loop_speed, rp.loop_speed_drop, rp.loop_speed_noise = m.speed, m.speed_drop, m.speed_noise

        def w(x: torch.Tensor, dtype=None):
            return wp.from_torch(x, dtype=dtype) if dtype is not None else wp.from_torch(x)

        self._projection, self._sigma_d, self._entry_threshold = self._term_params()
        terms = task_kernels.TermParams()
        terms.projection, terms.sigma_d = w(self._projection), w(self._sigma_d)
        terms.entry_threshold = w(self._entry_threshold)
        s = sim.warp_state()
        self._tight_i32 = self.tight_second.int()
        gates = task_kernels.Gates()
        gates.pos, gates.rot = w(self.gate_pos, wp.vec3), w(self.gate_rot, wp.mat33)
        gates.corners, gates.tight_second = w(self.gate_corners, wp.vec3), w(self._tight_i32)
        st = task_kernels.TaskState()
        st.target, st.gates_passed, st.crash_count = w(self.target), w(self.gates_passed), w(self.crash_count)
        st.episode_length, st.since_reset = w(self._episode_length), w(self.steps_since_reset)
        st.prev_gate_x, st.prev_progress = w(self.prev_gate_x), w(self.prev_progress)
        st.prev_actions, st.entry_given = w(self.prev_actions, wp.vec4), w(self.entry_given)
        dev = sim.wp_device
        self._step_cmd = wp.launch(
            task_kernels.task_step, dim=self.num_envs, device=dev, record_cmd=True,
            inputs=[prm, terms, gates, s["pos"], s["lin_vel"], s["contact"], s["actions"], st, w(self._passed),
                    w(self._tight), w(self._crash), w(self._entry), w(self._died), w(self._time_out), w(self._done),
                    w(self._progress_delta), w(self._speed), w(self._action_delta_sq), w(self._local, wp.vec3),
                    w(self._causes)],
        )
        self._reset_cmd = wp.launch(
            task_kernels.reset_and_observe, dim=self.num_envs, device=dev, record_cmd=True,
            inputs=[prm, terms, rp, w(self._knobs), gates, w(self._done), self._rng, s["pos"], s["quat"], s["lin_vel"],
                    s["ang_vel"], s["motor_speeds"], s["rate_integral"], s["prev_rate"], s["contact"],
                    s["contact_count"], st, w(self.reset_kind), w(self._obs_buf), w(self._priv_buf)],
        )

    # ------------------------------------------------------------------ curriculum
    def _curriculum_knobs(self, cfg: EnvConfig) -> tuple[float, float, float, float]:
        """The reset parameters of `cfg`'s curriculum at the current ρ: (U, p0, mid-loop share, ϑ_max)."""
        m = cfg.curriculum.midloop
        if self.race_starts_only or not cfg.curriculum.enabled:
            return (0.0, 1.0, 0.0, 0.0)  # U = 0: every reset is a race start
        _, unlocked, p0 = self.curriculum_stage(cfg=cfg)
        theta_max = m.theta_max_early if self.progress_ratio < m.theta_switch else m.theta_max
        return (float(unlocked), p0, self.midloop_share(cfg=cfg), theta_max)

    def _set_knobs(self) -> None:
        """The curriculum's reset parameters at the current ρ, copied to the device when they change."""
        values = self._curriculum_knobs(self.cfg)
        if values != self._knob_values:
            for k, v in enumerate(values):  # fills, not a host-to-device copy: no sync
                self._knobs[:, k].fill_(v)
            self._knob_values = values

    # ------------------------------------------------------------------ resets
    def reset_idx(self, env_ids: torch.Tensor) -> None:
        """Reset `env_ids`: pick take-off, gate or mid-loop starts by the curriculum and place the drones."""
        self._done.zero_()
        self._done[torch.as_tensor(env_ids, device=self.device)] = True
        self._sums[self._done] = 0.0
        self._launch_reset()
        self._obs = self._observations()

    def _launch_reset(self) -> None:
        """Reset the environments flagged in `_done` and write every observation."""
        self._set_knobs()
        self._launch(self._reset_cmd)

    def _launch(self, cmd) -> None:
        """Launch a recorded kernel on torch's current stream, so that it and the torch ops around it stay
        in order (the simulator's own graph synchronises with that stream in `QuadSim.step`).
        """
        if self.device.type == "cuda":
            current = torch.cuda.current_stream(self.device)
            if getattr(self, "_wp_stream_of", None) != current.cuda_stream:  # wrap each torch stream once
                self._wp_stream, self._wp_stream_of = wp.stream_from_torch(current), current.cuda_stream
            cmd.launch(stream=self._wp_stream)
        else:
            cmd.launch()

    # ------------------------------------------------------------------ VecEnv
    def get_observations(self) -> TensorDict:
        """Observation groups: "policy" (36-D) and, if configured, "privileged" (6-D)."""
        return self._obs

    def _observations(self) -> TensorDict:
        # Copies: rsl-rl keeps the previous step's observations while the kernel writes the next ones.
        groups = {"policy": self._obs_buf.clone()}
        if self.cfg.privileged_critic:
            groups["privileged"] = self._priv_buf.clone()
        return TensorDict(groups, batch_size=[self.num_envs], device=self.device)

    def _compute_observations(self) -> TensorDict:
        """Recompute the observations of the current state (after the state was written directly)."""
        self._done.zero_()
        self._launch_reset()
        return self._observations()

    def step(self, actions: torch.Tensor) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict]:
        """Apply actions for one policy step, compute rewards and terminations, reset finished envs.

        Args:
            actions: Shape: (num_envs, 4), clamped to [−1, 1].

        Returns:
            Observations, rewards (num_envs,), dones (num_envs,), extras with "time_outs" (num_envs,),
            "gate_passed" (num_envs,) and "log" (means over the episodes that ended during the last
            training iteration; given on the iteration's last step).
        """
        self.sim.step(actions.clamp(-1.0, 1.0))
        self._launch(self._step_cmd)
        self.common_step_counter += 1
        died, done = self._died, self._done

        terms = self._reward_terms(self._transition())
        values = torch.stack([terms[k] for k in self._term_names], dim=1)  # the columns of _sums
        values = values.masked_fill(died[:, None], 0.0)
        death = died.float() * self._death_cost
        reward = torch.where(died, death, self._total_reward(values))
        self._sums += torch.cat([values, death[:, None]], dim=1)

        # Episode statistics of the environments that finished, summed until the log is emitted.
        stats = [self._sums, self.gates_passed[:, None].float(), died[:, None].float(), self._causes,
                 self._episode_length[:, None].float() * self.dt]
        if not self.cfg.termination.wrong_way:
            stats[3] = self._causes[:, :-1]
        # where, not a product with the done mask: a non-finite value of a running episode must not leak in.
        self._add_episode_stats(torch.where(done[:, None], torch.cat(stats, dim=1), 0.0), done)
        self._sums.masked_fill_(done[:, None], 0.0)

        # "gate_passed": the crossing test fired this step (before any reset), for lap timing.
        extras = {"time_outs": self._time_out.clone(), "gate_passed": self._passed.clone(), "log": {}}
        dones = done.clone()
        if self.common_step_counter % self.num_steps_per_env == 0:
            extras["log"] = self._episode_log()
        self._launch_reset()
        self._obs = self._observations()
        return self._obs, reward, dones, extras

    def _total_reward(self, values: torch.Tensor) -> torch.Tensor:
        """The sum of the weighted terms of each environment. Shape: (num_envs, terms) → (num_envs,)."""
        return values.sum(dim=1)

    def _add_episode_stats(self, ended: torch.Tensor, done: torch.Tensor) -> None:
        """Add the statistics of the episodes that ended this step (rows of the others are 0) to the log's
        sums. Shape of `ended`: (num_envs, statistics).
        """
        self._log_sum += ended.sum(dim=0)
        self._log_count += done.sum()

    def _transition(self) -> StepTransition:
        """The last step as the reward terms see it (the kernel's outputs; more fields for programs).

        These are the task's and the simulator's own buffers: the built-in terms only read them, and a reward
        program (`RewardProgram`) is called with clones of the fields it reads, never with these.
        """
        sim = self.sim
        t = StepTransition(
            passed=self._passed,
            progress_delta=self._progress_delta,
            tight_pair=self._tight,
            speed=self._speed,
            action_delta_sq=self._action_delta_sq,
            crash=self._crash,
            entry=self._entry,
            dt=self.dt,
        )
        if self.reads_state:
            target = self.target.long()
            t.pos, t.lin_vel, t.ang_vel, t.quat = sim.pos, sim.lin_vel, sim.ang_vel, sim.quat
            t.actions = self.prev_actions  # this step's actions (the kernel stored them for the next step)
            t.gate_pos = self.gate_pos[target]
            t.gate_normal = self.gate_normals[target]
            t.next_gate_pos = self.gate_pos[(target + 1) % self.num_gates]
            t.gate_local = self._local
        return t

    def _reward_terms(self, t: StepTransition) -> dict[str, torch.Tensor]:
        """Weighted reward terms of a step: the reward program's, or the built-in terms of the config."""
        if self.reward_program is not None:
            terms = evaluate_program(self.reward_program, t)
            if set(terms) != set(self.episode_sums) - {"death"}:
                raise RuntimeError(f"reward program changed its term names to {sorted(terms)}")
            return terms
        if not self.terms:
            return {"none": torch.zeros_like(t.speed)}
        return {name: weight * fn(t) for name, (weight, fn) in self.terms.items()}

    def _episode_log(self) -> dict[str, torch.Tensor | float]:
        count = float(self._log_count)  # the one host sync of an iteration
        log: dict[str, torch.Tensor | float] = {}
        if count > 0:
            means = self._log_sum / count
            log = {name: means[k] for k, name in enumerate(self._stat_names)}
        self._log_sum.zero_()
        self._log_count.zero_()
        # The iteration that just ended (the step counter already points at the next one).
        rho = min(1.0, (self.iteration - 1) / max(1, self.total_iterations))
        stage, _, _ = self.curriculum_stage(rho)
        log["Curriculum/rho"] = rho
        log["Curriculum/stage"] = float(stage)
        log["Curriculum/midloop_share"] = self.midloop_share(rho)
        return log
