"""The objective that scores evaluations (lower is better): what a study minimises and what the evaluations
during training keep the best policy by.

It ranks any completed three laps above any partial progress:
    completed (success rate s > 0):   mean three-lap time + 30 s · (1 − s)          (< 60)
    otherwise:                         1000 − 10 · mean gates passed                  (≥ 780 on 7 gates)
averaged over the results given (a trial's seeds). Intermediate values for pruning use the same
partial-progress scale on the training episodes' gates per episode.
"""

from __future__ import annotations

import statistics


def objective_value(results: list[dict]) -> float:
    """The study objective from the runs' evaluation results (see the module docstring)."""
    values = []
    for r in results:
        s = float(r.get("success_rate") or 0.0)
        t = r.get("three_lap_time_s")
        if s > 0 and t is not None:
            values.append(float(t) + 30.0 * (1.0 - s))
        else:
            values.append(1000.0 - 10.0 * float(r.get("gates_passed_mean") or 0.0))
    return statistics.mean(values)


def intermediate_value(gates_per_episode: float) -> float:
    """The partial-progress scale of the objective, for pruning on training progress."""
    return 1000.0 - 10.0 * gates_per_episode
