"""What a new user meets: commands that fail fast in one line, leave nothing behind, help that fits 80
columns, and `platform eval` writing beside, never into, the policy it was given.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import click
import numpy as np
import pytest
import torch
import typer
import yaml
from typer.testing import CliRunner

from racelab.cli import app

REPO = Path(__file__).resolve().parents[1]
RACING = REPO / "experiments" / "racing.yaml"
no_cuda = pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")


def invoke(*args: str, **env: str):
    return CliRunner().invoke(app, list(args), env=env or None)


def one_error_line(out) -> str:
    lines = [line for line in out.output.splitlines() if line.strip()]
    assert out.exit_code == 2, out.output
    assert len(lines) == 1 and lines[0].startswith("error: "), out.output
    assert "Traceback" not in out.output
    return lines[0]


@no_cuda
@pytest.mark.parametrize("command", [["search", "--study", "reward_weights", "--preset", "quick"],
                                     ["report", "ablations"]])
def test_cuda_without_cuda_is_refused_up_front(tmp_path, command):
    db = f"sqlite:///{tmp_path / 'db.sqlite'}"
    line = one_error_line(invoke(*command, "--device", "cuda", "--db", db))
    assert "--device" in line and "no CUDA device" in line
    assert not (tmp_path / "db.sqlite").exists()  # refused before the store was opened


def test_an_unknown_device_name_is_refused(tmp_path):
    line = one_error_line(invoke("search", "--study", "reward_weights", "--device", "tpu",
                                 "--db", f"sqlite:///{tmp_path / 'db.sqlite'}"))
    assert "'tpu' is not a device" in line


def test_an_unknown_track_is_one_line_and_leaves_no_run_directory(tmp_path):
    folder = tmp_path / "run"
    line = one_error_line(invoke("train", "--config", str(RACING), "--set", "env.track=nope", "--run-dir",
                                 str(folder), "--db", f"sqlite:///{tmp_path / 'db.sqlite'}"))
    assert "env.track" in line and "unknown track 'nope'" in line and "powerloop" in line
    assert not folder.exists()


def test_a_malformed_track_file_is_one_line_naming_the_file(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: bad\ngates: [1, 2\n")
    folder = tmp_path / "run"
    line = one_error_line(invoke("train", "--config", str(RACING), "--set", f"env.track={bad}", "--run-dir",
                                 str(folder), "--db", f"sqlite:///{tmp_path / 'db.sqlite'}"))
    assert f"env.track: {bad}: not valid YAML" in line and "line 3" in line
    assert not folder.exists()
    # A valid YAML file with a bad key: the key is named.
    bad.write_text(yaml.safe_dump({"name": "bad", "gates": [{"x": 0, "y": 0, "z": -1, "yaw": 0}] * 2}))
    line = one_error_line(invoke("train", "--config", str(RACING), "--set", f"env.track={bad}", "--run-dir",
                                 str(folder), "--db", f"sqlite:///{tmp_path / 'db.sqlite'}"))
    assert "gates.0.z" in line and not folder.exists()


def test_a_search_on_a_bad_track_queues_nothing(tmp_path):
    (tmp_path / "badtrack.yaml").write_text(yaml.safe_dump({
        "name": "badtrack", "base": str(RACING), "space": {"env.reward.scales.gate": {"low": 1.0, "high": 2.0}},
        "presets": {"quick": {"overrides": {"env.track": "nope"}}}}))
    db = tmp_path / "db.sqlite"
    line = one_error_line(invoke("search", "--study", "badtrack", "--preset", "quick", "--db", f"sqlite:///{db}",
                                 RACELAB_STUDIES=str(tmp_path)))
    assert "env.track" in line and "unknown track 'nope'" in line


def test_an_unknown_set_key_is_blamed_on_the_option(tmp_path):
    line = one_error_line(invoke("train", "--config", str(RACING), "--set", "env.reward.scales.gat=1", "--run-dir",
                                 str(tmp_path / "run"), "--db", f"sqlite:///{tmp_path / 'db.sqlite'}"))
    assert line.startswith("error: --set") and "env.reward.scales.gate" in line


def _commands(group: click.Group, prefix: str = ""):
    for name, cmd in group.commands.items():
        yield f"{prefix}{name}", cmd
        if isinstance(cmd, click.Group):
            yield from _commands(cmd, f"{prefix}{name} ")


def test_every_command_has_a_short_first_help_line_and_help_fits_80_columns():
    root = typer.main.get_command(app)
    for name, cmd in _commands(root):
        first = (cmd.help or "").strip().split("\n\n")[0]
        assert "\n" not in first and len(first) <= 60, f"{name}: {first!r}"
    for args in [[], *([*n.split(), "--help"] for n, _ in _commands(root)), ["--help"]]:
        out = invoke(*args, COLUMNS="80")
        assert all(len(line) <= 80 for line in out.output.splitlines()), (args, out.output)
        assert "REFERENCE" not in out.output and "--no-no-" not in out.output
    # A paragraph of a docstring is one paragraph of the help, wrapped by the terminal, not by the source.
    assert "go to --out, never into the policy's folder" in invoke("eval", "--help", COLUMNS="200").output
    search_help = invoke("search", "--help", COLUMNS="200").output
    assert "--worker" in search_help and "--no-worker" in search_help and "quick, full" in search_help


def test_eval_writes_to_its_output_folder_not_into_the_policy_folder(tmp_path):
    policy = tmp_path / "policy"
    policy.mkdir()
    for name in ("policy.pt", "config.yaml"):
        shutil.copy2(REPO / "experiments" / "policies" / "powerloop" / name, policy / name)
    before = {p.name: p.stat().st_mtime_ns for p in policy.iterdir()}
    out = invoke("eval", str(policy), "--plot", RACELAB_WORKSPACE=str(tmp_path / "ws"))
    assert out.exit_code == 0, out.output
    assert {p.name: p.stat().st_mtime_ns for p in policy.iterdir()} == before  # untouched
    folder = tmp_path / "ws" / "eval" / "policy-flying"
    assert f"written to {folder}" in out.output
    assert {p.name for p in folder.iterdir()} == {"eval-flying.npz", "eval-flying.json", "flight-flying.png"}
    assert (folder / "flight-flying.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    data = np.load(folder / "eval-flying.npz")
    assert str(data["track"]) == "powerloop" and data["positions"].shape[-1] == 3


def test_lap_marks_are_the_passes_of_gate_zero():
    from racelab.report.flight_plot import lap_marks

    steps = np.array([10, 20, 30, 40, 50, 60, 70, -1, -1, -1])  # 3 gates: passes 1, 4, 7 happened
    assert lap_marks(steps, 3, 0.02) == [(10, None), (40, pytest.approx(0.6)), (70, pytest.approx(0.6))]


def test_eval_of_a_missing_policy_is_one_line_and_writes_nothing(tmp_path):
    line = one_error_line(invoke("eval", str(tmp_path / "nope"), RACELAB_WORKSPACE=str(tmp_path / "ws")))
    assert "nope does not exist" in line and not (tmp_path / "ws").exists()


@pytest.mark.slow
def test_no_warp_cuda_driver_warning_on_a_cpu_run():
    import subprocess
    import sys

    code = ("import sys; from racelab.sim.quadsim import _init_warp; _init_warp('cpu'); "
            "sys.stderr.write('still writes to stderr\\n')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "Could not find or load the NVIDIA CUDA driver" not in out.stderr + out.stdout
    assert "still writes to stderr" in out.stderr


def test_eval_by_the_payload_protocol_reports_margins_per_gate(tmp_path):
    out = invoke("eval", str(REPO / "experiments" / "policies" / "powerloop"), "--protocol", "payload", "--envs", "2",
                 "--json", "--out", str(tmp_path / "payload"))
    assert out.exit_code == 0, out.output
    result = json.loads(out.stdout.splitlines()[0])
    assert result["protocol"] == "payload" and result["randomized_dynamics"] and result["num_envs"] == 2
    assert len(result["approach_margin_m"]) == 7
    assert json.loads((tmp_path / "payload" / "eval-payload.json").read_text()) == result
