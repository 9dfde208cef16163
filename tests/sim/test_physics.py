"""Hand-worked physics of the vehicle model (REFERENCE §1–2)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from racelab.sim import QuadSim, VehicleParams
from racelab.sim.rotations import quat_to_matrix

from .helpers import OPEN_AIR, action, hovering

V = VehicleParams()


def test_hover_action_and_saturation_constants():
    assert V.hover_action() == pytest.approx(2 / 3.15 - 1)
    assert V.hover_action() == pytest.approx(-0.365, abs=1e-3)
    assert V.max_total_thrust() == pytest.approx(4 * 2.3e-8 * 2500**2)
    assert V.max_total_thrust() == pytest.approx(0.575)
    assert V.max_total_thrust() / (V.mass * V.gravity) == pytest.approx(2.08, abs=0.01)


def test_hover_holds_position():
    sim = hovering(1)
    a = action(sim)
    for _ in range(250):  # 5 s
        sim.step(a)
    assert torch.allclose(sim.pos[0], torch.tensor(OPEN_AIR), atol=1e-3)
    assert sim.lin_vel.abs().max() < 1e-3
    assert sim.motor_speeds[0] == pytest.approx(torch.full((4,), sim.hover_motor_speed()), rel=1e-4)
    assert int(sim.contact_count[0]) == 0


def test_free_fall_matches_semi_implicit_euler():
    sim = hovering(1, motor_speeds=torch.zeros(4), pos=(6.0, 0.0, 2.9))
    a = action(sim, thrust=-1.0)
    steps = 20
    for _ in range(steps):
        sim.step(a)
    n = steps * V.decimation
    dt = V.sim_dt
    # v_k = −g·k·dt, z_k = z0 − g·dt²·k(k+1)/2 (velocity updated before position).
    assert float(sim.lin_vel[0, 2]) == pytest.approx(-V.gravity * n * dt, rel=1e-5)
    assert float(sim.pos[0, 2]) == pytest.approx(2.9 - V.gravity * dt**2 * n * (n + 1) / 2, rel=1e-5)
    assert float(sim.motor_speeds.abs().max()) == 0.0
    assert sim.pos[0, :2].tolist() == pytest.approx([6.0, 0.0], abs=1e-6)


def test_motor_lag_is_first_order_with_tau_5ms():
    sim = hovering(1)
    w0 = sim.hover_motor_speed()
    a0 = 0.2  # more thrust, level attitude: every rotor gets the same constant command
    t_cmd = (a0 + 1) / 2 * V.mass * V.gravity * V.thrust_to_weight
    w_des = math.sqrt(t_cmd / 4 / V.k_eta)
    assert w_des < V.motor_speed_max
    sim.step(action(sim, thrust=a0))
    decay = (1 - V.sim_dt / V.motor_tau) ** V.decimation
    expected = w_des + (w0 - w_des) * decay
    assert sim.motor_speeds[0].tolist() == pytest.approx([expected] * 4, rel=1e-5)
    # One physics substep at a time: the gap to the command shrinks by dt/τ_m = 0.4 each substep.
    single = QuadSim(num_envs=1, params=VehicleParams(decimation=1))
    single.set_state(pos=torch.tensor(OPEN_AIR), motor_speeds=torch.full((4,), w0))
    for k in range(1, 4):
        single.step(action(single, thrust=a0))
        gap = float(single.motor_speeds[0, 0]) - w_des
        assert gap == pytest.approx((w0 - w_des) * 0.6**k, rel=1e-4)


def test_total_thrust_saturates_at_four_k_eta_2500_squared():
    sim = hovering(1, motor_speeds=torch.full((4,), V.motor_speed_max))
    sim.step(action(sim, thrust=1.0))
    assert sim.motor_speeds[0].tolist() == pytest.approx([V.motor_speed_max] * 4)
    # Level climb from rest: a_z = 0.575 N / m − g, less a little body-z drag as v_z grows.
    az = V.max_total_thrust() / V.mass - V.gravity
    assert float(sim.lin_vel[0, 2]) == pytest.approx(az * V.policy_dt, rel=5e-3)
    assert float(sim.lin_vel[0, 2]) < az * V.policy_dt


def test_drag_opposes_velocity_with_the_reference_magnitude():
    v0 = torch.tensor([3.0, -2.0, 0.0])
    sim = hovering(1, lin_vel=v0)
    sim.step(action(sim))
    dv = sim.lin_vel[0] - v0
    assert float(dv[0]) < 0 < float(dv[1])
    # F = −(Σω)·K⊙v (level: body = world axes); over one policy step.
    sum_w = 4 * sim.hover_motor_speed()
    expected = -sum_w * torch.tensor(V.drag_coef[:2]) * v0[:2] / V.mass * V.policy_dt
    assert dv[:2].tolist() == pytest.approx(expected.tolist(), rel=2e-2)


def test_mixer_inverse_and_symmetry():
    a = V.mixer()
    assert np.allclose(a @ np.linalg.inv(a), np.eye(4))
    r = 0.043 * math.sqrt(2) / 2
    assert np.allclose(a[1], [r, -r, -r, r]) and np.allclose(a[2], [-r, -r, r, r])
    assert np.allclose(a[3], V.k_m / V.k_eta * np.array([1, -1, 1, -1]))
    inv = np.linalg.inv(a)
    f = inv @ np.array([0.3, 0.0, 0.0, 0.0])
    assert np.allclose(f, 0.075)  # pure thrust: equal rotor forces
    f_roll = inv @ np.array([0.3, 1e-4, 0.0, 0.0])
    assert f_roll[0] == pytest.approx(f_roll[3]) and f_roll[1] == pytest.approx(f_roll[2])
    assert f_roll[0] > 0.075 > f_roll[1]  # +Mx lifts the rotors at +y
    f_yaw = inv @ np.array([0.3, 0.0, 0.0, 1e-5])
    assert f_yaw[0] == pytest.approx(f_yaw[2]) and f_yaw[1] == pytest.approx(f_yaw[3])
    assert f_yaw[0] > 0.075 > f_yaw[1]  # +Mz speeds up the s = +1 rotors
    assert f_yaw.sum() == pytest.approx(0.3)


@pytest.mark.parametrize(
    ("axis", "command", "max_rate_deg"),
    [(0, 0.5, 100.0), (1, -0.5, 100.0), (2, 0.5, 200.0)],
    ids=["roll", "pitch", "yaw"],
)
def test_rate_step_response(axis, command, max_rate_deg):
    sim = hovering(1)
    cmd = [0.0, 0.0, 0.0]
    cmd[axis] = command
    a = action(sim, 0.0, *cmd)  # a little above hover so the rotors have room both ways
    target = math.radians(max_rate_deg) * command
    rates = []
    for _ in range(25):  # 0.5 s
        sim.step(a)
        rates.append(sim.ang_vel[0].clone())
    rates = torch.stack(rates)
    # Right sign from the first policy step, settled within 2 % after 0.2 s, no big overshoot.
    assert math.copysign(1, float(rates[0, axis])) == math.copysign(1, target)
    assert rates[10:, axis].sub(target).abs().max() < 0.02 * abs(target)
    assert rates[:, axis].abs().max() < 1.25 * abs(target)
    others = [i for i in range(3) if i != axis]
    assert rates[:, others].abs().max() < 0.02 * abs(target)
    # The attitude turned about the commanded body axis: R's columns show the sign.
    rot = quat_to_matrix(sim.quat)[0]
    if axis == 0:  # positive roll tips body y up
        assert math.copysign(1, float(rot[2, 1])) == math.copysign(1, target)
    elif axis == 1:  # positive pitch tips body x down
        assert math.copysign(1, -float(rot[2, 0])) == math.copysign(1, target)
    else:  # positive yaw turns body x toward world +y
        assert math.copysign(1, float(rot[1, 0])) == math.copysign(1, target)


def test_rate_pid_integral_removes_steady_state_error_with_a_disturbance():
    """A yaw-rate command against the rotor drag torque settles on target thanks to Ki."""
    sim = hovering(1)
    a = action(sim, 0.0, 0.0, 0.0, 0.25)
    for _ in range(100):
        sim.step(a)
    assert float(sim.ang_vel[0, 2]) == pytest.approx(math.radians(50.0), rel=1e-2)


def test_set_state_resets_the_controller():
    sim = hovering(2)
    spin = action(sim, 0.0, 0.5, 0.0, 0.0)
    for _ in range(10):
        sim.step(spin)
    assert sim._rate_integral.abs().sum() > 0
    sim.set_state([0], pos=torch.tensor(OPEN_AIR), quat=torch.tensor([1.0, 0, 0, 0]),
                  ang_vel=torch.zeros(3), lin_vel=torch.zeros(3))
    assert float(sim._rate_integral[0].abs().sum()) == 0.0
    assert float(sim._rate_integral[1].abs().sum()) > 0.0
    assert torch.equal(sim._prev_rate[0], sim.ang_vel[0])
    fresh = hovering(1)
    fresh.set_state(motor_speeds=sim.motor_speeds[0])
    a = action(sim)
    sim.step(a)
    fresh.step(a[:1])
    assert torch.equal(sim.pos[0], fresh.pos[0]) and torch.equal(sim.ang_vel[0], fresh.ang_vel[0])


def test_environments_are_independent():
    torch.manual_seed(3)
    n = 6
    sim = hovering(n)
    actions = [torch.rand(n, 4) * 2 - 1 for _ in range(40)]
    for a in actions:
        a[:, 0] = a[:, 0] * 0.3
        sim.step(a)
    alone = hovering(1)
    for a in actions:
        alone.step(a[4:5])
    assert torch.equal(sim.pos[4], alone.pos[0])
    assert torch.equal(sim.quat[4], alone.quat[0])
    assert torch.equal(sim.motor_speeds[4], alone.motor_speeds[0])


def test_same_inputs_same_result():
    def run() -> torch.Tensor:
        g = torch.Generator().manual_seed(11)
        sim = hovering(16)
        for _ in range(30):
            a = torch.rand(16, 4, generator=g) * 2 - 1
            sim.step(a)
        return torch.cat([sim.pos, sim.quat, sim.lin_vel, sim.ang_vel, sim.motor_speeds], dim=1)

    assert torch.equal(run(), run())


def test_actions_are_clamped():
    sim = hovering(2)
    a = action(sim, 0.0, 0.3, 0.0, 0.0)
    big = a.clone()
    big[:, 1] = 0.3
    big[1] = torch.tensor([5.0, 0.3, -7.0, 9.0]).clamp(-1, 1)
    sim.step(torch.stack([a[0], torch.tensor([5.0, 0.3, -7.0, 9.0])]))
    ref = hovering(2)
    ref.step(torch.stack([a[0], big[1]]))
    assert torch.equal(sim.pos, ref.pos) and torch.equal(sim.ang_vel, ref.ang_vel)


def test_bad_arguments_are_rejected():
    with pytest.raises(ValueError, match="num_envs"):
        QuadSim(num_envs=0)
    sim = hovering(2)
    with pytest.raises(ValueError, match="shape"):
        sim.step(torch.zeros(3, 4))
    with pytest.raises(ValueError, match="env_ids"):
        sim.set_state([5], pos=torch.zeros(3))
    with pytest.raises(ValueError, match="columns"):
        sim.set_state(pos=torch.zeros(2))


def test_per_env_parameters_take_effect():
    sim = hovering(2)
    sim.params.thrust_to_weight[1] = 3.15 * 1.05
    sim.step(action(sim))
    assert abs(float(sim.lin_vel[0, 2])) < 1e-4
    assert float(sim.lin_vel[1, 2]) > 1e-3


def test_a_payload_keeps_the_motors_and_lowers_thrust_to_weight():
    """Mass × s with the motors unchanged: the nominal hover command now gives a = g/s − g; the hover
    command becomes 2s/T_W − 1; full throttle saturates the motors at the same 2500 rad/s (0.575 N) and
    accelerates the heavier drone less.
    """
    scale = torch.tensor([1.0, 1.05, 0.95])
    sim = hovering(3)
    sim.params.inv_mass.copy_(1.0 / (V.mass * scale))
    assert torch.allclose(sim.params.mass, V.mass * scale)
    sim.step(action(sim))
    expected = V.gravity * (1.0 / scale - 1.0) * V.policy_dt  # Δv_z over one step, thrust ≈ m_nominal·g
    # Drag on the 1 cm/s this builds up takes about 0.25 % of it.
    assert sim.lin_vel[:, 2].tolist() == pytest.approx(expected.tolist(), rel=4e-3, abs=1e-6)
    assert sim.motor_speeds[1].tolist() == pytest.approx(sim.motor_speeds[0].tolist())  # same command, same rotors

    heavy = hovering(1)
    heavy.set_state(motor_speeds=torch.full((4,), heavy.hover_motor_speed() * math.sqrt(1.05)))
    heavy.params.inv_mass.fill_(1.0 / (V.mass * 1.05))
    held = action(heavy, thrust=2 * 1.05 / V.thrust_to_weight - 1)
    for _ in range(250):  # 5 s
        heavy.step(held)
    assert torch.allclose(heavy.pos[0], torch.tensor(OPEN_AIR), atol=1e-3)

    full = hovering(2)
    full.params.inv_mass[1] = 1.0 / (V.mass * 1.05)
    for _ in range(10):
        full.step(action(full, thrust=1.0))
    assert torch.allclose(full.motor_speeds, torch.full((2, 4), V.motor_speed_max))
    assert float(full.lin_vel[1, 2]) < float(full.lin_vel[0, 2]) - 0.05
