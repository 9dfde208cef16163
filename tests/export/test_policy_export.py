"""`platform export`: the policy folder of a recipe's last stage, its ONNX policy and lineage, and
`platform eval` of the folder and of its policy.onnx."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from racelab.report.policy_folder import export_policy_folder
from racelab.runs import RunStore
from racelab.train import onnx_policy
from racelab.train.onnx_policy import OnnxMismatch, check_parity, export_onnx

from .conftest import ROOT, cli

FILES = {"policy.pt", "policy.onnx", "config.yaml", "train.json", "lineage.json", "eval.json", "eval-flying.npz",
         "eval-race.npz", "metrics-summary.csv.gz", "training-curve.png"}
FLYING_POLICY = ROOT / "experiments" / "policies" / "powerloop-obsnorm"  # flies three laps (observation normaliser)


@pytest.fixture(scope="module")
def folder(trained_recipe, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("export") / "policy"
    result = cli("export", str(trained_recipe.folder), "--to", str(out), "--protocols", "flying,race,robust,payload",
                 "--robust-envs", "32")
    assert result.exit_code == 0, result.output
    return out


def _json_line(output: str) -> dict:
    return json.loads(next(line for line in reversed(output.splitlines()) if line.startswith("{")))


def test_export_of_the_last_stage_writes_every_file_and_stays_small(folder, trained_recipe):
    assert {p.name for p in folder.iterdir()} == FILES
    assert (folder / "policy.pt").read_bytes() == (trained_recipe.folder / "2-polish" / "policy.pt").read_bytes()
    assert (folder / "config.yaml").read_text() == (trained_recipe.folder / "2-polish" / "config.yaml").read_text()
    assert all(p.stat().st_size < 150 * 1024 for p in folder.iterdir())
    assert all(p.stat().st_size < 100 * 1024 for p in folder.glob("*.npz"))
    assert (folder / "training-curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    evaluation = json.loads((folder / "eval.json").read_text())
    assert list(evaluation) == ["flying", "race", "robust", "payload"]
    for randomized in ("robust", "payload"):  # --robust-envs is both randomised protocols' size
        assert evaluation[randomized]["num_envs"] == 32 and evaluation[randomized]["randomized_dynamics"]
        assert evaluation[randomized]["trajectories"] is None
    assert evaluation["flying"]["policy"] == "policy.pt" and evaluation["flying"]["trajectories"] == "eval-flying.npz"
    assert evaluation["robust"]["trajectories"] is None
    text = (folder / "eval.json").read_text()
    assert str(trained_recipe.folder.parent) not in text and str(folder) not in text
    assert not any(isinstance(v, str) and v.startswith("/") for r in evaluation.values() for v in r.values())
    assert not (folder.parent / f".{folder.name}.export").exists() and len(list(folder.parent.iterdir())) == 1


def test_lineage_lists_the_stages_in_order_with_their_parents(folder, trained_recipe):
    lineage = json.loads((folder / "lineage.json").read_text())
    store = RunStore(trained_recipe.db)
    explore, polish = lineage["stages"]
    assert [s["run_id"] for s in lineage["stages"]] == trained_recipe.ids
    assert [s["stage"] for s in lineage["stages"]] == ["explore", "polish"]
    assert lineage["run_id"] == polish["run_id"] and lineage["root_id"] == explore["run_id"]
    assert explore["parent_id"] is None and polish["parent_id"] == explore["run_id"] == polish["root_id"]
    assert [(s["start_iteration"], s["end_iteration"]) for s in lineage["stages"]] == [(0, 3), (3, 5)]
    assert polish["transition"]["learning_rate"] == 5e-5 and polish["transition"]["action_std_scale"] == 0.5
    for stage in lineage["stages"]:
        run = store.get(stage["run_id"])
        assert stage["uid"] == run.uid and stage["status"] == "succeeded" and stage["git_commit"] == run.git_commit
        assert stage["device"] == "cpu" and stage["device_name"] == "cpu" and stage["num_envs"] == 16
        assert stage["wall_s"] > 0 and stage["created_at"] and stage["finished_at"]
        assert stage["three_lap_time_s"] == run.three_lap_time_s and stage["evaluation"]["protocol"] == "flying"
    assert [s["env_steps"] for s in lineage["stages"]] == [3 * 8 * 16, 2 * 8 * 16]
    assert lineage["export"]["onnx_parity"]["observations"] == 1000
    assert lineage["export"]["onnx_parity"]["max_scaled_diff"] <= 1e-5


def test_the_metrics_summary_holds_the_whole_recipe(folder):
    from racelab.report.metrics_summary import COLUMNS
    from racelab.run_layout import read_metrics

    summary = read_metrics(folder / "metrics-summary.csv.gz")
    assert summary["iteration"].tolist() == [0, 1, 2, 3, 4] and tuple(summary.columns) == COLUMNS
    assert summary["learning_rate"][3] == pytest.approx(5e-5)  # the polish stage's fixed rate


def test_export_by_run_id_matches_the_folders(trained_recipe, tmp_path, folder):
    out = tmp_path / "by-id"
    result = cli("export", str(trained_recipe.ids[-1]), "--db", trained_recipe.db, "--to", str(out),
                 "--protocols", "flying")
    assert result.exit_code == 0, result.output
    ours, theirs = (json.loads((p / "lineage.json").read_text()) for p in (out, folder))
    assert ours["stages"] == theirs["stages"]
    assert list(json.loads((out / "eval.json").read_text())) == ["flying"]
    again = cli("export", str(trained_recipe.ids[-1]), "--db", trained_recipe.db, "--to", str(out))
    assert again.exit_code != 0 and "not empty" in again.output


def test_platform_eval_of_the_folder_and_of_its_onnx_agree(folder, tmp_path):
    runs = {}
    for name, target in (("pt", folder), ("onnx", folder / "policy.onnx")):
        result = cli("eval", str(target), "--json", "--trajectories", str(tmp_path / f"{name}.npz"))
        assert result.exit_code == 0, result.output
        runs[name] = _json_line(result.stdout)
    assert runs["onnx"]["policy"].endswith("policy.onnx") and runs["pt"]["policy"].endswith("policy.pt")
    for key in ("three_lap_time_s", "race_time_s", "success_rate", "gates_passed_mean", "steps", "death_rate"):
        assert runs["pt"][key] == runs["onnx"][key], key
    a, b = np.load(tmp_path / "pt.npz"), np.load(tmp_path / "onnx.npz")
    np.testing.assert_allclose(a["positions"], b["positions"], atol=1e-4)


def test_an_onnx_policy_flies_the_same_laps_as_its_torchscript(tmp_path):
    for name in ("policy.pt", "config.yaml"):
        shutil.copy2(FLYING_POLICY / name, tmp_path / name)
    export_onnx(tmp_path / "policy.pt", tmp_path / "policy.onnx")
    record = check_parity(tmp_path / "policy.pt", tmp_path / "policy.onnx")
    assert record["observations"] == 1000 and record["max_scaled_diff"] <= 1e-5
    assert record["max_abs_diff_applied"] <= 1e-5 and record["max_abs_action"] > 1  # raw outputs beyond ±1 too
    runs = {}
    for name, target in (("pt", tmp_path), ("onnx", tmp_path / "policy.onnx")):  # the folder flies its policy.pt
        result = cli("eval", str(target), "--json", "--trajectories", str(tmp_path / f"{name}.npz"))
        assert result.exit_code == 0, result.output
        runs[name] = _json_line(result.stdout)
    pt, ox = runs["pt"], runs["onnx"]
    assert pt["policy"].endswith("policy.pt") and ox["policy"].endswith("policy.onnx")
    assert pt["three_lap_time_s"] is not None and pt["success_rate"] == 1.0
    for key in ("three_lap_time_s", "race_time_s", "steps", "lap_times_s", "split_times_s"):
        assert ox[key] == pt[key], key


def _perturbed_copy(policy: Path, out: Path, delta: float) -> Path:
    module = torch.jit.load(str(policy))
    with torch.no_grad():
        module.state_dict()["mlp.4.bias"][0] += delta  # the first action's output moves by delta everywhere
    module.save(str(out))
    return out


def test_the_parity_check_fails_for_a_model_that_differs(tmp_path):
    policy = FLYING_POLICY / "policy.pt"
    other = _perturbed_copy(policy, tmp_path / "other.pt", 1e-4)
    export_onnx(other, tmp_path / "other.onnx")
    with pytest.raises(OnnxMismatch, match="max"):
        check_parity(policy, tmp_path / "other.onnx")
    close = _perturbed_copy(policy, tmp_path / "close.pt", 2e-6)  # within 1e-5
    export_onnx(close, tmp_path / "close.onnx")
    assert check_parity(policy, tmp_path / "close.onnx")["max_abs_diff_applied"] < 1e-5


def test_export_writes_no_folder_when_the_onnx_differs(trained_recipe, tmp_path, monkeypatch):
    real = onnx_policy.export_onnx

    def wrong(policy, out):
        return real(_perturbed_copy(Path(policy), Path(out).with_name("wrong.pt"), 1e-3), out)

    monkeypatch.setattr(onnx_policy, "export_onnx", wrong)
    out = tmp_path / "policy"
    with pytest.raises(OnnxMismatch):
        export_policy_folder(trained_recipe.folder, out, protocols=("flying",), log=lambda _: None)
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_a_training_folder_moved_without_its_store_exports_from_its_files(trained_recipe, tmp_path):
    moved = tmp_path / "moved"
    shutil.copytree(trained_recipe.folder, moved)
    record = json.loads((moved / "recipe.json").read_text())
    record["db"] = f"sqlite:///{tmp_path / 'elsewhere' / 'racelab.db'}"  # a store of another machine
    (moved / "recipe.json").write_text(json.dumps(record))
    (moved / "2-polish" / "train.json").write_text(
        (moved / "2-polish" / "train.json").read_text().replace('"num_envs": 16', '"num_envs": 17'))
    out = tmp_path / "policy"
    summary = export_policy_folder(moved, out, protocols=("flying",), log=lambda _: None)
    assert summary["stages"] == 2 and not (tmp_path / "elsewhere").exists()
    lineage = json.loads((out / "lineage.json").read_text())
    assert [s["run_id"] for s in lineage["stages"]] == trained_recipe.ids
    assert [s["stage"] for s in lineage["stages"]] == ["explore", "polish"]
    assert [s["env_steps"] for s in lineage["stages"]] == [3 * 8 * 16, 2 * 8 * 16]
    assert [s["num_envs"] for s in lineage["stages"]] == [16, 17]  # the moved folder's files, not the originals
