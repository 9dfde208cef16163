"""Reports built from recorded (real, tiny) runs, opened in a real headless browser when one is installed."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

from racelab.report.build import build_ablation_report, build_study_report
from racelab.runs import RunStore
from racelab.search.ablation_study import ablation_variants
from racelab.search.ablations import ablation_runs

#: Every test here starts processes: run processes of an embedded worker, and the reward-check process.
pytestmark = pytest.mark.slow

TINY = {"env.num_envs": 4, "ppo.num_steps_per_env": 4, "ppo.num_mini_batches": 1, "train.iterations": 2,
        "train.save_interval": 1}


def chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")


def open_in_browser(path, tmp_path) -> str:
    """Load the file headless; returns the rendered DOM. Fails when the browser reports a page error."""
    exe = chromium()
    if exe is None:
        pytest.skip("no Chromium installed (Debian package chromium)")
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             f"--user-data-dir={tmp_path / 'chrome'}", "--enable-logging=stderr", "--v=0"]
    shot = tmp_path / "shot.png"
    out = subprocess.run([exe, *flags, f"--screenshot={shot}", "--window-size=1200,2000", path.resolve().as_uri()],
                         capture_output=True, text=True, timeout=120)
    assert shot.is_file() and shot.stat().st_size > 10_000, out.stderr[-2000:]
    assert "Uncaught" not in out.stderr and "ERR_FILE_NOT_FOUND" not in out.stderr
    dom = subprocess.run([exe, *flags, "--dump-dom", path.resolve().as_uri()], capture_output=True, text=True,
                         timeout=120)
    return dom.stdout


def test_ablation_report_from_recorded_runs(tmp_path):
    store = RunStore(f"sqlite:///{tmp_path / 'db.sqlite'}")
    runs, evaluation = ablation_runs(store, preset="quick", seeds=1, workspace=tmp_path / "ws", poll_s=0.2,
                                     overrides=TINY)
    assert set(runs) == {a.name for a in ablation_variants()}
    assert all(r.status == "succeeded" for rs in runs.values() for r in rs)
    # A second call reuses the finished runs instead of training again.
    again, _ = ablation_runs(store, preset="quick", seeds=1, workspace=tmp_path / "ws", poll_s=0.2, overrides=TINY)
    assert {k: [r.id for r in v] for k, v in again.items()} == {k: [r.id for r in v] for k, v in runs.items()}
    out = build_ablation_report(store, runs, budget="preset quick (tiny test budget)", out=tmp_path / "r" / "a.html",
                                evaluation=evaluation)
    html = out.read_text()
    for a in ablation_variants():
        assert a.name in html
    for rs in runs.values():
        assert f"run {rs[0].id}" in html
    assert "http://" not in html and "https://" not in html  # self-contained
    assert len(re.findall(r'src="data:image/png;base64,', html)) >= 2
    dom = open_in_browser(out, tmp_path)
    assert "Reward ablations of the seed paper" in dom and dom.count("<tr>") >= 7


def test_study_report(tmp_path):
    from racelab.search.runner import run_search
    from racelab.search.study import load_study

    f = tmp_path / "tiny_study.yaml"
    f.write_text(yaml.safe_dump({"name": "tiny_study",
                                 "space": {"env.reward.scales.gate": {"low": 10.0, "high": 90.0}},
                                 "sampler": "random", "trials": 2, "evaluation": {"num_envs": 2},
                                 "presets": {"quick": {"overrides": TINY}}}))
    store = RunStore(f"sqlite:///{tmp_path / 'db.sqlite'}")
    spec, _ = load_study(str(f))
    run_search(spec, store=store, preset="quick", workspace=tmp_path / "ws", output=tmp_path / "best.yaml", poll_s=0.2)
    import os

    os.environ["RACELAB_STUDIES"] = str(tmp_path)
    try:
        out = build_study_report(store, "tiny_study", tmp_path / "study.html")
    finally:
        del os.environ["RACELAB_STUDIES"]
    html = out.read_text()
    assert "Optimisation history" in html and "Best trial" in html and "scales.gate" in html
    dom = open_in_browser(out, tmp_path)
    assert "Study tiny_study" in dom


def test_code_study_report(tmp_path):
    from racelab.report.build import build_code_study_report
    from racelab.search.code_search import CodePreset, load_code_study, run_code_search
    from racelab.search.study import Evaluation

    spec, _ = load_code_study("reward_code")
    # 96 steps of 4 envs: untrained drones fall, episodes end, so the reflection has terms to plot.
    spec.presets["tiny"] = CodePreset(rounds=1, samples=2, evaluation=Evaluation(num_envs=2),
                                      overrides={**TINY, "ppo.num_steps_per_env": 24, "train.iterations": 4})
    store = RunStore(f"sqlite:///{tmp_path / 'db.sqlite'}")
    out = run_code_search(spec, store=store, preset="tiny", workspace=tmp_path / "ws",
                          output=tmp_path / "best.yaml", poll_s=0.2)
    runs, _ = store.list(study="reward_code")
    assert len(runs) == 2 and all(r.status == "succeeded" for r in runs)
    path = build_code_study_report(store, "reward_code", tmp_path / "r" / "code.html")
    html = path.read_text()
    assert "Best program" in html and "Round 1" in html and "def reward_terms(s):" in html
    assert f"Run <a href=\"../ws/{Path(store.get(out['best']['run_id']).run_dir).name}\">" in html
    for r in runs:
        assert f"run {r.id}</a> (s0, cpu, {r.git_commit or 'unknown'})" in html
    assert "http://" not in html and "https://" not in html  # self-contained
    assert len(re.findall(r'src="data:image/png;base64,', html)) == 2  # history + the best's reflection
    dom = open_in_browser(path, tmp_path)
    assert "Study reward_code" in dom and "Reward reflection of the best program" in dom and dom.count("<tr") >= 3
