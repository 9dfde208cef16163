"""Warp kernels of the batched Crazyflie simulator.

One launch of `step_policy` advances every environment by one policy step: `decimation` physics substeps
of rate PID → mixer → motor lag → rotor forces and drag → rigid-body integration → collisions. All
per-environment state lives in arrays that torch tensors share (see `quadsim.py`).

Quaternions are stored (w, x, y, z) in memory and converted to Warp's (x, y, z, w) on load.
"""

from __future__ import annotations

import hashlib
import platform
from pathlib import Path

import warp as wp


def host_cpu_flags() -> str:
    """CPU compiler flags: `-march=native` on x86-64 (AVX for the 8-lane kernel), plus a define that names
    this CPU. Warp keys its kernel cache by the module's options, so the define keeps a binary built for
    one CPU from being loaded on another (a home folder shared by different cluster nodes).
    """
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return ""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
        ident = "\n".join(sorted({ln for ln in lines if ln.startswith(("model name", "flags"))}))
    except OSError:
        ident = platform.processor()
    return f"-march=native -DRACELAB_HOST_CPU_{hashlib.sha1(ident.encode()).hexdigest()[:12]}"


# Forward-only kernels (no adjoints to compile); fast-math lets the compiler fuse and reorder float ops.
wp.set_module_options({"enable_backward": False, "fast_math": True, "cpu_compiler_flags": host_cpu_flags()})


@wp.struct
class Vehicle:
    """Constants shared by all environments (SI units)."""

    mass: float  # kg, nominal: the scale of the collective command (per-environment 1/m: `inv_mass`)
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


@wp.func(inline=True)
def near_frames(veh: Vehicle, frames: Frames, p: wp.vec3, v: wp.vec3) -> int:
    """Broad phase, once per policy step: a bit mask of the frames whose solid ring the body could reach
    within the step (body bounding sphere plus the distance it can fly, with a margin for acceleration).
    """
    reach = wp.length(v) * veh.sim_dt * float(veh.decimation) * 1.1 + wp.length(veh.half_extents) + 0.1
    mask = int(0)
    for f in range(frames.count):
        d0 = wp.transpose(frames.rot[f]) * (p - frames.pos[f])
        ring = wp.max(wp.abs(d0[1]), wp.abs(d0[2]))
        if wp.abs(d0[0]) < frames.half_depth + reach and ring < frames.outer + reach and ring > frames.inner - reach:
            mask = mask | (1 << f)
    return mask


@wp.func(inline=True)
def collide_frames(
    veh: Vehicle, frames: Frames, near_mask: int, p_start: wp.vec3, p: wp.vec3, v: wp.vec3, rot: wp.mat33
):
    """Narrow phase against the bars of the frames in `near_mask`; returns (p, v, hit).

    The body box against each bar as boxes separated along the bar's axes (gate frame). The first
    overlapping bar is resolved along its axis of least penetration, toward the side the body was on at the
    start of the substep (`p_start`), so fast bodies never tunnel.
    """
    radius = wp.length(veh.half_extents)
    hit = int(0)
    for f in range(frames.count):
        if hit == 0 and (near_mask & (1 << f)) != 0:
            rg = frames.rot[f]
            rg_t = wp.transpose(rg)
            p_loc = rg_t * (p - frames.pos[f])
            ring = wp.max(wp.abs(p_loc[1]), wp.abs(p_loc[2]))
            # Exact early out: the bounding sphere misses the ring (in front, behind, outside it, or well
            # inside the opening).
            if (
                wp.abs(p_loc[0]) < frames.half_depth + radius
                and ring < frames.outer + radius
                and ring > frames.inner - radius
            ):
                p_old = rg_t * (p_start - frames.pos[f])
                ext = world_extent(rg_t * rot, veh.half_extents)
                for k in range(4):
                    c = frames.bar_center[k]
                    hb = frames.bar_half[k] + ext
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
    return p, v, hit


@wp.kernel
def step_policy(
    veh: Vehicle,
    frames: Frames,
    actions: wp.array(dtype=wp.vec4),
    thrust_to_weight: wp.array(dtype=float),
    inv_mass: wp.array(dtype=float),  # 1/kg, per environment (payload)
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
    inv_m = inv_mass[tid]
    gains_p = kp[tid]
    gains_i = ki[tid]
    gains_d = kd[tid]
    dt = veh.sim_dt
    inv_dt = 1.0 / dt
    gravity = wp.vec3(0.0, 0.0, -veh.gravity)
    half = veh.half_extents

    near_mask = near_frames(veh, frames, p, v)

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
        acc = rot * f_body * inv_m + gravity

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

        if near_mask != 0:
            p, v, hit = collide_frames(veh, frames, near_mask, p_start, p, v, rot)
            touched = touched | hit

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


# ---------------------------------------------------------------------------------------------------------
# CPU variant: eight environments per thread, each scalar of the model held in an 8-lane vector.
#
# Warp's CPU backend runs threads one after another and does not vectorise across them; one drone's
# substep is ~500 scalar instructions. Holding eight drones side by side in `Lanes` vectors lets the
# compiler use SIMD for the same arithmetic. Branchy parts (collisions) fall back to per-lane scalar code,
# shared with the kernel above. The math is the same as `step_policy`, operation for operation; the tests
# compare both kernels and the eager-torch twin.
# ---------------------------------------------------------------------------------------------------------

Lanes = wp.types.vector(length=8, dtype=wp.float32)
LaneInts = wp.types.vector(length=8, dtype=wp.int32)


@wp.func(inline=True)
def lanes_sqrt(a: Lanes) -> Lanes:
    """Lane-wise √."""
    r = Lanes()
    for i in range(8):
        r[i] = wp.sqrt(a[i])
    return r


@wp.func(inline=True)
def lanes_clamp(a: Lanes, lo: float, hi: float) -> Lanes:
    """Lane-wise clamp to [lo, hi]."""
    r = Lanes()
    for i in range(8):
        r[i] = wp.clamp(a[i], lo, hi)
    return r


@wp.func(inline=True)
def lanes_rotor_command(speed_sq: Lanes, motor_max: float) -> Lanes:
    """Lane-wise `rotor_speed_command`."""
    r = Lanes()
    for i in range(8):
        r[i] = wp.min(wp.sqrt(wp.max(speed_sq[i], 0.0)), motor_max)
    return r


@wp.func(inline=True)
def lanes_abs(a: Lanes) -> Lanes:
    """Lane-wise |a|."""
    r = Lanes()
    for i in range(8):
        r[i] = wp.abs(a[i])
    return r


@wp.kernel
def step_policy_lanes(
    veh: Vehicle,
    frames: Frames,
    num_envs: int,
    actions: wp.array(dtype=wp.vec4),
    thrust_to_weight: wp.array(dtype=float),
    inv_mass: wp.array(dtype=float),  # 1/kg, per environment (payload)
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
    """Advance environments 8·tid … 8·tid+7 by one policy step; lanes past `num_envs` repeat the last
    environment and are not stored.
    """
    tid = wp.tid()
    base = tid * 8

    # Gather: structure of arrays over the eight lanes.
    px = Lanes()
    py = Lanes()
    pz = Lanes()
    qw = Lanes()
    qx = Lanes()
    qy = Lanes()
    qz = Lanes()
    vx = Lanes()
    vy = Lanes()
    vz = Lanes()
    wx = Lanes()
    wy = Lanes()
    wz = Lanes()
    m0 = Lanes()
    m1 = Lanes()
    m2 = Lanes()
    m3 = Lanes()
    ix = Lanes()
    iy = Lanes()
    iz = Lanes()
    ox = Lanes()  # previous measured rate
    oy = Lanes()
    oz = Lanes()
    rdx = Lanes()  # rate targets
    rdy = Lanes()
    rdz = Lanes()
    thrust_cmd = Lanes()
    inv_m = Lanes()
    kdx = Lanes()  # drag coefficients
    kdy = Lanes()
    kdz = Lanes()
    kpx = Lanes()
    kpy = Lanes()
    kpz = Lanes()
    kix = Lanes()
    kiy = Lanes()
    kiz = Lanes()
    gdx = Lanes()  # derivative gains
    gdy = Lanes()
    gdz = Lanes()
    near = LaneInts()
    touched = LaneInts()
    for i in range(8):
        e = wp.min(base + i, num_envs - 1)
        p = pos[e]
        px[i] = p[0]
        py[i] = p[1]
        pz[i] = p[2]
        qw[i] = quat[e, 0]
        qx[i] = quat[e, 1]
        qy[i] = quat[e, 2]
        qz[i] = quat[e, 3]
        v = lin_vel[e]
        vx[i] = v[0]
        vy[i] = v[1]
        vz[i] = v[2]
        w = ang_vel[e]
        wx[i] = w[0]
        wy[i] = w[1]
        wz[i] = w[2]
        m = motor_speeds[e]
        m0[i] = m[0]
        m1[i] = m[1]
        m2[i] = m[2]
        m3[i] = m[3]
        g = rate_integral[e]
        ix[i] = g[0]
        iy[i] = g[1]
        iz[i] = g[2]
        o = prev_rate[e]
        ox[i] = o[0]
        oy[i] = o[1]
        oz[i] = o[2]
        # Action a ∈ [−1, 1]⁴ (REFERENCE §2).
        a = actions[e]
        rdx[i] = wp.clamp(a[1], -1.0, 1.0) * veh.max_rate[0]
        rdy[i] = wp.clamp(a[2], -1.0, 1.0) * veh.max_rate[1]
        rdz[i] = wp.clamp(a[3], -1.0, 1.0) * veh.max_rate[2]
        thrust_cmd[i] = (wp.clamp(a[0], -1.0, 1.0) + 1.0) * 0.5 * veh.mass * veh.gravity * thrust_to_weight[e]
        inv_m[i] = inv_mass[e]
        c = drag_coef[e]
        kdx[i] = c[0]
        kdy[i] = c[1]
        kdz[i] = c[2]
        c = kp[e]
        kpx[i] = c[0]
        kpy[i] = c[1]
        kpz[i] = c[2]
        c = ki[e]
        kix[i] = c[0]
        kiy[i] = c[1]
        kiz[i] = c[2]
        c = kd[e]
        gdx[i] = c[0]
        gdy[i] = c[1]
        gdz[i] = c[2]
        near[i] = near_frames(veh, frames, p, v)
        touched[i] = 0
    any_near = int(0)
    for i in range(8):
        any_near = any_near | near[i]

    dt = veh.sim_dt
    inv_dt = 1.0 / dt
    lim = veh.integral_limit
    jx = veh.inertia[0]
    jy = veh.inertia[1]
    jz = veh.inertia[2]
    mix = veh.speed_sq_mixer
    tqx = veh.torque_x
    tqy = veh.torque_y
    tqz = veh.torque_z
    half = veh.half_extents

    # Rotation matrix of q (body → world), kept in step with q.
    r00 = Lanes(1.0) - 2.0 * (wp.cw_mul(qy, qy) + wp.cw_mul(qz, qz))
    r01 = 2.0 * (wp.cw_mul(qx, qy) - wp.cw_mul(qw, qz))
    r02 = 2.0 * (wp.cw_mul(qx, qz) + wp.cw_mul(qw, qy))
    r10 = 2.0 * (wp.cw_mul(qx, qy) + wp.cw_mul(qw, qz))
    r11 = Lanes(1.0) - 2.0 * (wp.cw_mul(qx, qx) + wp.cw_mul(qz, qz))
    r12 = 2.0 * (wp.cw_mul(qy, qz) - wp.cw_mul(qw, qx))
    r20 = 2.0 * (wp.cw_mul(qx, qz) - wp.cw_mul(qw, qy))
    r21 = 2.0 * (wp.cw_mul(qy, qz) + wp.cw_mul(qw, qx))
    r22 = Lanes(1.0) - 2.0 * (wp.cw_mul(qx, qx) + wp.cw_mul(qy, qy))

    for _sub in range(veh.decimation):
        # Rate PID: α = Kp·e + Ki·∫e − Kd·dω/dt.
        ex = rdx - wx
        ey = rdy - wy
        ez = rdz - wz
        ix = lanes_clamp(ix + ex * dt, -lim[0], lim[0])
        iy = lanes_clamp(iy + ey * dt, -lim[1], lim[1])
        iz = lanes_clamp(iz + ez * dt, -lim[2], lim[2])
        mx = jx * (wp.cw_mul(kpx, ex) + wp.cw_mul(kix, ix) - wp.cw_mul(gdx, (wx - ox) * inv_dt))
        my = jy * (wp.cw_mul(kpy, ey) + wp.cw_mul(kiy, iy) - wp.cw_mul(gdy, (wy - oy) * inv_dt))
        mz = jz * (wp.cw_mul(kpz, ez) + wp.cw_mul(kiz, iz) - wp.cw_mul(gdz, (wz - oz) * inv_dt))
        ox = wx
        oy = wy
        oz = wz

        # Mixer (A⁻¹/k_eta) → rotor speed commands → first-order motor lag.
        c0 = lanes_rotor_command(
            mix[0, 0] * thrust_cmd + mix[0, 1] * mx + mix[0, 2] * my + mix[0, 3] * mz, veh.motor_max
        )
        c1 = lanes_rotor_command(
            mix[1, 0] * thrust_cmd + mix[1, 1] * mx + mix[1, 2] * my + mix[1, 3] * mz, veh.motor_max
        )
        c2 = lanes_rotor_command(
            mix[2, 0] * thrust_cmd + mix[2, 1] * mx + mix[2, 2] * my + mix[2, 3] * mz, veh.motor_max
        )
        c3 = lanes_rotor_command(
            mix[3, 0] * thrust_cmd + mix[3, 1] * mx + mix[3, 2] * my + mix[3, 3] * mz, veh.motor_max
        )
        m0 = m0 + (c0 - m0) * veh.dt_over_tau
        m1 = m1 + (c1 - m1) * veh.dt_over_tau
        m2 = m2 + (c2 - m2) * veh.dt_over_tau
        m3 = m3 + (c3 - m3) * veh.dt_over_tau

        # Rotor forces f_i = k_eta·ω_i², thrust and torques through the rows of A.
        f0 = veh.k_eta * wp.cw_mul(m0, m0)
        f1 = veh.k_eta * wp.cw_mul(m1, m1)
        f2 = veh.k_eta * wp.cw_mul(m2, m2)
        f3 = veh.k_eta * wp.cw_mul(m3, m3)
        thrust = f0 + f1 + f2 + f3
        tx = tqx[0] * f0 + tqx[1] * f1 + tqx[2] * f2 + tqx[3] * f3
        ty = tqy[0] * f0 + tqy[1] * f1 + tqy[2] * f2 + tqy[3] * f3
        tz = tqz[0] * f0 + tqz[1] * f1 + tqz[2] * f2 + tqz[3] * f3

        # Body-frame drag −(Σω)·K⊙(Rᵀv), then world acceleration R·F/m + g.
        vbx = wp.cw_mul(r00, vx) + wp.cw_mul(r10, vy) + wp.cw_mul(r20, vz)
        vby = wp.cw_mul(r01, vx) + wp.cw_mul(r11, vy) + wp.cw_mul(r21, vz)
        vbz = wp.cw_mul(r02, vx) + wp.cw_mul(r12, vy) + wp.cw_mul(r22, vz)
        msum = m0 + m1 + m2 + m3
        fbx = -wp.cw_mul(msum, wp.cw_mul(kdx, vbx))
        fby = -wp.cw_mul(msum, wp.cw_mul(kdy, vby))
        fbz = thrust - wp.cw_mul(msum, wp.cw_mul(kdz, vbz))
        ax = wp.cw_mul(wp.cw_mul(r00, fbx) + wp.cw_mul(r01, fby) + wp.cw_mul(r02, fbz), inv_m)
        ay = wp.cw_mul(wp.cw_mul(r10, fbx) + wp.cw_mul(r11, fby) + wp.cw_mul(r12, fbz), inv_m)
        az = wp.cw_mul(wp.cw_mul(r20, fbx) + wp.cw_mul(r21, fby) + wp.cw_mul(r22, fbz), inv_m) - Lanes(veh.gravity)

        # J·ω̇ = τ − ω × (J·ω).
        hx = jx * wx
        hy = jy * wy
        hz = jz * wz
        wdx = (tx - (wp.cw_mul(wy, hz) - wp.cw_mul(wz, hy))) * veh.inv_inertia[0]
        wdy = (ty - (wp.cw_mul(wz, hx) - wp.cw_mul(wx, hz))) * veh.inv_inertia[1]
        wdz = (tz - (wp.cw_mul(wx, hy) - wp.cw_mul(wy, hx))) * veh.inv_inertia[2]

        # Semi-implicit Euler.
        sx = px
        sy = py
        sz = pz
        vx = vx + ax * dt
        vy = vy + ay * dt
        vz = vz + az * dt
        px = px + vx * dt
        py = py + vy * dt
        pz = pz + vz * dt
        wx = wx + wdx * dt
        wy = wy + wdy * dt
        wz = wz + wdz * dt

        # q ← normalise(q + dt/2 · q ⊗ (0, ω)).
        h = 0.5 * dt
        dqw = -(wp.cw_mul(qx, wx) + wp.cw_mul(qy, wy) + wp.cw_mul(qz, wz))
        dqx = wp.cw_mul(qw, wx) + wp.cw_mul(qy, wz) - wp.cw_mul(qz, wy)
        dqy = wp.cw_mul(qw, wy) + wp.cw_mul(qz, wx) - wp.cw_mul(qx, wz)
        dqz = wp.cw_mul(qw, wz) + wp.cw_mul(qx, wy) - wp.cw_mul(qy, wx)
        qw = qw + h * dqw
        qx = qx + h * dqx
        qy = qy + h * dqy
        qz = qz + h * dqz
        norm_sq = wp.cw_mul(qw, qw) + wp.cw_mul(qx, qx) + wp.cw_mul(qy, qy) + wp.cw_mul(qz, qz)
        n = wp.cw_div(Lanes(1.0), lanes_sqrt(norm_sq))
        qw = wp.cw_mul(qw, n)
        qx = wp.cw_mul(qx, n)
        qy = wp.cw_mul(qy, n)
        qz = wp.cw_mul(qz, n)
        r00 = Lanes(1.0) - 2.0 * (wp.cw_mul(qy, qy) + wp.cw_mul(qz, qz))
        r01 = 2.0 * (wp.cw_mul(qx, qy) - wp.cw_mul(qw, qz))
        r02 = 2.0 * (wp.cw_mul(qx, qz) + wp.cw_mul(qw, qy))
        r10 = 2.0 * (wp.cw_mul(qx, qy) + wp.cw_mul(qw, qz))
        r11 = Lanes(1.0) - 2.0 * (wp.cw_mul(qx, qx) + wp.cw_mul(qz, qz))
        r12 = 2.0 * (wp.cw_mul(qy, qz) - wp.cw_mul(qw, qx))
        r20 = 2.0 * (wp.cw_mul(qx, qz) - wp.cw_mul(qw, qy))
        r21 = 2.0 * (wp.cw_mul(qy, qz) + wp.cw_mul(qw, qx))
        r22 = Lanes(1.0) - 2.0 * (wp.cw_mul(qx, qx) + wp.cw_mul(qy, qy))

        # Gate frames, per lane (rare: only lanes whose broad phase found a frame within reach).
        if any_near != 0:
            for i in range(8):
                if near[i] != 0:
                    rot = wp.mat33(r00[i], r01[i], r02[i], r10[i], r11[i], r12[i], r20[i], r21[i], r22[i])
                    p_new, v_new, hit = collide_frames(
                        veh,
                        frames,
                        near[i],
                        wp.vec3(sx[i], sy[i], sz[i]),
                        wp.vec3(px[i], py[i], pz[i]),
                        wp.vec3(vx[i], vy[i], vz[i]),
                        rot,
                    )
                    if hit != 0:
                        px[i] = p_new[0]
                        py[i] = p_new[1]
                        pz[i] = p_new[2]
                        vx[i] = v_new[0]
                        vy[i] = v_new[1]
                        vz[i] = v_new[2]
                        touched[i] = 1

        # Ground plane: lowest point of the box at or above z = 0.
        ext_z = lanes_abs(r20) * half[0] + lanes_abs(r21) * half[1] + lanes_abs(r22) * half[2]
        # Branch-free (lanes on the ground are common): `resolve_contact` with the normal +z written out.
        for i in range(8):
            below = pz[i] < ext_z[i]
            into = below and vz[i] < 0.0
            speed_t = wp.sqrt(vx[i] * vx[i] + vy[i] * vy[i])
            scale = wp.where(
                speed_t > 1.0e-9, wp.max(speed_t + veh.friction * vz[i], 0.0) / wp.max(speed_t, 1.0e-9), 1.0
            )
            vx[i] = wp.where(into, vx[i] * scale, vx[i])
            vy[i] = wp.where(into, vy[i] * scale, vy[i])
            vz[i] = wp.where(into, 0.0, vz[i])
            pz[i] = wp.where(below, ext_z[i], pz[i])
            touched[i] = touched[i] | wp.where(below, 1, 0)

    # Scatter.
    for i in range(8):
        e = base + i
        if e < num_envs:
            pos[e] = wp.vec3(px[i], py[i], pz[i])
            quat[e, 0] = qw[i]
            quat[e, 1] = qx[i]
            quat[e, 2] = qy[i]
            quat[e, 3] = qz[i]
            lin_vel[e] = wp.vec3(vx[i], vy[i], vz[i])
            ang_vel[e] = wp.vec3(wx[i], wy[i], wz[i])
            motor_speeds[e] = wp.vec4(m0[i], m1[i], m2[i], m3[i])
            rate_integral[e] = wp.vec3(ix[i], iy[i], iz[i])
            prev_rate[e] = wp.vec3(ox[i], oy[i], oz[i])
            contact[e] = touched[i]
            contact_count[e] = contact_count[e] + touched[i]
