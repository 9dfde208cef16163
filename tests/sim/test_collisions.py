"""Contacts with gate frames and the ground; gate-frame coordinates."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from racelab.sim import QuadSim

from .helpers import action


def approach_gate(gate: int, *, offset_y: float, offset_z: float, speed: float, start: float = 1.5,
                  steps: int = 60, num_envs: int = 1):
    """A level drone `start` m in front of `gate` (on the +n side), flying along −n through the point
    (0, offset_y, offset_z) of the gate frame, motors at hover."""
    sim = QuadSim(num_envs=num_envs)
    track = sim.track
    n = track.normals[gate]
    y_axis = track.rotations[gate][:, 1]
    p0 = track.positions[gate] + start * n + offset_y * y_axis + np.array([0, 0, offset_z])
    sim.set_state(
        pos=torch.tensor(p0, dtype=torch.float32),
        lin_vel=torch.tensor(-speed * n, dtype=torch.float32),
        motor_speeds=torch.full((4,), sim.hover_motor_speed()),
    )
    xs, contacts = [], []
    for _ in range(steps):
        sim.step(action(sim))
        xs.append(float(sim.gate_frame_positions(gate)[0, 0]))
        contacts.append(int(sim.contact[0]))
    return sim, np.array(xs), np.array(contacts)


@pytest.mark.parametrize("speed", [3.0, 12.0])
def test_clean_pass_through_the_opening_has_no_contact(speed):
    sim, xs, contacts = approach_gate(0, offset_y=0.2, offset_z=-0.1, speed=speed)
    assert xs[0] > 0 and xs[-1] < -0.5  # crossed from the approach side to the far side
    assert contacts.sum() == 0 and int(sim.contact_count[0]) == 0


def test_pass_close_to_the_inner_edge_is_clean():
    # Body half width 0.065 m: centre 0.42 m off-axis leaves 1.5 cm to the side bar at 0.5 m.
    _, xs, contacts = approach_gate(0, offset_y=0.42, offset_z=0.0, speed=4.0)
    assert xs[-1] < -0.5 and contacts.sum() == 0


@pytest.mark.parametrize("speed", [2.0, 15.0])
def test_flying_into_the_top_bar_is_a_contact_and_does_not_tunnel(speed):
    sim, xs, contacts = approach_gate(0, offset_y=0.0, offset_z=0.6, speed=speed, steps=40)
    assert contacts.sum() > 0
    assert int(sim.contact_count[0]) == contacts.sum()
    # Stopped on the approach side of the 4 cm bar: x ≥ half depth + the body's half thickness along n.
    assert xs.min() >= 0.02 + 0.015 - 1e-4
    assert abs(float(sim.lin_vel[0] @ torch.tensor(sim.track.normals[0], dtype=torch.float32))) < 0.1


def test_an_edge_of_the_body_hitting_the_side_bar_face_stops_it():
    # Centre 0.45 m off-axis: the body's edge (half width 0.065 m) overlaps the side bar by 1.5 cm and
    # meets the bar's front face, so the response is along the normal, not sideways.
    sim, xs, contacts = approach_gate(0, offset_y=0.45, offset_z=0.0, speed=3.0)
    assert contacts.sum() > 0
    assert xs.min() >= 0.02 + 0.015 - 1e-4
    assert float(sim.gate_frame_positions(0)[0, 1]) == pytest.approx(0.45, abs=1e-2)


def test_a_body_inside_the_bar_plane_is_pushed_out_sideways():
    # Flying along the gate plane (x = 0) into the side bar from inside the opening.
    sim = QuadSim(num_envs=1)
    g = sim.track
    y_axis = torch.tensor(g.rotations[0][:, 1], dtype=torch.float32)
    p0 = torch.tensor(g.positions[0], dtype=torch.float32) + 0.3 * y_axis
    sim.set_state(pos=p0, lin_vel=2.0 * y_axis, motor_speeds=torch.full((4,), sim.hover_motor_speed()))
    for _ in range(20):
        sim.step(action(sim))
    local = sim.gate_frame_positions(0)[0]
    assert int(sim.contact_count[0]) > 0
    assert float(local[1]) == pytest.approx(0.5 - 0.065, abs=1e-3)  # resting against the inner edge


def test_ground_contact_rests_on_the_box():
    sim = QuadSim(num_envs=2)
    sim.set_state(pos=torch.tensor([6.0, 0.0, 0.5]), lin_vel=torch.tensor([2.0, 0.0, -1.0]))
    a = action(sim, thrust=-1.0)
    zs = []
    for _ in range(100):
        sim.step(a)
        zs.append(float(sim.pos[0, 2]))
    assert min(zs) >= 0.015 - 1e-6  # never below the half height of the body box
    assert float(sim.pos[0, 2]) == pytest.approx(0.015, abs=1e-6)
    assert abs(float(sim.lin_vel[0, 2])) < 1e-6
    assert abs(float(sim.lin_vel[0, 0])) < 1e-6  # friction stopped the slide
    assert int(sim.contact[0]) == 1 and int(sim.contact_count[0]) > 50


def test_tilted_body_touches_the_ground_with_its_corner():
    sim = QuadSim(num_envs=1)
    roll = 0.5
    q = torch.tensor([math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0])
    sim.set_state(pos=torch.tensor([6.0, 0.0, 0.03]), quat=q)
    sim.step(action(sim, thrust=-1.0))
    lowest = 0.065 * math.sin(roll) + 0.015 * math.cos(roll)
    assert float(sim.pos[0, 2]) == pytest.approx(lowest, rel=1e-4)
    assert int(sim.contact[0]) == 1


def test_a_drone_on_the_ground_before_takeoff_counts_contacts():
    sim = QuadSim(num_envs=1)
    sim.set_state(pos=torch.tensor([2.0, 5.0, 0.05]))
    for _ in range(20):
        sim.step(action(sim, thrust=-1.0))
    assert int(sim.contact_count[0]) > 0


def test_gate_frame_positions_match_the_track():
    sim = QuadSim(num_envs=3)
    pos = torch.tensor([[2.0, 4.5, 1.0], [0.0, 0.0, 1.0], [-1.5, 3.0, 2.0]])
    sim.set_state(pos=pos)
    ids = torch.tensor([0, 6, 1])
    local = sim.gate_frame_positions(ids)
    for i, g in enumerate(ids.tolist()):
        assert local[i].tolist() == pytest.approx(sim.track.to_gate_frame(g, pos[i].numpy()).tolist(), abs=1e-5)
    # Gate 0 faces −y: a point 1 m on the +y side is at gate-frame x = −1 (already passed).
    assert float(local[0, 0]) == pytest.approx(-1.0, abs=1e-4)
    assert sim.gate_frame_positions(0).shape == (3, 3)
