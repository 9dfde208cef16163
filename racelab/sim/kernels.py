"""Warp kernels of the batched Crazyflie simulator.

One launch advances every environment by one policy step: `decimation` physics substeps of rate PID →
mixer → motor lag → rotor forces and drag → rigid-body integration → collisions. All per-environment
inputs and state live in arrays that torch tensors share (see `quadsim.py`), grouped in the `EnvInputs`
and `EnvState` structs.

The physics is written once (`lanes_policy_step`), over *lanes*: each scalar of the model is a
`wp.types.vector` of width W that holds W environments side by side (`LaneCommands`, `LaneBody`). Two
kernels run it:

- `step_policy`, W = 1: one environment per thread, for CUDA (and for the CPU where tests ask for it);
- `step_policy_lanes`, W = 8: eight environments per thread, for the CPU. Warp's CPU backend runs threads
  one after another and does not vectorise across them; eight drones side by side let the compiler use
  SIMD for the same arithmetic.

Both kernels do the same arithmetic on each lane. Branchy parts (collisions with gate frames) are per-lane
scalar code; ground contact is branch-free.

Quaternions are stored (w, x, y, z) in memory.
"""

# No `from __future__ import annotations` here: Warp reads the annotations of structs when they are
# declared, and `lane_structs` annotates its fields with the lane type it is given.

import hashlib
import platform
from pathlib import Path
from typing import Any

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

#: Environments per thread of the CPU kernel (`step_policy_lanes`): one AVX register of float32.
CPU_LANES = 8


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


@wp.struct
class EnvInputs:
    """Per-environment inputs of a policy step. Row e of every array belongs to environment e; N = number
    of environments.
    """

    actions: wp.array(dtype=wp.vec4)  # a ∈ [−1, 1]⁴ (clamped): collective thrust, roll, pitch, yaw rate. (N,)
    thrust_to_weight: wp.array(dtype=float)  # scale of the collective command (T/W). (N,)
    inv_mass: wp.array(dtype=float)  # 1/kg, per environment (payload). (N,)
    drag_coef: wp.array(dtype=wp.vec3)  # body-frame drag K, N·s/(m·rad). (N,)
    kp: wp.array(dtype=wp.vec3)  # rate PID proportional gains (roll, pitch, yaw). (N,)
    ki: wp.array(dtype=wp.vec3)  # rate PID integral gains. (N,)
    kd: wp.array(dtype=wp.vec3)  # rate PID derivative gains, on the measured rate. (N,)


@wp.struct
class EnvState:
    """Per-environment state, read and written in place by a policy step. N = number of environments."""

    pos: wp.array(dtype=wp.vec3)  # m, world position. (N,)
    quat: wp.array2d(dtype=float)  # attitude, body → world, (w, x, y, z). (N, 4)
    lin_vel: wp.array(dtype=wp.vec3)  # m/s, world frame. (N,)
    ang_vel: wp.array(dtype=wp.vec3)  # rad/s, body frame. (N,)
    motor_speeds: wp.array(dtype=wp.vec4)  # rad/s. (N,)
    rate_integral: wp.array(dtype=wp.vec3)  # rad, rate PID ∫e (clamped). (N,)
    prev_rate: wp.array(dtype=wp.vec3)  # rad/s, measured body rate of the last substep (PID derivative). (N,)
    contact: wp.array(dtype=wp.int32)  # 1 where a substep of the last policy step touched anything. (N,)
    contact_count: wp.array(dtype=wp.int32)  # policy steps with contact since the last reset. (N,)


@wp.func
def world_extent(rot: wp.mat33, half: wp.vec3) -> wp.vec3:
    """Half extents along the axes of `rot`'s parent frame of a box with body-frame half sizes `half`."""
    return wp.vec3(
        wp.abs(rot[0, 0]) * half[0] + wp.abs(rot[0, 1]) * half[1] + wp.abs(rot[0, 2]) * half[2],
        wp.abs(rot[1, 0]) * half[0] + wp.abs(rot[1, 1]) * half[1] + wp.abs(rot[1, 2]) * half[2],
        wp.abs(rot[2, 0]) * half[0] + wp.abs(rot[2, 1]) * half[1] + wp.abs(rot[2, 2]) * half[2],
    )


@wp.func(inline=True)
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


# ---------------------------------------------------------------------------------------------------------
# Lanes: the physics over W environments at once, each scalar of the model a W-wide vector.
# ---------------------------------------------------------------------------------------------------------

Lanes1 = wp.types.vector(length=1, dtype=wp.float32)
LaneInts1 = wp.types.vector(length=1, dtype=wp.int32)
Lanes8 = wp.types.vector(length=CPU_LANES, dtype=wp.float32)
LaneInts8 = wp.types.vector(length=CPU_LANES, dtype=wp.int32)


def lane_structs(lanes: type, lane_ints: type) -> tuple[type, type]:
    """The working set of one thread for W environments: `LaneCommands`, held for the policy step, and
    `LaneBody`, advanced by the substeps. `lanes` and `lane_ints` are W-wide float32 and int32 vectors;
    lane i of every field belongs to the same environment. Every field has shape (W,).
    """

    @wp.struct
    class LaneCommands:
        """Per-lane inputs of the policy step (held for all substeps)."""

        rate_x: lanes  # rad/s, body-rate target (roll)
        rate_y: lanes  # rad/s (pitch)
        rate_z: lanes  # rad/s (yaw)
        thrust: lanes  # N, collective thrust command
        inv_mass: lanes  # 1/kg
        drag_x: lanes  # N·s/(m·rad), body-frame drag K
        drag_y: lanes
        drag_z: lanes
        kp_x: lanes  # rate PID gains (roll, pitch, yaw)
        kp_y: lanes
        kp_z: lanes
        ki_x: lanes
        ki_y: lanes
        ki_z: lanes
        kd_x: lanes
        kd_y: lanes
        kd_z: lanes
        near: lane_ints  # broad phase: bit mask of the gate frames within reach during the step

    @wp.struct
    class LaneBody:
        """Per-lane state that the substeps advance."""

        px: lanes  # m, world position
        py: lanes
        pz: lanes
        qw: lanes  # attitude, body → world, unit quaternion
        qx: lanes
        qy: lanes
        qz: lanes
        vx: lanes  # m/s, world-frame velocity
        vy: lanes
        vz: lanes
        wx: lanes  # rad/s, body-frame angular velocity
        wy: lanes
        wz: lanes
        m0: lanes  # rad/s, rotor speeds
        m1: lanes
        m2: lanes
        m3: lanes
        ix: lanes  # rad, rate PID ∫e
        iy: lanes
        iz: lanes
        ox: lanes  # rad/s, measured rate of the previous substep
        oy: lanes
        oz: lanes
        touched: lane_ints  # 1 once a substep of the policy step touched the ground or a gate frame

    return LaneCommands, LaneBody


LaneCommands1, LaneBody1 = lane_structs(Lanes1, LaneInts1)
LaneCommands8, LaneBody8 = lane_structs(Lanes8, LaneInts8)


@wp.func(inline=True)
def lanes_sqrt(a: Any):
    """Lane-wise √."""
    r = type(a)()
    for i in range(len(a)):
        r[i] = wp.sqrt(a[i])
    return r


@wp.func(inline=True)
def lanes_clamp(a: Any, lo: float, hi: float):
    """Lane-wise clamp to [lo, hi]."""
    r = type(a)()
    for i in range(len(a)):
        r[i] = wp.clamp(a[i], lo, hi)
    return r


@wp.func(inline=True)
def lanes_rotor_command(speed_sq: Any, motor_max: float):
    """Lane-wise `rotor_speed_command`."""
    r = type(speed_sq)()
    for i in range(len(speed_sq)):
        r[i] = rotor_speed_command(speed_sq[i], motor_max)
    return r


@wp.func(inline=True)
def lanes_abs(a: Any):
    """Lane-wise |a|."""
    r = type(a)()
    for i in range(len(a)):
        r[i] = wp.abs(a[i])
    return r


@wp.func(inline=True)
def load_lane(veh: Vehicle, frames: Frames, inputs: EnvInputs, state: EnvState, e: int, i: int, cmd: Any, body: Any):
    """Environment `e` into lane `i` of `cmd` (a `LaneCommands`) and `body` (a `LaneBody`); returns both."""
    p = state.pos[e]
    body.px[i] = p[0]
    body.py[i] = p[1]
    body.pz[i] = p[2]
    body.qw[i] = state.quat[e, 0]
    body.qx[i] = state.quat[e, 1]
    body.qy[i] = state.quat[e, 2]
    body.qz[i] = state.quat[e, 3]
    v = state.lin_vel[e]
    body.vx[i] = v[0]
    body.vy[i] = v[1]
    body.vz[i] = v[2]
    w = state.ang_vel[e]
    body.wx[i] = w[0]
    body.wy[i] = w[1]
    body.wz[i] = w[2]
    m = state.motor_speeds[e]
    body.m0[i] = m[0]
    body.m1[i] = m[1]
    body.m2[i] = m[2]
    body.m3[i] = m[3]
    g = state.rate_integral[e]
    body.ix[i] = g[0]
    body.iy[i] = g[1]
    body.iz[i] = g[2]
    o = state.prev_rate[e]
    body.ox[i] = o[0]
    body.oy[i] = o[1]
    body.oz[i] = o[2]
    body.touched[i] = 0

    # Action a ∈ [−1, 1]⁴ (REFERENCE §2): collective thrust and body-rate targets, held for the step.
    a = inputs.actions[e]
    cmd.rate_x[i] = wp.clamp(a[1], -1.0, 1.0) * veh.max_rate[0]
    cmd.rate_y[i] = wp.clamp(a[2], -1.0, 1.0) * veh.max_rate[1]
    cmd.rate_z[i] = wp.clamp(a[3], -1.0, 1.0) * veh.max_rate[2]
    cmd.thrust[i] = (wp.clamp(a[0], -1.0, 1.0) + 1.0) * 0.5 * veh.mass * veh.gravity * inputs.thrust_to_weight[e]
    cmd.inv_mass[i] = inputs.inv_mass[e]
    c = inputs.drag_coef[e]
    cmd.drag_x[i] = c[0]
    cmd.drag_y[i] = c[1]
    cmd.drag_z[i] = c[2]
    c = inputs.kp[e]
    cmd.kp_x[i] = c[0]
    cmd.kp_y[i] = c[1]
    cmd.kp_z[i] = c[2]
    c = inputs.ki[e]
    cmd.ki_x[i] = c[0]
    cmd.ki_y[i] = c[1]
    cmd.ki_z[i] = c[2]
    c = inputs.kd[e]
    cmd.kd_x[i] = c[0]
    cmd.kd_y[i] = c[1]
    cmd.kd_z[i] = c[2]
    cmd.near[i] = near_frames(veh, frames, p, v)
    return cmd, body


@wp.func(inline=True)
def store_lane(state: EnvState, e: int, i: int, body: Any):
    """Lane `i` of `body` (a `LaneBody`) into environment `e` of `state`; counts the step's contact."""
    state.pos[e] = wp.vec3(body.px[i], body.py[i], body.pz[i])
    state.quat[e, 0] = body.qw[i]
    state.quat[e, 1] = body.qx[i]
    state.quat[e, 2] = body.qy[i]
    state.quat[e, 3] = body.qz[i]
    state.lin_vel[e] = wp.vec3(body.vx[i], body.vy[i], body.vz[i])
    state.ang_vel[e] = wp.vec3(body.wx[i], body.wy[i], body.wz[i])
    state.motor_speeds[e] = wp.vec4(body.m0[i], body.m1[i], body.m2[i], body.m3[i])
    state.rate_integral[e] = wp.vec3(body.ix[i], body.iy[i], body.iz[i])
    state.prev_rate[e] = wp.vec3(body.ox[i], body.oy[i], body.oz[i])
    state.contact[e] = body.touched[i]
    state.contact_count[e] = state.contact_count[e] + body.touched[i]


@wp.func(inline=True)
def lanes_rotation(qw: Any, qx: Any, qy: Any, qz: Any):
    """R(q), body → world, of every lane: returns its entries r00, r01, r02, r10, …, r22."""
    one = type(qw)(1.0)
    r00 = one - 2.0 * (wp.cw_mul(qy, qy) + wp.cw_mul(qz, qz))
    r01 = 2.0 * (wp.cw_mul(qx, qy) - wp.cw_mul(qw, qz))
    r02 = 2.0 * (wp.cw_mul(qx, qz) + wp.cw_mul(qw, qy))
    r10 = 2.0 * (wp.cw_mul(qx, qy) + wp.cw_mul(qw, qz))
    r11 = one - 2.0 * (wp.cw_mul(qx, qx) + wp.cw_mul(qz, qz))
    r12 = 2.0 * (wp.cw_mul(qy, qz) - wp.cw_mul(qw, qx))
    r20 = 2.0 * (wp.cw_mul(qx, qz) - wp.cw_mul(qw, qy))
    r21 = 2.0 * (wp.cw_mul(qy, qz) + wp.cw_mul(qw, qx))
    r22 = one - 2.0 * (wp.cw_mul(qx, qx) + wp.cw_mul(qy, qy))
    return r00, r01, r02, r10, r11, r12, r20, r21, r22


@wp.func(inline=True)
def lanes_policy_step(veh: Vehicle, frames: Frames, c: Any, b: Any):
    """`veh.decimation` physics substeps of every lane under the commands `c` (a `LaneCommands`); returns
    the advanced `b` (a `LaneBody`).
    """
    any_near = int(0)
    for i in range(len(c.near)):
        any_near = any_near | c.near[i]

    # The substep loop carries the state in plain local lanes, not in `b`: a struct carried through the
    # loop, or passed through a function each substep, compiles to 12–25 % slower code for the CPU (the
    # 8-lane kernel, measured).
    px = b.px
    py = b.py
    pz = b.pz
    qw = b.qw
    qx = b.qx
    qy = b.qy
    qz = b.qz
    vx = b.vx
    vy = b.vy
    vz = b.vz
    wx = b.wx
    wy = b.wy
    wz = b.wz
    m0 = b.m0
    m1 = b.m1
    m2 = b.m2
    m3 = b.m3
    ix = b.ix
    iy = b.iy
    iz = b.iz
    ox = b.ox
    oy = b.oy
    oz = b.oz
    touched = b.touched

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
    gravity = type(px)(veh.gravity)

    r00, r01, r02, r10, r11, r12, r20, r21, r22 = lanes_rotation(qw, qx, qy, qz)  # kept in step with q
    for _sub in range(veh.decimation):
        # Rate PID at the physics rate: α = Kp·e + Ki·∫e − Kd·dω/dt (derivative of the measured rate); M = J·α.
        ex = c.rate_x - wx
        ey = c.rate_y - wy
        ez = c.rate_z - wz
        ix = lanes_clamp(ix + ex * dt, -lim[0], lim[0])
        iy = lanes_clamp(iy + ey * dt, -lim[1], lim[1])
        iz = lanes_clamp(iz + ez * dt, -lim[2], lim[2])
        mx = jx * (wp.cw_mul(c.kp_x, ex) + wp.cw_mul(c.ki_x, ix) - wp.cw_mul(c.kd_x, (wx - ox) * inv_dt))
        my = jy * (wp.cw_mul(c.kp_y, ey) + wp.cw_mul(c.ki_y, iy) - wp.cw_mul(c.kd_y, (wy - oy) * inv_dt))
        mz = jz * (wp.cw_mul(c.kp_z, ez) + wp.cw_mul(c.ki_z, iz) - wp.cw_mul(c.kd_z, (wz - oz) * inv_dt))
        ox = wx
        oy = wy
        oz = wz

        # Mixer: desired wrench → rotor forces f = A⁻¹·[T, M] → rotor speed commands (1/k_eta folded in).
        c0 = lanes_rotor_command(mix[0, 0] * c.thrust + mix[0, 1] * mx + mix[0, 2] * my + mix[0, 3] * mz, veh.motor_max)
        c1 = lanes_rotor_command(mix[1, 0] * c.thrust + mix[1, 1] * mx + mix[1, 2] * my + mix[1, 3] * mz, veh.motor_max)
        c2 = lanes_rotor_command(mix[2, 0] * c.thrust + mix[2, 1] * mx + mix[2, 2] * my + mix[2, 3] * mz, veh.motor_max)
        c3 = lanes_rotor_command(mix[3, 0] * c.thrust + mix[3, 1] * mx + mix[3, 2] * my + mix[3, 3] * mz, veh.motor_max)
        # First-order motor lag: ω += (ω_des − ω)/τ_m · dt.
        m0 = m0 + (c0 - m0) * veh.dt_over_tau
        m1 = m1 + (c1 - m1) * veh.dt_over_tau
        m2 = m2 + (c2 - m2) * veh.dt_over_tau
        m3 = m3 + (c3 - m3) * veh.dt_over_tau

        # Forces of the actual (lagged) rotors: f_i = k_eta·ω_i²; thrust and torques through the rows of A.
        f0 = veh.k_eta * wp.cw_mul(m0, m0)
        f1 = veh.k_eta * wp.cw_mul(m1, m1)
        f2 = veh.k_eta * wp.cw_mul(m2, m2)
        f3 = veh.k_eta * wp.cw_mul(m3, m3)
        thrust = f0 + f1 + f2 + f3
        tx = tqx[0] * f0 + tqx[1] * f1 + tqx[2] * f2 + tqx[3] * f3
        ty = tqy[0] * f0 + tqy[1] * f1 + tqy[2] * f2 + tqy[3] * f3
        tz = tqz[0] * f0 + tqz[1] * f1 + tqz[2] * f2 + tqz[3] * f3

        # Body-frame drag F = −(Σω_i)·K⊙(Rᵀv), then the world acceleration a = R·F/m + g.
        vbx = wp.cw_mul(r00, vx) + wp.cw_mul(r10, vy) + wp.cw_mul(r20, vz)
        vby = wp.cw_mul(r01, vx) + wp.cw_mul(r11, vy) + wp.cw_mul(r21, vz)
        vbz = wp.cw_mul(r02, vx) + wp.cw_mul(r12, vy) + wp.cw_mul(r22, vz)
        msum = m0 + m1 + m2 + m3
        fbx = -wp.cw_mul(msum, wp.cw_mul(c.drag_x, vbx))
        fby = -wp.cw_mul(msum, wp.cw_mul(c.drag_y, vby))
        fbz = thrust - wp.cw_mul(msum, wp.cw_mul(c.drag_z, vbz))
        ax = wp.cw_mul(wp.cw_mul(r00, fbx) + wp.cw_mul(r01, fby) + wp.cw_mul(r02, fbz), c.inv_mass)
        ay = wp.cw_mul(wp.cw_mul(r10, fbx) + wp.cw_mul(r11, fby) + wp.cw_mul(r12, fbz), c.inv_mass)
        az = wp.cw_mul(wp.cw_mul(r20, fbx) + wp.cw_mul(r21, fby) + wp.cw_mul(r22, fbz), c.inv_mass) - gravity

        # Euler's equation with the gyroscopic term: J·ω̇ = τ − ω × (J·ω).
        hx = jx * wx
        hy = jy * wy
        hz = jz * wz
        wdx = (tx - (wp.cw_mul(wy, hz) - wp.cw_mul(wz, hy))) * veh.inv_inertia[0]
        wdy = (ty - (wp.cw_mul(wz, hx) - wp.cw_mul(wx, hz))) * veh.inv_inertia[1]
        wdz = (tz - (wp.cw_mul(wx, hy) - wp.cw_mul(wy, hx))) * veh.inv_inertia[2]

        # Semi-implicit Euler: velocities first, then positions and attitude with the new velocities.
        sx = px  # the start of the substep: frame contacts push out toward the side the body came from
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

        # Attitude: q ← normalise(q + dt/2 · q ⊗ (0, ω)), ω in the body frame. The error against the exact
        # exponential map is O((|ω|·dt)³) per substep, below float32 resolution at these rates.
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
        n = wp.cw_div(type(norm_sq)(1.0), lanes_sqrt(norm_sq))
        qw = wp.cw_mul(qw, n)
        qx = wp.cw_mul(qx, n)
        qy = wp.cw_mul(qy, n)
        qz = wp.cw_mul(qz, n)
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = lanes_rotation(qw, qx, qy, qz)

        # Gate frames, lane by lane (rare: only lanes whose broad phase found a frame within reach).
        if any_near != 0:
            for i in range(len(px)):
                if c.near[i] != 0:
                    rot = wp.mat33(r00[i], r01[i], r02[i], r10[i], r11[i], r12[i], r20[i], r21[i], r22[i])
                    p_new, v_new, hit = collide_frames(
                        veh,
                        frames,
                        c.near[i],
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

        # Ground plane z = 0: the lowest point of the box stays at or above it. Branch-free (lanes on the
        # ground are common): `resolve_contact` with the normal +z written out.
        ext_z = lanes_abs(r20) * half[0] + lanes_abs(r21) * half[1] + lanes_abs(r22) * half[2]
        for i in range(len(px)):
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

    b.px = px
    b.py = py
    b.pz = pz
    b.qw = qw
    b.qx = qx
    b.qy = qy
    b.qz = qz
    b.vx = vx
    b.vy = vy
    b.vz = vz
    b.wx = wx
    b.wy = wy
    b.wz = wz
    b.m0 = m0
    b.m1 = m1
    b.m2 = m2
    b.m3 = m3
    b.ix = ix
    b.iy = iy
    b.iz = iz
    b.ox = ox
    b.oy = oy
    b.oz = oz
    b.touched = touched
    return b


# ---------------------------------------------------------------------------------------------------------
# Kernels: gather the thread's environments into lanes, step them, scatter them back.
# ---------------------------------------------------------------------------------------------------------


@wp.kernel
def step_policy(veh: Vehicle, frames: Frames, inputs: EnvInputs, state: EnvState):
    """Advance environment tid by one policy step (`veh.decimation` physics substeps): the lane physics
    on one lane. Launch with dim = N.
    """
    tid = wp.tid()
    cmd, body = load_lane(veh, frames, inputs, state, tid, 0, LaneCommands1(), LaneBody1())
    body = lanes_policy_step(veh, frames, cmd, body)
    store_lane(state, tid, 0, body)


@wp.kernel
def step_policy_lanes(veh: Vehicle, frames: Frames, inputs: EnvInputs, state: EnvState):
    """Advance environments 8·tid … 8·tid+7 by one policy step; lanes past N repeat the last environment
    and are not stored. Launch with dim = ⌈N/8⌉.
    """
    tid = wp.tid()
    base = tid * CPU_LANES
    num_envs = state.pos.shape[0]
    cmd = LaneCommands8()
    body = LaneBody8()
    for i in range(CPU_LANES):
        cmd, body = load_lane(veh, frames, inputs, state, wp.min(base + i, num_envs - 1), i, cmd, body)
    body = lanes_policy_step(veh, frames, cmd, body)
    for i in range(CPU_LANES):
        if base + i < num_envs:
            store_lane(state, base + i, i, body)
