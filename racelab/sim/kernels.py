"""Warp kernels of the batched Crazyflie simulator.

One launch of `step_policy` advances every environment by one policy step: `decimation` physics substeps
of rate PID → mixer → motor lag → rotor forces and drag → rigid-body integration → collisions. All
per-environment state lives in arrays that torch tensors share (see `quadsim.py`).

Quaternions are stored (w, x, y, z) in memory and converted to Warp's (x, y, z, w) on load.
"""

from __future__ import annotations

import warp as wp

# Forward-only kernels (no adjoints to compile); fast-math lets the compiler fuse and reorder float ops.
wp.set_module_options({"enable_backward": False, "fast_math": True})


@wp.struct
class Vehicle:
    """Constants shared by all environments (SI units)."""

    mass: float  # kg
    inv_mass: float  # 1/kg
    gravity: float  # m/s², along −z
    inertia: wp.vec3  # kg·m², diagonal
    inv_inertia: wp.vec3  # 1/(kg·m²)
    half_extents: wp.vec3  # m, collision box half sizes (body frame)
    k_eta: float  # N/(rad/s)²
    motor_max: float  # rad/s
    dt_over_tau: float  # sim_dt / τ_m, the first-order motor-lag step
    speed_sq_mixer: wp.mat44  # A⁻¹ / k_eta: [T, Mx, My, Mz] → squared rotor speed commands
    torque_x: wp.vec4  # row 1 of A: y_i (x component of r_i × ẑ)
    torque_y: wp.vec4  # row 2 of A: −x_i
    torque_z: wp.vec4  # row 3 of A: k·s_i
    max_rate: wp.vec3  # rad/s at |a| = 1 (roll, pitch, yaw)
    integral_limit: wp.vec3  # clamp of ∫e
    sim_dt: float  # s
    decimation: int  # substeps per policy step
    friction: float  # Coulomb coefficient of the contact response


@wp.struct
class Frames:
    """Solid gate frames: one entry per distinct physical frame, four bars each (gate-local boxes)."""

    pos: wp.array(dtype=wp.vec3)  # frame centre, world
    rot: wp.array(dtype=wp.mat33)  # gate → world rotation
    bar_center: wp.array(dtype=wp.vec3)  # 4 bars, gate frame (same for every frame)
    bar_half: wp.array(dtype=wp.vec3)  # bar half extents, gate frame
    half_depth: float  # half thickness of a frame along its normal, m
    inner: float  # half side of the opening, m
    outer: float  # half side of the frame's outer edge, m
    count: int


@wp.func
def load_quat(q: wp.array2d(dtype=float), tid: int) -> wp.quat:
    """Read a (w, x, y, z) row into a Warp quaternion (x, y, z, w)."""
    return wp.quat(q[tid, 1], q[tid, 2], q[tid, 3], q[tid, 0])


@wp.func
def world_extent(rot: wp.mat33, half: wp.vec3) -> wp.vec3:
    """Half extents along the axes of `rot`'s parent frame of a box with body-frame half sizes `half`."""
    return wp.vec3(
        wp.abs(rot[0, 0]) * half[0] + wp.abs(rot[0, 1]) * half[1] + wp.abs(rot[0, 2]) * half[2],
        wp.abs(rot[1, 0]) * half[0] + wp.abs(rot[1, 1]) * half[1] + wp.abs(rot[1, 2]) * half[2],
        wp.abs(rot[2, 0]) * half[0] + wp.abs(rot[2, 1]) * half[1] + wp.abs(rot[2, 2]) * half[2],
    )


@wp.func
def rotor_speed_command(speed_sq: float, motor_max: float) -> float:
    """ω_des = sign(f)·√(|f|/k_eta) clamped to [0, motor_max], from speed_sq = f/k_eta; a negative force
    clamps to 0 either way, so this is √(max(f/k_eta, 0)) capped at motor_max.
    """
    return wp.min(wp.sqrt(wp.max(speed_sq, 0.0)), motor_max)


@wp.func
def resolve_contact(normal_axis: wp.vec3, friction: float, v: wp.vec3) -> wp.vec3:
    """Velocity after an inelastic contact with outward normal `normal_axis` (unit): the inward normal
    component is removed and the tangential velocity loses μ·|Δv_n| (Coulomb impulse).
    """
    vn = wp.dot(v, normal_axis)
    if vn >= 0.0:
        return v
    v_t = v - vn * normal_axis
    speed_t = wp.length(v_t)
    dv = -vn
    if speed_t > 1.0e-9:
        v_t = v_t * (wp.max(speed_t - friction * dv, 0.0) / speed_t)
    return v_t


@wp.kernel
def step_policy(
    veh: Vehicle,
    frames: Frames,
    actions: wp.array(dtype=wp.vec4),
    thrust_to_weight: wp.array(dtype=float),
    drag_coef: wp.array(dtype=wp.vec3),
    kp: wp.array(dtype=wp.vec3),
    ki: wp.array(dtype=wp.vec3),
    kd: wp.array(dtype=wp.vec3),
    pos: wp.array(dtype=wp.vec3),
    quat: wp.array2d(dtype=float),
    lin_vel: wp.array(dtype=wp.vec3),
    ang_vel: wp.array(dtype=wp.vec3),
    motor_speeds: wp.array(dtype=wp.vec4),
    rate_integral: wp.array(dtype=wp.vec3),
    prev_rate: wp.array(dtype=wp.vec3),
    contact: wp.array(dtype=wp.int32),
    contact_count: wp.array(dtype=wp.int32),
):
    """Advance one environment by one policy step (`veh.decimation` physics substeps)."""
    tid = wp.tid()

    # Action a ∈ [−1, 1]⁴ (REFERENCE §2): collective thrust and body-rate targets, held for the step.
    a = actions[tid]
    a0 = wp.clamp(a[0], -1.0, 1.0)
    rate_des = wp.cw_mul(
        wp.vec3(wp.clamp(a[1], -1.0, 1.0), wp.clamp(a[2], -1.0, 1.0), wp.clamp(a[3], -1.0, 1.0)), veh.max_rate
    )
    thrust_cmd = (a0 + 1.0) * 0.5 * veh.mass * veh.gravity * thrust_to_weight[tid]

    p = pos[tid]
    q = load_quat(quat, tid)
    v = lin_vel[tid]
    w = ang_vel[tid]
    rotor = motor_speeds[tid]
    integ = rate_integral[tid]
    w_prev = prev_rate[tid]
    k_drag = drag_coef[tid]
    gains_p = kp[tid]
    gains_i = ki[tid]
    gains_d = kd[tid]
    dt = veh.sim_dt
    inv_dt = 1.0 / dt
    gravity = wp.vec3(0.0, 0.0, -veh.gravity)
    half = veh.half_extents

    # Broad phase, once per policy step: frames whose solid ring the body could reach within this step
    # (body bounding sphere plus the distance it can fly, with a margin for acceleration).
    radius = wp.length(half)
    reach = wp.length(v) * dt * float(veh.decimation) * 1.1 + radius + 0.1
    near_mask = int(0)
    for f in range(frames.count):
        d0 = wp.transpose(frames.rot[f]) * (p - frames.pos[f])
        ring = wp.max(wp.abs(d0[1]), wp.abs(d0[2]))
        if wp.abs(d0[0]) < frames.half_depth + reach and ring < frames.outer + reach and ring > frames.inner - reach:
            near_mask = near_mask | (1 << f)

    touched = int(0)
    rot = wp.quat_to_matrix(q)  # body → world, kept in step with q
    for _sub in range(veh.decimation):
        # Rate PID at the physics rate: α = Kp·e + Ki·∫e − Kd·dω/dt (derivative of the measured rate).
        err = rate_des - w
        integ = wp.vec3(
            wp.clamp(integ[0] + err[0] * dt, -veh.integral_limit[0], veh.integral_limit[0]),
            wp.clamp(integ[1] + err[1] * dt, -veh.integral_limit[1], veh.integral_limit[1]),
            wp.clamp(integ[2] + err[2] * dt, -veh.integral_limit[2], veh.integral_limit[2]),
        )
        d_rate = (w - w_prev) * inv_dt
        w_prev = w
        alpha = wp.cw_mul(gains_p, err) + wp.cw_mul(gains_i, integ) - wp.cw_mul(gains_d, d_rate)
        moment = wp.cw_mul(veh.inertia, alpha)

        # Mixer: desired wrench → rotor forces f = A⁻¹·[T, M] → rotor speed commands (1/k_eta folded in).
        speed_sq = veh.speed_sq_mixer * wp.vec4(thrust_cmd, moment[0], moment[1], moment[2])
        w_cmd = wp.vec4(
            rotor_speed_command(speed_sq[0], veh.motor_max),
            rotor_speed_command(speed_sq[1], veh.motor_max),
            rotor_speed_command(speed_sq[2], veh.motor_max),
            rotor_speed_command(speed_sq[3], veh.motor_max),
        )
        # First-order motor lag: ω += (ω_des − ω)/τ_m · dt.
        rotor = rotor + (w_cmd - rotor) * veh.dt_over_tau

        # Forces of the actual (lagged) rotors: f_i = k_eta·ω_i²; torques through the rows of A.
        f_rot = veh.k_eta * wp.cw_mul(rotor, rotor)
        thrust = f_rot[0] + f_rot[1] + f_rot[2] + f_rot[3]
        torque = wp.vec3(wp.dot(veh.torque_x, f_rot), wp.dot(veh.torque_y, f_rot), wp.dot(veh.torque_z, f_rot))

        # Body-frame drag F = −(Σω_i)·K⊙v_body.
        v_body = wp.transpose(rot) * v
        rotor_sum = rotor[0] + rotor[1] + rotor[2] + rotor[3]
        f_body = wp.vec3(0.0, 0.0, thrust) - rotor_sum * wp.cw_mul(k_drag, v_body)
        acc = rot * f_body * veh.inv_mass + gravity

        # Semi-implicit Euler: velocities first, then positions and attitude with the new velocities.
        # Euler's equation with the gyroscopic term: J·ω̇ = τ − ω × (J·ω).
        w_dot = wp.cw_mul(veh.inv_inertia, torque - wp.cross(w, wp.cw_mul(veh.inertia, w)))
        p_start = p
        v = v + acc * dt
        p = p + v * dt
        w = w + w_dot * dt
        # Attitude: q ← normalise(q + dt/2 · q ⊗ (0, ω)), ω in the body frame. The error against the
        # exact exponential map is O((|ω|·dt)³) per substep, below float32 resolution at these rates.
        q = q + (0.5 * dt) * (q * wp.quat(w[0], w[1], w[2], 0.0))
        q = q * (1.0 / wp.length(q))
        rot = wp.quat_to_matrix(q)

        # Narrow phase against the bars of nearby frames: the body box against each bar as boxes
        # separated along the bar's axes (gate frame). The first overlapping bar is resolved along its
        # axis of least penetration, toward the side the body came from, so fast bodies never tunnel.
        if near_mask != 0:
            hit = int(0)
            for f in range(frames.count):
                if hit == 0 and (near_mask & (1 << f)) != 0:
                    rg = frames.rot[f]
                    rg_t = wp.transpose(rg)
                    p_loc = rg_t * (p - frames.pos[f])
                    ring = wp.max(wp.abs(p_loc[1]), wp.abs(p_loc[2]))
                    # Exact early out: the bounding sphere misses the ring (in front, behind, outside it, or
                    # well inside the opening).
                    if (
                        wp.abs(p_loc[0]) < frames.half_depth + radius
                        and ring < frames.outer + radius
                        and ring > frames.inner - radius
                    ):
                        p_old = rg_t * (p_start - frames.pos[f])
                        ext = world_extent(rg_t * rot, half)
                        for b in range(4):
                            c = frames.bar_center[b]
                            hb = frames.bar_half[b] + ext
                            d = p_loc - c
                            o = wp.vec3(hb[0] - wp.abs(d[0]), hb[1] - wp.abs(d[1]), hb[2] - wp.abs(d[2]))
                            if hit == 0 and o[0] > 0.0 and o[1] > 0.0 and o[2] > 0.0:
                                axis = int(0)
                                if o[1] < o[axis]:
                                    axis = 1
                                if o[2] < o[axis]:
                                    axis = 2
                                side = wp.sign(p_old[axis] - c[axis])
                                if p_old[axis] == c[axis]:
                                    side = wp.sign(d[axis])
                                n_loc = wp.vec3(0.0)
                                n_loc[axis] = side
                                p_loc[axis] = c[axis] + side * hb[axis]
                                p = frames.pos[f] + rg * p_loc
                                v = rg * resolve_contact(n_loc, veh.friction, rg_t * v)
                                hit = 1
            if hit != 0:
                touched = 1

        # Ground plane z = 0: the lowest point of the box stays at or above it.
        ext_z = wp.abs(rot[2, 0]) * half[0] + wp.abs(rot[2, 1]) * half[1] + wp.abs(rot[2, 2]) * half[2]
        if p[2] < ext_z:
            p = wp.vec3(p[0], p[1], ext_z)
            v = resolve_contact(wp.vec3(0.0, 0.0, 1.0), veh.friction, v)
            touched = 1

    pos[tid] = p
    quat[tid, 0] = q[3]
    quat[tid, 1] = q[0]
    quat[tid, 2] = q[1]
    quat[tid, 3] = q[2]
    lin_vel[tid] = v
    ang_vel[tid] = w
    motor_speeds[tid] = rotor
    rate_integral[tid] = integ
    prev_rate[tid] = w_prev
    contact[tid] = touched
    contact_count[tid] = contact_count[tid] + touched
