"""racelab.report.training_curve: one run or several (plain and gzipped metrics.csv) into one PNG, with a
recipe's stage boundaries."""

from __future__ import annotations

import csv
import gzip
import subprocess
import sys
from pathlib import Path

import pytest

from racelab.report import training_curve


def _write_metrics(path: Path, gates: list[float]) -> None:
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "wt", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["iteration", "Episode/gates_passed", "Episode/death_rate", "mean_reward"])
        w.writeheader()
        for i, g in enumerate(gates):
            w.writerow({"iteration": i, "Episode/gates_passed": g, "Episode/death_rate": "", "mean_reward": 10 * g})
        # a resumed run repeats an iteration: the last row wins
        w.writerow({"iteration": 0, "Episode/gates_passed": 5.0, "Episode/death_rate": 0.5, "mean_reward": 1.0})


@pytest.mark.slow
def test_plots_several_runs_and_reads_the_last_row_of_each_iteration(tmp_path):
    a, b = tmp_path / "a" / "metrics.csv", tmp_path / "b" / "metrics.csv.gz"
    a.parent.mkdir(), b.parent.mkdir()
    _write_metrics(a, [0.0, 1.0, 2.0])
    _write_metrics(b, [0.0, 3.0])
    rows = training_curve.read_curve(b)
    assert training_curve.series(rows, "Episode/gates_passed") == ([0, 1], [5.0, 3.0])
    assert training_curve.series(rows, "Episode/death_rate") == ([0], [0.5])  # empty cells are skipped
    out = tmp_path / "curves.png"
    subprocess.run([sys.executable, "-m", "racelab.report.training_curve", f"{a}=first run", str(b), str(out)],
                   check=True, capture_output=True)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    usage = subprocess.run([sys.executable, "-m", "racelab.report.training_curve"], capture_output=True, text=True)
    assert usage.returncode != 0 and "OUT.png" in usage.stderr


def test_a_recipes_stage_boundaries_are_drawn_and_named(tmp_path, monkeypatch):
    a = tmp_path / "metrics.csv"
    _write_metrics(a, [float(i) for i in range(10)])
    lines, names = [], []
    real_axvline = training_curve.plt.Axes.axvline
    real_annotate = training_curve.plt.Axes.annotate
    monkeypatch.setattr(training_curve.plt.Axes, "axvline",
                        lambda self, x, **kw: lines.append((x, kw.get("color"))) or real_axvline(self, x, **kw))
    monkeypatch.setattr(training_curve.plt.Axes, "annotate",
                        lambda self, text, **kw: names.append(text) or real_annotate(self, text, **kw))
    out = training_curve.plot_curves([("run", training_curve.read_curve(a))], tmp_path / "c.png",
                                     recipe_stages=[("explore", 0), ("settle", 6), ("polish", 8)], title="t")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted({x for x, color in lines if color == "tab:red"}) == [6, 8]  # on each of the three axes
    assert len([x for x, color in lines if color == "tab:red"]) == 6
    assert names == ["explore", "settle", "polish"]


def test_plots_are_palette_pngs_that_look_like_matplotlibs(tmp_path):
    import io

    import matplotlib.pyplot as plt
    import numpy as np
    from PIL import Image

    from racelab.report.plots import png_bytes

    def figure():
        fig, ax = plt.subplots(figsize=(6, 4))
        x = np.linspace(0, 10, 400)
        for k in range(4):
            ax.plot(x, np.sin(x + k) + 0.1 * np.cos(7 * x * (k + 1)), label=f"run {k}")
        ax.legend()
        return fig

    plain = io.BytesIO()
    fig = figure()
    fig.savefig(plain, format="png", dpi=90)
    plt.close(fig)
    small = png_bytes(figure(), dpi=90)
    ours, theirs = Image.open(io.BytesIO(small)), Image.open(io.BytesIO(plain.getvalue()))
    assert ours.mode == "P" and ours.size == theirs.size
    assert len(small) < 0.7 * len(plain.getvalue())
    diff = np.abs(np.asarray(ours.convert("RGB"), dtype=int) - np.asarray(theirs.convert("RGB"), dtype=int))
    assert diff.mean() < 1.0 and (diff.max(axis=2) > 24).mean() < 0.01  # a few antialiased pixels move
