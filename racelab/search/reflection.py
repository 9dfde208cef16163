"""Reward reflection (Eureka's feedback): what each reward term did over a run's training.

From a run's `metrics.csv` (one row per PPO iteration; `Episode_Reward/<term>` is the mean per-episode
sum of a term over the episodes that ended in that iteration, `Episode/gates_passed` their gates per
episode), for each term:
    mean, min, max   over each tenth of the training iterations (fewer slices when there are fewer than
                     ten iterations), of the per-iteration values
    correlation      Pearson's r between the term's per-iteration value and gates per episode,
                         r = Σ (x − x̄)(g − ḡ) / √(Σ (x − x̄)² · Σ (g − ḡ)²)
                     over the iterations where both are finite; None with fewer than 3 such iterations
                     or when either is constant (a fixed cost, a term that never fired)
Iterations with no finished episode (empty cells) are missing values, never zeros. Everything is
JSON-ready (missing → None).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from racelab.reward_terms import LOG_PREFIX
from racelab.run_layout import METRICS, by_iteration, read_metrics

#: The per-episode metrics of the reward terms (the term registry's, reward programs' terms too).
TERM_PREFIX = LOG_PREFIX
GATES = "Episode/gates_passed"
SLICES = 10


def read_columns(metrics_csv: str | Path) -> dict[str, np.ndarray]:
    """metrics.csv as float columns (missing cells NaN; the last row of a repeated iteration wins, as after
    a resumed run).
    """
    metrics = by_iteration(read_metrics(metrics_csv))
    return {k: metrics[k].to_numpy(dtype=float) for k in metrics.columns}


def _stat(fn, values: np.ndarray) -> float | None:
    finite = values[np.isfinite(values)]
    return float(fn(finite)) if finite.size else None


def pearson(x: np.ndarray, y: np.ndarray) -> float | None:
    """Pearson's r over the pairs where both are finite (None: < 3 pairs, or a constant side)."""
    ok = np.isfinite(x) & np.isfinite(y)
    if ok.sum() < 3:
        return None
    dx, dy = x[ok] - x[ok].mean(), y[ok] - y[ok].mean()
    den = math.sqrt(float((dx * dx).sum()) * float((dy * dy).sum()))
    if den <= 1e-12 * max(1.0, float(np.abs(x[ok]).max()) * float(np.abs(y[ok]).max())):
        return None
    return float((dx * dy).sum()) / den


def reflect(columns: dict[str, np.ndarray]) -> dict:
    """The reflection of one run from its metric columns (see the module docstring).

    Returns:
        {"iterations": n, "slices": [[first, last iteration], …],
         "gates": {"mean": [...], "min": [...], "max": [...]},
         "terms": {name: {"mean": [...], "min": [...], "max": [...], "overall_mean": x, "correlation": r}}}
    """
    its = columns.get("iteration", np.zeros(0))
    n = len(its)
    chunks = np.array_split(np.arange(n), min(SLICES, n)) if n else []
    gates = columns.get(GATES, np.full(n, math.nan))

    def per_slice(values: np.ndarray) -> dict[str, list[float | None]]:
        return {name: [_stat(fn, values[c]) for c in chunks]
                for name, fn in (("mean", np.mean), ("min", np.min), ("max", np.max))}

    terms = {}
    for key in sorted(k for k in columns if k.startswith(TERM_PREFIX)):
        values = columns[key]
        terms[key[len(TERM_PREFIX):]] = {**per_slice(values), "overall_mean": _stat(np.mean, values),
                                         "correlation": pearson(values, gates)}
    return {
        "iterations": n,
        "slices": [[int(its[c[0]]), int(its[c[-1]])] for c in chunks],
        "gates": per_slice(gates),
        "terms": terms,
    }


def reflect_run(run_dir: str | Path) -> dict:
    """The reflection of the run in `run_dir` (its metrics.csv)."""
    return reflect(read_columns(Path(run_dir) / METRICS))


def format_reflection(reflection: dict) -> str:
    """A few lines for people (and the proposer's prompt): per term its means over the tenths and r."""
    lines = [f"{reflection.get('iterations', 0)} iterations; gates/episode per tenth: "
             f"{_series(reflection.get('gates', {}).get('mean', []))}"]
    for name, t in reflection.get("terms", {}).items():
        r = t.get("correlation")
        lines.append(f"  {name:20s} mean per tenth {_series(t['mean'])} | r with gates "
                     f"{'—' if r is None else format(r, '+.2f')}")
    return "\n".join(lines)


def _series(values: list[float | None]) -> str:
    return " ".join("—" if v is None else format(v, ".3g") for v in values)
