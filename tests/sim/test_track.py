"""Track files: geometry of every shipped track and errors for bad files."""

from __future__ import annotations

import math

import numpy as np
import pytest

from racelab.sim import TrackError, available_tracks, load_track

SHIPPED = {"powerloop": 7, "complex": 6, "lemniscate": 6}


def test_shipped_tracks_are_available():
    assert set(SHIPPED) <= set(available_tracks())


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_normals_and_corners(name):
    track = load_track(name)
    assert track.num_gates == SHIPPED[name]
    for g in range(track.num_gates):
        psi = track.yaws[g]
        n = track.normals[g]
        assert np.allclose(n, [math.cos(psi), math.sin(psi), 0.0])
        assert np.allclose(track.rotations[g] @ track.rotations[g].T, np.eye(3))
        c = track.corners[g]
        # All four corners lie in the gate plane, 0.5·√2 from the centre, on a 1 m square.
        assert np.allclose((c - track.positions[g]) @ n, 0.0)
        assert np.allclose(np.linalg.norm(c - track.positions[g], axis=1), math.sqrt(0.5))
        assert np.allclose(np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1), 1.0)
        # Corner order: (+y, +z), (−y, +z), (−y, −z), (+y, −z) in the gate frame.
        local = track.to_gate_frame(g, c)
        assert np.allclose(local, [[0, 0.5, 0.5], [0, -0.5, 0.5], [0, -0.5, -0.5], [0, 0.5, -0.5]])


def test_powerloop_values_from_the_reference():
    t = load_track("powerloop")
    assert np.allclose(t.positions[0], [2.0, 3.5, 0.75])
    assert np.allclose(t.normals[0], [0.0, -1.0, 0.0], atol=1e-4)
    # Gates 2 and 3 are both passed toward −y (normal +y); gate 6 is gate 3's frame the other way.
    assert np.allclose(t.normals[2], [0, 1, 0], atol=1e-4) and np.allclose(t.normals[3], [0, 1, 0], atol=1e-4)
    assert np.allclose(t.normals[6], [0, -1, 0], atol=1e-4)
    assert np.allclose(t.corners[0][0], [2.0 + 0.5, 3.5, 1.25], atol=1e-4)  # local +y = world +x at ψ = −π/2
    assert t.frame_ids.tolist() == [0, 1, 2, 3, 4, 5]
    assert load_track("lemniscate").frame_ids.tolist() == [0, 1, 2, 3, 5]
    assert load_track("complex").frame_ids.tolist() == [0, 1, 2, 3, 4, 5]


def test_the_point_mass_bound_is_a_property_of_the_track():
    assert load_track("powerloop").point_mass_bound_s == 12.2
    assert load_track("complex").point_mass_bound_s is None and load_track("lemniscate").point_mass_bound_s is None


def test_user_track_from_a_file(tmp_path, monkeypatch):
    f = tmp_path / "oval.yaml"
    f.write_text("gates:\n  - {x: 0, y: 0, z: 1, yaw: 0}\n  - {x: 5, y: 0, z: 1, yaw: 3.14159}\n")
    assert load_track(f).name == "oval" and load_track(f).point_mass_bound_s is None
    f.write_text(f.read_text() + "point_mass_bound_s: 3.5\n")
    assert load_track(f).point_mass_bound_s == 3.5
    monkeypatch.setenv("RACELAB_TRACKS", str(tmp_path))
    assert "oval" in available_tracks()
    assert load_track("oval").num_gates == 2


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("gates:\n  - {x: 0, y: 0, z: 1}\n  - {x: 1, y: 0, z: 1, yaw: 0}\n", r"gates\.0\.yaw: Field required"),
        ("gates:\n  - {x: 0, y: 0, z: -1, yaw: 0}\n  - {x: 1, y: 0, z: 1, yaw: 0}\n", r"gates\.0\.z"),
        ("gates:\n  - {x: 0, y: 0, z: 1, yaw: 0, roll: 1}\n  - {x: 1, y: 0, z: 1, yaw: 0}\n", r"gates\.0\.roll"),
        ("gates:\n  - {x: 0, y: 0, z: 1, yaw: 0}\n", r"gates: List should have at least 2"),
        ("gates: [\n", "not valid YAML"),
        ("- 1\n- 2\n", "expected a mapping"),
        ("gate: {opening: -1}\ngates:\n  - {x: 0, y: 0, z: 1, yaw: 0}\n  - {x: 1, y: 0, z: 1, yaw: 0}\n",
         r"gate\.opening"),
        ("point_mass_bound_s: 0\ngates:\n  - {x: 0, y: 0, z: 1, yaw: 0}\n  - {x: 1, y: 0, z: 1, yaw: 0}\n",
         r"point_mass_bound_s: Input should be greater than 0"),
    ],
)
def test_bad_track_files_name_the_file_and_the_key(tmp_path, text, message):
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    with pytest.raises(TrackError, match=message) as info:
        load_track(f)
    assert str(f) in str(info.value)


def test_unknown_track_lists_the_available_ones():
    with pytest.raises(TrackError, match="unknown track 'nowhere'.*powerloop"):
        load_track("nowhere")
    with pytest.raises(TrackError, match="does not exist"):
        load_track("missing/file.yaml")
