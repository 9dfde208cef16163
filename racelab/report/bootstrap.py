"""Confidence intervals over seeds: a stratified bootstrap of the difference of two groups' means.

A report compares a variant's runs (one per seed) with the baseline's by the difference of their means of a
per-run metric (three-lap time, success rate, gates passed). Its 95 % interval is a stratified bootstrap,
as rliable (Agarwal et al., "Deep RL at the Edge of the Statistical Precipice", NeurIPS 2021) computes its
intervals: the strata are the two groups, each replicate draws as many seeds as each group has, with
replacement and within the group only, and the interval is the percentile interval of the replicates'
differences (rliable's default method). It is written with numpy here: rliable is not installed, and it
pulls in arch (pinned, with statsmodels), scipy, seaborn and absl-py for these few lines.

The random generator has a fixed seed, so the same runs give the same report. A group of one seed has no
spread to resample: the interval is then None (the report shows "—"), the difference itself is still given.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

#: Bootstrap replicates of every interval (rliable draws 50 000). At 10 000 the Monte Carlo error of the 2.5
#: and 97.5 % quantiles is under 1 % of the interval's width (for normal replicates: 0.027 σ of a 3.92 σ
#: interval), and an interval takes milliseconds.
REPS = 10_000
#: The seed of the replicates' generator: a report is the same every time it is built from the same runs.
SEED = 0


@dataclass(frozen=True)
class Difference:
    """mean(variant) − mean(baseline) with its bootstrap interval."""

    estimate: float | None
    """The difference of the means; None where a group has no value."""
    low: float | None
    """The interval's lower end; None where a group has fewer than two values."""
    high: float | None
    """The interval's upper end; None where a group has fewer than two values."""
    n_variant: int
    """The variant's values used (seeds with a value)."""
    n_baseline: int
    """The baseline's values used."""


def _values(values: Iterable[float | None]) -> np.ndarray:
    """The finite values (a run without laps has no three-lap time: None or NaN are left out)."""
    kept = [float(v) for v in values if v is not None and not math.isnan(float(v))]
    return np.asarray(kept, dtype=float)


def difference_ci(variant: Iterable[float | None], baseline: Iterable[float | None], *, confidence: float = 0.95,
                  reps: int = REPS, seed: int = SEED) -> Difference:
    """The difference of the means of `variant` and `baseline` (one value per seed; None and NaN left out)
    and its `confidence` percentile interval from `reps` stratified bootstrap replicates.
    """
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1) (got {confidence})")
    v, b = _values(variant), _values(baseline)
    if v.size == 0 or b.size == 0:
        return Difference(None, None, None, int(v.size), int(b.size))
    estimate = float(v.mean() - b.mean())
    if v.size < 2 or b.size < 2:
        return Difference(estimate, None, None, int(v.size), int(b.size))
    rng = np.random.default_rng(seed)
    # Each replicate: v.size draws from the variant's seeds and b.size from the baseline's, with replacement.
    means_v = v[rng.integers(0, v.size, size=(reps, v.size))].mean(axis=1)
    means_b = b[rng.integers(0, b.size, size=(reps, b.size))].mean(axis=1)
    tail = 100.0 * (1.0 - confidence) / 2.0
    low, high = np.percentile(means_v - means_b, [tail, 100.0 - tail])
    return Difference(estimate, float(low), float(high), int(v.size), int(b.size))


def format_difference(d: Difference, spec: str = "+.2f", *, scale: float = 1.0, unit: str = "") -> str:
    """"+1.23 s [−0.40, +2.10]": the difference (× `scale`) with its interval; "—" for a missing one, and
    the difference alone with "[—]" where the interval is missing.
    """
    if d.estimate is None:
        return "—"

    def num(x: float) -> str:
        text = format(scale * x, spec)
        if float(text) == 0.0:  # a value that rounds to zero is shown without a sign's minus ("+0.00")
            text = format(0.0, spec)
        return text.replace("-", "−")

    interval = "—" if d.low is None or d.high is None else f"{num(d.low)}, {num(d.high)}"
    return f"{num(d.estimate)}{unit} [{interval}]"
