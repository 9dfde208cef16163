"""`platform bench train --population K`: full-budget trials per hour of K members trained as one population
against K single runs trained one after another, measured in the same process.

Both sides are the real trainers (`train_population`, and `racelab.train.trainer.train` for each single
run) on the seed's configuration with `env.num_envs` N, run for `warmup + iterations` iterations each in
a temporary folder; the first `warmup` iterations (kernel compilation, CUDA graph capture) are left out.
A trial's time at the full budget is the measured mean seconds per iteration times `train.iterations` of
the configuration (1500, the seed's, unless `budget` says otherwise):

    trials_per_hour          = K · 3600 / (s per population iteration · budget)
    baseline_trials_per_hour = 3600 / (mean s per single-run iteration · budget)

The phase split is each side's mean rollout (collect) and update (learn) seconds per iteration, as the
trainers log them in metrics.csv.
"""

from __future__ import annotations

import contextlib
import io
import shutil
import statistics
import subprocess
import tempfile
from pathlib import Path
from typing import Any

import torch

from racelab.config import RaceConfig, resolve
from racelab.run_layout import read_metrics
from racelab.train.population.trainer import train_population
from racelab.train.trainer import train


def _timings(run_dir: Path, warmup: int) -> dict[str, float]:
    """Mean collect and learn seconds per iteration after the warm-up, from a run's metrics.csv."""
    rows = read_metrics(run_dir).iloc[warmup:]
    if rows.empty:
        raise ValueError(f"{run_dir}: no iterations after the {warmup} warm-up iterations")
    collect, learn = float(rows["collect_s"].mean()), float(rows["learn_s"].mean())
    return {"collect_s": collect, "learn_s": learn, "iteration_s": collect + learn}


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).resolve().parent, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def bench_population(*, population: int, envs: int, iterations: int, device: str = "cpu", warmup: int = 1,
                     budget: int | None = None, base: RaceConfig | None = None) -> dict[str, Any]:
    """Measure a population of `population` members × `envs` environments against as many single runs.

    Returns the JSON of `platform bench train`: trials_per_hour, baseline_trials_per_hour, population,
    envs, iterations, budget_iterations, device, device_name, steps_per_s, baseline_steps_per_s, the phase
    split of both sides, gpu_memory_per_member_mb (CUDA only), commit.
    """
    if population < 1 or envs < 1 or iterations < 1 or warmup < 0:
        raise ValueError("--population, --envs and --iterations must be positive, --warmup not negative")
    base = base or RaceConfig()
    budget = budget or base.train.iterations
    total = warmup + iterations
    configs = [resolve({"name": f"bench-{k}", "env.num_envs": envs, "train.iterations": total,
                        "train.seed": k, "train.device": device, "train.save_interval": total,
                        "train.eval_interval": 0}, base) for k in range(population)]
    steps = configs[0].ppo.num_steps_per_env * envs
    cuda = device.startswith("cuda")
    root = Path(tempfile.mkdtemp(prefix="racelab-bench-train-"))
    try:
        if cuda:
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats(device)
            before = torch.cuda.memory_allocated(device)
        with contextlib.redirect_stdout(io.StringIO()):
            train_population(configs, [root / "population" / c.name for c in configs], log=lambda _line: None)
        peak = (torch.cuda.max_memory_allocated(device) - before) if cuda else None
        pop = _timings(root / "population" / configs[0].name, warmup)
        singles = []
        for cfg in configs:
            with contextlib.redirect_stdout(io.StringIO()):
                train(cfg, root / "single" / cfg.name)
            singles.append(_timings(root / "single" / cfg.name, warmup))
    finally:
        shutil.rmtree(root, ignore_errors=True)
    single = {k: statistics.mean(s[k] for s in singles) for k in ("collect_s", "learn_s", "iteration_s")}
    out: dict[str, Any] = {
        "trials_per_hour": population * 3600.0 / (pop["iteration_s"] * budget),
        "baseline_trials_per_hour": 3600.0 / (single["iteration_s"] * budget),
        "population": population,
        "envs": envs,
        "iterations": iterations,
        "warmup_iterations": warmup,
        "budget_iterations": budget,
        "device": device,
        "device_name": torch.cuda.get_device_name(device) if cuda else "cpu",
        "steps_per_s": population * steps / pop["iteration_s"],
        "baseline_steps_per_s": steps / single["iteration_s"],
        "phase_s": {"population": pop, "single": single},
        "commit": _commit(),
        "torch_threads": torch.get_num_threads(),
    }
    out["speedup"] = out["trials_per_hour"] / out["baseline_trials_per_hour"]
    if cuda:
        out["gpu_memory_per_member_mb"] = peak / population / 2**20
    return out
