"""Every lap-time table of the reports shows the three-lap time beside its ratio to the point-mass bound of
the track the runs flew (powerloop: 12.2 s, from its track file), and nothing for a track without one."""

from __future__ import annotations

import re

import pytest
import yaml

from racelab.report.bounds import bounds_note, ratio, runs_bound, track_bound_s
from racelab.report.build import build_ablation_report, build_code_study_report, build_study_report
from racelab.runs import Run, RunStore


def recorded(store: RunStore, *, track: str, lap: float | None, **fields) -> Run:
    """A finished run of `track` whose evaluation flew three laps in `lap` seconds."""
    run = store.create_run(name=f"{track}-run", config={"env": {"track": track}}, seed=0, git_commit="abc1234",
                           **fields)
    assert store.claim_next("w").id == run.id
    store.finish(run.id, "w", status="succeeded", results={"protocol": "flying", "three_lap_time_s": lap,
                                                          "success_rate": 1.0, "gates_passed_mean": 22.0})
    return store.get(run.id)


def row_of(html: str, marker: str) -> str:
    """The table row of `html` that contains `marker`."""
    (row,) = [r for r in re.findall(r"<tr.*?</tr>", html, flags=re.S) if marker in r]
    return row


def test_the_bound_comes_from_the_track_file(tmp_path):
    assert track_bound_s("powerloop") == 12.2 and track_bound_s("complex") is None
    assert track_bound_s(str(tmp_path / "gone.yaml")) is None  # a track of another machine: no ratio
    assert ratio(15.25, 12.2) == "1.25" and ratio(None, 12.2) == "—" and ratio(15.25, None) == "—"
    store = RunStore(f"sqlite:///{tmp_path / 'db.sqlite'}")
    a, b = recorded(store, track="powerloop", lap=15.25), recorded(store, track="complex", lap=9.0)
    default = store.create_run(name="plain", config={}, seed=0)  # a config without env.track: the default track
    assert runs_bound([a, default]) == ("powerloop", 12.2)
    assert runs_bound([a, b]) == (None, None) and runs_bound([b]) == ("complex", None)
    note = bounds_note({"powerloop": 12.2, "complex": None})
    assert "powerloop 12.2 s" in note and "no bound known for complex" in note


def test_the_ablation_table_shows_the_ratio_beside_mean_and_best(tmp_path):
    store = RunStore(f"sqlite:///{tmp_path / 'db.sqlite'}")
    runs = {"baseline": [recorded(store, track="powerloop", lap=15.25), recorded(store, track="powerloop", lap=16.47)],
            "speed bonus": [recorded(store, track="complex", lap=9.0)]}
    out = build_ablation_report(store, runs, budget="recorded", out=tmp_path / "a.html",
                                evaluation={"protocol": "flying", "num_envs": 1})
    html = out.read_text()
    assert html.count("<th>÷ bound</th>") == 2
    # mean 15.86 s → 1.30; best 15.25 s → 1.25
    assert "<td>15.86</td><td>1.30</td><td>15.25</td><td>1.25</td>" in row_of(html, ">baseline<")
    assert "<td>9.00</td><td>—</td><td>9.00</td><td>—</td>" in row_of(html, ">speed bonus<")
    assert "powerloop 12.2 s" in html and "no bound known for complex" in html


def test_the_study_table_shows_the_ratio(tmp_path, monkeypatch):
    import optuna

    from racelab.search.runner import optuna_storage

    (tmp_path / "bounded.yaml").write_text(yaml.safe_dump({
        "name": "bounded", "space": {"env.reward.scales.gate": {"low": 10.0, "high": 90.0}}, "trials": 1}))
    monkeypatch.setenv("RACELAB_STUDIES", str(tmp_path))
    store = RunStore(f"sqlite:///{tmp_path / 'db.sqlite'}")
    study = optuna.create_study(study_name="bounded", storage=optuna_storage(store.url))
    study.add_trial(optuna.trial.create_trial(
        params={"env.reward.scales.gate": 55.0},
        distributions={"env.reward.scales.gate": optuna.distributions.FloatDistribution(10.0, 90.0)}, value=14.64))
    recorded(store, track="powerloop", lap=14.64, study="bounded", trial=0)
    html = build_study_report(store, "bounded", tmp_path / "study.html").read_text()
    assert "<th>3 laps [s]</th><th>÷ bound</th>" in html
    assert "<td>14.64</td><td>1.20</td>" in row_of(html, "run 1</a>")
    assert "powerloop 12.2 s" in html


def test_the_code_study_table_and_its_best_program_show_the_ratio(tmp_path):
    store = RunStore(f"sqlite:///{tmp_path / 'db.sqlite'}")
    code = "def reward_terms(s):\n    return {'gate': s.passed.float()}\n"
    for sample, lap in enumerate((15.86, 17.08)):
        recorded(store, track="powerloop", lap=lap, study="reward_code",
                 origin={"round": 1, "sample": sample, "code": code, "how": "recorded"})
    html = build_code_study_report(store, "reward_code", tmp_path / "code.html").read_text()
    assert "<th>3 laps [s]</th><th>÷ bound</th>" in html
    assert "<td>15.86</td><td>1.30</td>" in row_of(html, "run 1</a>")
    assert "<td>17.08</td><td>1.40</td>" in row_of(html, "run 2</a>")
    assert "15.86 s (1.30 × the point-mass bound)" in html


@pytest.mark.parametrize(("track", "shown"), [("powerloop", "15.25 s (1.25)"), ("complex", "15.25 s |")])
def test_the_recipes_table_shows_the_ratio_of_its_tracks_bound(tmp_path, track, shown):
    from racelab.report.recipes import markdown_table, recipe_rows

    store = RunStore(f"sqlite:///{tmp_path / 'db.sqlite'}")
    (run,) = store.create_recipe(name="one", seed=0, stages=[{"name": "only", "config": {"env": {"track": track}},
                                                              "stage": {"name": "only", "index": 0, "count": 1}}])
    assert store.claim_next("w").id == run.id
    store.finish(run.id, "w", status="succeeded", results={"protocol": "flying", "three_lap_time_s": 15.25})
    table = markdown_table(recipe_rows(store))
    assert shown in table
    assert ("powerloop 12.2 s" in table) == (track == "powerloop")


def test_a_result_against_the_tracks_references():
    from racelab.report.bounds import best_committed_policy, reference_rows

    assert best_committed_policy("powerloop") == ("experiments/policies/powerloop-long", pytest.approx(14.84, abs=1e-4))
    rows = reference_rows("powerloop", 14.5, "best trial 3")
    assert [r["label"].split(" (")[0] for r in rows] == ["best trial 3", "best committed policy", "another team, same "
                                                         "course", "point-mass bound"]
    assert [r["time_s"] for r in rows[2:]] == [14.82, 12.2]
    assert [r["delta"] for r in rows] == ["—", "−0.34", "−0.32", "+2.30"]
    assert rows[0]["ratio"] == "1.19" and rows[-1]["ratio"] == "1.00"
    assert reference_rows("lemniscate", 9.0, "x")[1:] == []  # no committed policy, no published time, no bound
