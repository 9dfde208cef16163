"""scripts/policy_folder.py: the whole curve of a chain of forked runs, whichever way each part kept it."""

from __future__ import annotations

import csv
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "scripts"))

from policy_folder import chain_rows  # noqa: E402  (scripts/ is not a package)


def write_metrics(run: Path, iterations: range, reward: float) -> Path:
    run.mkdir(parents=True)
    with (run / "metrics.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["iteration", "mean_reward"])
        w.writeheader()
        for i in iterations:
            w.writerow({"iteration": i, "mean_reward": reward})
    return run


def test_chain_takes_each_part_up_to_the_next_parts_first_iteration(tmp_path, capsys):
    # explore to 10; its continuation forked at 5 repeats 0..5 (a fork of a whole run dir) and goes to 12;
    # a settling forked from a copied checkpoint of 8 keeps only its own 9..14; one part kept no metrics.
    explore = write_metrics(tmp_path / "explore", range(0, 10), 1.0)
    more = write_metrics(tmp_path / "more", range(0, 13), 2.0)
    lost = tmp_path / "lost"
    lost.mkdir()
    settle = write_metrics(tmp_path / "settle", range(9, 15), 3.0)
    rows = chain_rows([("explore", explore), ("more", more), ("lost", lost), ("settle", settle)])
    assert [int(r["iteration"]) for r in rows] == list(range(15))
    assert [float(r["mean_reward"]) for r in rows] == [2.0] * 9 + [3.0] * 6
    assert "part lost: no metrics.csv" in capsys.readouterr().out


def test_chain_of_one_part_is_its_own_file(tmp_path):
    run = write_metrics(tmp_path / "run", range(3), 1.0)
    assert [r["iteration"] for r in chain_rows([("run", run)])] == ["0", "1", "2"]
