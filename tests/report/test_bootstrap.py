"""The stratified bootstrap of a difference of means against answers known without it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from racelab.report.bootstrap import Difference, difference_ci, format_difference


def test_constant_groups_give_a_zero_width_interval_at_the_difference():
    d = difference_ci([3.0, 3.0, 3.0], [1.0, 1.0, 1.0, 1.0])
    assert d == Difference(2.0, 2.0, 2.0, 3, 4)


def test_a_shifted_copy_gives_the_shift_and_the_copys_interval_shifted():
    base = [20.1, 21.7, 19.4, 23.0, 20.8]
    same = difference_ci(base, base)
    shifted = difference_ci([x + 1.5 for x in base], base)
    assert shifted.estimate == pytest.approx(1.5)
    assert same.estimate == pytest.approx(0.0)
    # The same seed draws the same indices: every replicate of the shifted copy is 1.5 more.
    assert shifted.low == pytest.approx(same.low + 1.5) and shifted.high == pytest.approx(same.high + 1.5)
    assert same.low < 0.0 < same.high


def test_two_seeds_each_by_hand():
    # The variant's resampled mean is 0, 1 or 2 (probabilities 1/4, 1/2, 1/4), the baseline's always 0: the
    # 2.5 % and 97.5 % quantiles of the difference are 0 and 2.
    assert difference_ci([0.0, 2.0], [0.0, 0.0]) == Difference(1.0, 0.0, 2.0, 2, 2)


def test_one_seed_has_no_interval_and_missing_values_are_left_out():
    assert difference_ci([0.4], [0.2, 0.3]) == Difference(pytest.approx(0.15), None, None, 1, 2)
    assert difference_ci([1.0, None, math.nan, 3.0], [1.0, 1.0]).estimate == 1.0
    assert difference_ci([None, math.nan], [1.0, 2.0]) == Difference(None, None, None, 0, 2)


def test_the_fixed_seed_makes_intervals_reproducible():
    rng = np.random.default_rng(5)
    v, b = rng.normal(0, 1, 8).tolist(), rng.normal(0, 1, 8).tolist()
    assert difference_ci(v, b) == difference_ci(list(v), list(b))
    assert difference_ci(v, b, seed=1).low != difference_ci(v, b).low  # the seed is what fixes them


def test_the_95_percent_interval_covers_the_true_difference_about_95_percent_of_the_time():
    rng = np.random.default_rng(123)
    trials, n, shift = 400, 12, 0.7
    covered = 0
    for k in range(trials):
        v = rng.normal(shift, 1.0, n)
        b = rng.normal(0.0, 1.5, n)
        d = difference_ci(v, b, reps=2000, seed=k)
        covered += d.low <= shift <= d.high
    # The percentile bootstrap runs a little short of its level at a dozen seeds (about 93 %); 400 trials
    # put the observed rate within ±2.5 % of it (two standard errors).
    assert 0.89 <= covered / trials <= 0.98


def test_the_interval_narrows_with_more_seeds():
    rng = np.random.default_rng(7)
    few = difference_ci(rng.normal(0, 1, 4), rng.normal(0, 1, 4))
    many = difference_ci(rng.normal(0, 1, 64), rng.normal(0, 1, 64))
    assert many.high - many.low < (few.high - few.low) / 2


def test_format():
    assert format_difference(Difference(-1.234, -2.1, -0.4, 3, 3), unit=" s") == "−1.23 s [−2.10, −0.40]"
    assert format_difference(Difference(0.05, -0.1, 0.2, 3, 3), "+.0f", scale=100, unit=" pp") == "+5 pp [−10, +20]"
    assert format_difference(Difference(0.5, None, None, 1, 3)) == "+0.50 [—]"
    assert format_difference(Difference(None, None, None, 0, 3)) == "—"
    with pytest.raises(ValueError, match="confidence"):
        difference_ci([1.0, 2.0], [1.0, 2.0], confidence=95)
