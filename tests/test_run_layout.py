"""racelab.run_layout: the run directory's file names and the one reader and writer of metrics.csv."""

from __future__ import annotations

import gzip
import math
import random

import pytest

from racelab import run_layout
from racelab.run_layout import MetricsFile, by_iteration, last_logged, read_metrics

CSV = "iteration,wall_s,mean_reward,Curriculum/stage\n0,1.5,,0\n1,3.25,0.1,0\n2,4.0,-2.5e-07,1\n1,9.0,7.0,1\n"


def test_read_metrics_gives_numbers_as_the_file_wrote_them(tmp_path):
    (tmp_path / "metrics.csv").write_text(CSV)
    frame = read_metrics(tmp_path)  # a run directory stands for its metrics.csv
    assert list(frame.columns) == ["iteration", "wall_s", "mean_reward", "Curriculum/stage"]
    assert frame["iteration"].tolist() == [0, 1, 2, 1]  # file order, repeats kept
    assert frame["mean_reward"][2] == float("-2.5e-07") and math.isnan(frame["mean_reward"][0])
    assert all(str(dtype) == "float64" for dtype in frame.dtypes)


def test_floats_the_trainer_writes_read_back_exactly(tmp_path):
    values = [random.Random(0).uniform(-1, 1) * 10.0 ** k for k in range(-12, 9)] + [1 / 3, 519544.4, 0.1 + 0.2]
    (tmp_path / "metrics.csv").write_text("iteration,x\n" + "".join(f"{i},{v!r}\n" for i, v in enumerate(values)))
    assert read_metrics(tmp_path)["x"].tolist() == values


def test_a_gzipped_file_reads_as_the_plain_one(tmp_path):
    (tmp_path / "metrics.csv").write_text(CSV)
    with gzip.open(tmp_path / "metrics.csv.gz", "wt") as f:
        f.write(CSV)
    assert read_metrics(tmp_path / "metrics.csv.gz").equals(read_metrics(tmp_path / "metrics.csv"))


def test_no_file_yet_is_an_empty_frame_and_a_foreign_file_an_error(tmp_path):
    assert read_metrics(tmp_path).empty and list(read_metrics(tmp_path).columns) == []
    (tmp_path / "metrics.csv").write_text("")
    assert read_metrics(tmp_path).empty
    (tmp_path / "metrics.csv").write_text("iteration,wall_s\n")
    assert list(read_metrics(tmp_path).columns) == ["iteration", "wall_s"] and len(read_metrics(tmp_path)) == 0
    (tmp_path / "other.csv").write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match="other.csv: no 'iteration' column"):
        read_metrics(tmp_path / "other.csv")


def test_text_in_a_number_column_is_missing(tmp_path):
    (tmp_path / "metrics.csv").write_text("iteration,x\n0,1.0\n1,oops\n")
    assert read_metrics(tmp_path)["x"].isna().tolist() == [False, True]


def test_by_iteration_keeps_the_last_row_of_each_iteration_in_order(tmp_path):
    (tmp_path / "metrics.csv").write_text(CSV)
    frame = by_iteration(read_metrics(tmp_path))
    assert frame["iteration"].tolist() == [0, 1, 2] and frame["wall_s"].tolist() == [1.5, 9.0, 4.0]


def test_last_logged_skips_empty_cells_and_unknown_columns(tmp_path):
    (tmp_path / "metrics.csv").write_text("iteration,lr,std\n0,0.1,0.5\n1,0.2,\n")
    assert last_logged(read_metrics(tmp_path), ("lr", "std", "absent")) == {"lr": 0.2, "std": 0.5}


def test_the_metrics_file_grows_columns_and_truncates_on_resume(tmp_path):
    path = tmp_path / "metrics.csv"
    metrics = MetricsFile(path)
    metrics.append({"iteration": 0, "wall_s": 1.0})
    metrics.append({"iteration": 1, "wall_s": 2.0, "Curriculum/stage": 1})  # a key that appears later
    metrics.append({"iteration": 2, "wall_s": 3.0})
    assert path.read_text().splitlines() == ["iteration,wall_s,Curriculum/stage", "0,1.0,", "1,2.0,1", "2,3.0,"]
    again = MetricsFile(path)  # a resumed run goes on with the file's header
    assert again.columns == ["iteration", "wall_s", "Curriculum/stage"]
    assert again.truncate(2) == {"iteration": "1", "wall_s": "2.0", "Curriculum/stage": "1"}
    assert again.truncate(0) is None and path.read_text().splitlines() == ["iteration,wall_s,Curriculum/stage"]


def test_checkpoint_names_and_their_iterations():
    assert run_layout.checkpoint_name(41) == "model_41.pt"
    assert run_layout.checkpoint_iteration("model_41.pt") == 41
    assert run_layout.checkpoint_iteration("model_41.pt.corrupt") is None
    assert run_layout.checkpoint_iteration("policy.pt") is None


def test_every_named_file_is_in_the_module_docstring():
    names = [v for k, v in vars(run_layout).items() if k.isupper() and isinstance(v, str) and "*" not in v]
    missing = [n for n in names if n not in run_layout.__doc__]
    assert not missing, missing
