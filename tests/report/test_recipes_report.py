"""The recipes table comes from the run store: stages, lap times of the last stage and its exported policy,
card, commit and wall time summed over the stages."""

from __future__ import annotations

from racelab.report.recipes import markdown_table, recipe_rows
from racelab.runs import RunStore


def test_the_table_names_the_stages_and_what_the_last_one_flies(tmp_path):
    store = RunStore(f"sqlite:///{tmp_path / 'runs.db'}")
    stages = [{"name": n, "config": {}, "stage": {"name": n, "index": i, "count": 2}}
              for i, n in enumerate(("explore", "settle"))]
    runs = store.create_recipe(name="best", seed=0, stages=stages, git_commit="abc1234",
                               experiment="/root/snap/experiments/recipes/best.yaml")
    for run, wall, lap in zip(runs, (600.0, 60.0), (15.2, 14.9), strict=True):
        claimed = store.claim_next("w")
        assert claimed.id == run.id
        store.finish(run.id, "w", status="succeeded", results={
            "protocol": "flying", "three_lap_time_s": lap,
            "train": {"iterations": 100, "wall_s": wall, "device_name": "NVIDIA H100 80GB HBM3"}})
    store.add_results(runs[-1].id, {"evaluations": {"robust": {"success_rate": 0.995, "three_lap_time_s": 15.1},
                                                    "race": {"race_time_s": 15.3}}})
    unfinished = store.create_recipe(name="open", seed=0, stages=stages, git_commit="abc1234")
    (row,) = recipe_rows(store)
    assert row.flying_s == 14.9 and row.robust_success == 0.995 and row.wall_s == 660.0
    table = markdown_table([row])
    assert f"{runs[0].id} explore, {runs[1].id} settle" in table
    assert "`experiments/recipes/best.yaml`" in table and "14.90 s (1.22)" in table
    assert "99.5 %, 15.10 s (1.24)" in table and "15.30 s |" in table and "NVIDIA H100 80GB HBM3" in table
    assert "11.0 min" in table and "abc1234" in table
    assert [r.runs[0].id for r in recipe_rows(store, root_ids=[unfinished[0].id])] == [unfinished[0].id]
