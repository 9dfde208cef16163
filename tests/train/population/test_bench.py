"""`platform bench train`: the population against single runs, measured by the real trainers (CPU)."""

from __future__ import annotations

import pytest

from racelab.config import RaceConfig, resolve
from racelab.train.population.bench import bench_population


def test_bench_train_reports_trials_per_hour_of_both_sides(one_thread):
    base = resolve({"ppo.num_steps_per_env": 8, "ppo.num_mini_batches": 2}, RaceConfig())
    r = bench_population(population=2, envs=8, iterations=1, warmup=1, budget=100, base=base)
    for key in ("trials_per_hour", "baseline_trials_per_hour", "population", "envs", "iterations", "device",
                "device_name", "steps_per_s", "baseline_steps_per_s", "phase_s"):
        assert key in r
    assert (r["population"], r["envs"], r["iterations"], r["device"], r["budget_iterations"]) == (2, 8, 1, "cpu", 100)
    pop, single = r["phase_s"]["population"], r["phase_s"]["single"]
    assert r["trials_per_hour"] == pytest.approx(2 * 3600 / (pop["iteration_s"] * 100))
    assert r["baseline_trials_per_hour"] == pytest.approx(3600 / (single["iteration_s"] * 100))
    assert r["steps_per_s"] == pytest.approx(2 * 8 * 8 / pop["iteration_s"])
    assert pop["collect_s"] > 0 and pop["learn_s"] > 0 and "gpu_memory_per_member_mb" not in r
    with pytest.raises(ValueError, match="--population"):
        bench_population(population=0, envs=8, iterations=1)
