"""Warp kernels of the racing task: one thread per environment, two launches per policy step.

`task_step` runs after the simulator's step: gate-pass test (eq. 4), target update, progress (eqs. 2–3),
entry half-plane, crash count, terminations (REFERENCE §4) and the transition fields the reward terms
read. `reset_and_observe` places the environments that finished (curriculum of seed table III, gate
starts and the mid-loop branch of section IV) and writes every environment's observation (table II).

Why kernels: written as torch ops the task layer was ~560 small operations per step with host syncs (a
reset needs the indices of the finished environments), so on a GPU it was launch-bound at ~9 ms a step
against ~0.1 ms of physics. Here the reset is a per-thread branch and the random numbers come from a
per-environment Warp RNG state, so nothing waits for the host and both launches can be graph-captured.
The torch helpers in `racing_env` (`_gate_frame`, `_progress_measure`) compute the same quantities and
are what the tests compare against.
"""

from __future__ import annotations

import math

import warp as wp

TWO_PI = wp.constant(2.0 * math.pi)


@wp.struct
class TaskParams:
    """Constants of the task, fixed at construction (from `EnvConfig`)."""

    num_gates: int
    gate_x: float  # eq. 4 threshold on the gate-frame x
    half_opening: float  # |y_g|, |z_g| below this count as inside the aperture
    crash_warmup: int
    crash_threshold: int
    z_max: float
    z_min: float
    z_min_after_s: float
    dt: float
    max_episode_length: int
    wrong_way: int  # 1: a wrong-way pass is a death


@wp.struct
class TermParams:
    """Parameters of the progress measure and the entry term, one value per environment (views of the
    task's torch tensors; a population's members each fill their own environments).
    """

    projection: wp.array(dtype=wp.int32)  # 1: projection progress, 0: global progress (eq. 2)
    sigma_d: wp.array(dtype=float)  # σ_d of eq. 2 [m]
    entry_threshold: wp.array(dtype=float)  # gate-frame x [m] that counts as back on the approach side


@wp.struct
class ResetParams:
    """Reset placement (seed section IV); constants from `ResetConfig`/`MidLoopConfig`."""

    dist_low: float
    dist_high: float
    lateral: float
    height_noise: float
    attitude_noise: wp.vec3
    speed_low: float
    speed_high: float
    start_height: float
    hover_motor_speed: float
    loop_pair: int  # -1: the track has no tight same-direction pair
    loop_height_base: float
    loop_height_span: float
    loop_height_noise: float
    loop_speed: float
    loop_speed_drop: float
    loop_speed_noise: float


@wp.struct
class Gates:
    """The track's gates in flight order (views of the task's torch tensors)."""

    pos: wp.array(dtype=wp.vec3)
    rot: wp.array(dtype=wp.mat33)  # R_g, columns: normal (toward the approach side), lateral, up
    corners: wp.array2d(dtype=wp.vec3)  # (G, 4)
    tight_second: wp.array(dtype=wp.int32)  # 1: the second gate of a tight same-direction pair


@wp.struct
class TaskState:
    """Per-environment task state, updated in place by both kernels (views of RacingEnv's tensors)."""

    target: wp.array(dtype=wp.int32)
    gates_passed: wp.array(dtype=wp.int32)
    crash_count: wp.array(dtype=wp.int32)
    episode_length: wp.array(dtype=wp.int32)  # the time-out clock
    since_reset: wp.array(dtype=wp.int32)  # take-off grace and crash warm-up
    prev_gate_x: wp.array(dtype=float)
    prev_progress: wp.array(dtype=float)
    prev_actions: wp.array(dtype=wp.vec4)
    entry_given: wp.array(dtype=wp.int32)


@wp.func
def quat_wxyz_to_matrix(q: wp.vec4) -> wp.mat33:
    """(w, x, y, z) → body-to-world rotation, as racelab.sim.rotations.quat_to_matrix."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return wp.mat33(
        1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y),
        2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x),
        2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y),
    )


@wp.func
def quat_wxyz_from_euler_zyx(roll: float, pitch: float, yaw: float) -> wp.vec4:
    """q_z(yaw) ⊗ q_y(pitch) ⊗ q_x(roll), as racelab.sim.rotations.quat_from_euler_zyx."""
    cr, sr = wp.cos(roll * 0.5), wp.sin(roll * 0.5)
    cp, sp = wp.cos(pitch * 0.5), wp.sin(pitch * 0.5)
    cy, sy = wp.cos(yaw * 0.5), wp.sin(yaw * 0.5)
    return wp.vec4(
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


@wp.func
def quat_wxyz_from_axes(bx: wp.vec3, by: wp.vec3, bz: wp.vec3) -> wp.vec4:
    """The rotation whose columns are the body axes, as (w, x, y, z) with w ≥ 0."""
    m = wp.mat33(bx[0], by[0], bz[0], bx[1], by[1], bz[1], bx[2], by[2], bz[2])
    q = wp.quat_from_matrix(m)  # Warp order (x, y, z, w)
    s = 1.0
    if q[3] < 0.0:
        s = -1.0
    out = wp.vec4(q[3], q[0], q[1], q[2]) * s
    return out / wp.length(out)


@wp.func
def gate_local(gates: Gates, g: int, p: wp.vec3) -> wp.vec3:
    """R_gᵀ (p − p_g): the position in gate g's frame (x along its normal)."""
    return wp.transpose(gates.rot[g]) * (p - gates.pos[g])


@wp.func
def progress_measure(prm: TaskParams, terms: TermParams, i: int, gates: Gates, target: int, passed: int,
                     p: wp.vec3) -> float:
    """G = n_passed + 1 − tanh(d/σ_d) (eq. 2), or n_passed + the clamped projection on the segment, with
    environment i's parameters.
    """
    if terms.projection[i] == 0:
        return float(passed) + 1.0 - wp.tanh(wp.length(p - gates.pos[target]) / terms.sigma_d[i])
    start = gates.pos[(target - 1 + prm.num_gates) % prm.num_gates]
    seg = gates.pos[target] - start
    length = wp.max(wp.length(seg), 1.0e-6)
    s = wp.dot(p - start, seg) / (length * length)
    return float(passed) + wp.clamp(s, 0.0, 1.0)


@wp.func
def finite3(v: wp.vec3) -> bool:
    """All three components are finite."""
    return wp.isfinite(v[0]) and wp.isfinite(v[1]) and wp.isfinite(v[2])


@wp.kernel
def task_step(
    prm: TaskParams,
    terms: TermParams,
    gates: Gates,
    pos: wp.array(dtype=wp.vec3),
    lin_vel: wp.array(dtype=wp.vec3),
    contact: wp.array(dtype=wp.int32),
    actions: wp.array(dtype=wp.vec4),
    st: TaskState,  # updated in place
    # outputs of this step
    passed_out: wp.array(dtype=wp.bool),
    tight_out: wp.array(dtype=wp.bool),
    crash_out: wp.array(dtype=wp.bool),
    entry_out: wp.array(dtype=wp.bool),
    died_out: wp.array(dtype=wp.bool),
    time_out_out: wp.array(dtype=wp.bool),
    done_out: wp.array(dtype=wp.bool),
    progress_delta: wp.array(dtype=float),
    speed_out: wp.array(dtype=float),
    action_delta_sq: wp.array(dtype=float),
    local_out: wp.array(dtype=wp.vec3),
    causes: wp.array2d(dtype=float),  # (N, 5): too_high, too_low, crashed, non_finite, wrong_way
):
    """One environment's task update after the simulator's step (see the module docstring)."""
    i = wp.tid()
    p = pos[i]
    v = lin_vel[i]
    t = st.target[i]
    local = gate_local(gates, t, p)
    inside = wp.abs(local[1]) < prm.half_opening and wp.abs(local[2]) < prm.half_opening
    px = st.prev_gate_x[i]
    prev_g = st.prev_progress[i]
    passed = px > prm.gate_x and local[0] <= prm.gate_x and inside
    wrong = px < -prm.gate_x and local[0] >= -prm.gate_x and inside
    ep = st.episode_length[i] + 1
    # The take-off grace and the crash warm-up count from the reset, not from the episode clock, which a
    # trainer may start at random values (rsl-rl's init_at_random_ep_len) to spread the time-outs.
    flown = st.since_reset[i] + 1
    gp = st.gates_passed[i]
    t_new = t
    local_new = local
    if passed:
        gp = gp + 1
        t_new = (t + 1) % prm.num_gates
        local_new = gate_local(gates, t_new, p)
    # Progress against the target after the pass: G jumps by one there, but that step's progress reward
    # is zeroed anyway.
    progress = progress_measure(prm, terms, i, gates, t_new, gp, p)
    # Entry half-plane: once per visit of the pair's second gate as target, back on its approach side.
    given = st.entry_given[i]
    entry = gates.tight_second[t_new] != 0 and given == 0 and local_new[0] > terms.entry_threshold[i]
    if passed:
        st.entry_given[i] = 0
    elif entry:
        st.entry_given[i] = 1
    crash = contact[i] > 0 and flown > prm.crash_warmup
    cc = st.crash_count[i]
    if crash:
        cc = cc + 1

    time_s = float(flown) * prm.dt
    too_high = p[2] > prm.z_max
    too_low = p[2] < prm.z_min and time_s > prm.z_min_after_s
    crashed = cc > prm.crash_threshold
    non_finite = not (finite3(p) and finite3(v))
    wrong_death = wrong and prm.wrong_way != 0
    died = too_high or too_low or crashed or non_finite or wrong_death
    time_out = ep >= prm.max_episode_length and not died

    a = actions[i]
    da = a - st.prev_actions[i]

    st.target[i] = t_new
    st.gates_passed[i] = gp
    st.crash_count[i] = cc
    st.episode_length[i] = ep
    st.since_reset[i] = flown
    st.prev_gate_x[i] = local_new[0]
    st.prev_progress[i] = progress
    st.prev_actions[i] = a

    passed_out[i] = passed
    tight_out[i] = gates.tight_second[t] != 0
    crash_out[i] = crash
    entry_out[i] = entry
    died_out[i] = died
    time_out_out[i] = time_out
    done_out[i] = died or time_out
    progress_delta[i] = progress - prev_g
    speed_out[i] = wp.length(v)
    action_delta_sq[i] = wp.dot(da, da)
    local_out[i] = local_new
    causes[i, 0] = 1.0 if too_high else 0.0
    causes[i, 1] = 1.0 if too_low else 0.0
    causes[i, 2] = 1.0 if crashed else 0.0
    causes[i, 3] = 1.0 if non_finite else 0.0
    causes[i, 4] = 1.0 if wrong_death else 0.0


@wp.kernel
def reset_and_observe(
    prm: TaskParams,
    terms: TermParams,
    rp: ResetParams,
    knobs: wp.array2d(dtype=float),  # (N, 4), per environment: unlocked gates U (0: race starts only), p0,
    # mid-loop share, ϑ_max (a population's members each fill their own rows)
    gates: Gates,
    reset_mask: wp.array(dtype=wp.bool),
    rng: wp.array(dtype=wp.uint32),
    # simulator state (written for the environments that reset)
    pos: wp.array(dtype=wp.vec3),
    quat: wp.array(dtype=wp.vec4),
    lin_vel: wp.array(dtype=wp.vec3),
    ang_vel: wp.array(dtype=wp.vec3),
    motor_speeds: wp.array(dtype=wp.vec4),
    rate_integral: wp.array(dtype=wp.vec3),
    prev_rate: wp.array(dtype=wp.vec3),
    contact: wp.array(dtype=wp.int32),
    contact_count: wp.array(dtype=wp.int32),
    st: TaskState,
    reset_kind: wp.array(dtype=wp.int32),
    # observations of every environment
    obs: wp.array2d(dtype=float),  # (N, 36)
    privileged: wp.array2d(dtype=float),  # (N, 6)
):
    """Reset the environment if flagged (RNG state kept per environment), then write its observation."""
    i = wp.tid()
    if reset_mask[i]:
        state = rng[i]
        unlocked = int(knobs[i, 0])
        g = int(0)
        loop = False
        if unlocked > 0:
            other = 1 + wp.randi(state, 0, wp.max(1, unlocked - 1))  # U{1, …, max(1, U − 1)}
            take_off = wp.randf(state) < knobs[i, 1] or unlocked <= 1
            if not take_off:
                g = other
            loop = wp.randf(state) < knobs[i, 2] and rp.loop_pair >= 0

        # Gate start: 0.5–3.0 m behind gate g along its normal, lateral ±1 m, facing the gate. Gate 0 is a
        # race start on the ground; later gates start in the air at ± 0.3 m of the gate's height with
        # v0 ~ U(1.5, 4) m/s along −n and the motors at hover.
        r_g = gates.rot[g]
        normal = wp.vec3(r_g[0, 0], r_g[1, 0], r_g[2, 0])
        lateral = wp.vec3(r_g[0, 1], r_g[1, 1], r_g[2, 1])
        p = gates.pos[g] + wp.randf(state, rp.dist_low, rp.dist_high) * normal \
            + wp.randf(state, -rp.lateral, rp.lateral) * lateral
        airborne = g > 0
        yaw = wp.atan2(-normal[1], -normal[0]) + wp.randf(state, -rp.attitude_noise[2], rp.attitude_noise[2])
        roll = float(0.0)
        pitch = float(0.0)
        speed = float(0.0)
        motor = float(0.0)
        if airborne:
            p = wp.vec3(p[0], p[1], gates.pos[g][2] + wp.randf(state, -rp.height_noise, rp.height_noise))
            roll = wp.randf(state, -rp.attitude_noise[0], rp.attitude_noise[0])
            pitch = wp.randf(state, -rp.attitude_noise[1], rp.attitude_noise[1])
            speed = wp.randf(state, rp.speed_low, rp.speed_high)
            motor = rp.hover_motor_speed
        else:
            p = wp.vec3(p[0], p[1], rp.start_height)
        q = quat_wxyz_from_euler_zyx(roll, pitch, yaw)
        v = -speed * normal

        if loop:
            # Mid-loop start (section IV): phase α from just after the pair's first gate (0) to the apex (1);
            # the loop lies in the plane of the pair's normal and the vertical, drifting laterally from
            # the first gate to the second.
            j = rp.loop_pair
            k = (j - 1 + prm.num_gates) % prm.num_gates
            alpha = wp.randf(state)
            theta = alpha * knobs[i, 3]
            r_j = gates.rot[j]
            n_axis = wp.vec3(r_j[0, 0], r_j[1, 0], r_j[2, 0])
            up = wp.vec3(0.0, 0.0, 1.0)
            radius = rp.loop_height_span * 0.5
            c_k = gates.pos[k]
            p = c_k + (gates.pos[j] - c_k) * (theta / TWO_PI) - (radius * wp.sin(theta)) * n_axis
            p = wp.vec3(p[0], p[1], rp.loop_height_base + rp.loop_height_span * alpha
                        + wp.randf(state, -rp.loop_height_noise, rp.loop_height_noise))
            # Body x along the loop tangent, body z toward the loop centre.
            bx = -wp.cos(theta) * n_axis + wp.sin(theta) * up
            bz = wp.sin(theta) * n_axis + wp.cos(theta) * up
            q = quat_wxyz_from_axes(bx, wp.cross(bz, bx), bz)
            speed = rp.loop_speed * (1.0 - rp.loop_speed_drop * alpha) \
                + wp.randf(state, -rp.loop_speed_noise, rp.loop_speed_noise)
            v = wp.max(speed, 0.0) * bx
            motor = rp.hover_motor_speed
            g = j

        pos[i] = p
        quat[i] = q
        lin_vel[i] = v
        ang_vel[i] = wp.vec3(0.0)
        motor_speeds[i] = wp.vec4(motor)
        rate_integral[i] = wp.vec3(0.0)
        prev_rate[i] = wp.vec3(0.0)
        contact[i] = 0
        contact_count[i] = 0
        kind = int(1)
        if loop:
            kind = 2
        elif g == 0:
            kind = 0
        reset_kind[i] = kind
        st.target[i] = g
        st.gates_passed[i] = 0
        st.crash_count[i] = 0
        st.episode_length[i] = 0
        st.since_reset[i] = 0
        st.prev_actions[i] = wp.vec4(0.0)
        st.entry_given[i] = 0
        st.prev_gate_x[i] = gate_local(gates, g, p)[0]
        st.prev_progress[i] = progress_measure(prm, terms, i, gates, g, 0, p)
        rng[i] = state

    # Observation (table II, eq. 6): v^b = R_bwᵀ v, R_bw row-major, the corners of the target and of the
    # next gate in the body frame.
    p = pos[i]
    r = quat_wxyz_to_matrix(quat[i])
    rt = wp.transpose(r)
    vb = rt * lin_vel[i]
    for c in range(3):
        obs[i, c] = vb[c]
    for row in range(3):
        for col in range(3):
            obs[i, 3 + 3 * row + col] = r[row, col]
    t = st.target[i]
    nxt = (t + 1) % prm.num_gates
    for k in range(4):
        a = rt * (gates.corners[t, k] - p)
        b = rt * (gates.corners[nxt, k] - p)
        for c in range(3):
            obs[i, 12 + 3 * k + c] = a[c]
            obs[i, 24 + 3 * k + c] = b[c]
    w = ang_vel[i]
    for c in range(3):
        privileged[i, c] = w[c]
        privileged[i, 3 + c] = p[c]
