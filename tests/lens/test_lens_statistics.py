"""Seed spread and the paired bootstrap of a reduction (lens_core.lens.statistics) on hand-made errors."""

import numpy as np
import pytest

from lens_core.lens.statistics import paired_bootstrap_reduction, seed_spread


def test_identical_errors_give_a_zero_reduction_with_an_interval_of_width_zero():
    rng = np.random.default_rng(1)
    errors = [rng.uniform(0.1, 2.0, 100) for _ in range(3)]
    result = paired_bootstrap_reduction(errors, [e.copy() for e in errors], replicates=300)
    # Every replicate applies the same draws to both rows: the medians are equal, 1 - m / m = 0.
    assert (result.reduction, result.low, result.high) == (0.0, 0.0, 0.0)
    assert result.seeds == 3 and result.replicates == 300


def test_a_constant_halving_gives_exactly_one_half():
    rng = np.random.default_rng(2)
    errors = [rng.uniform(0.1, 2.0, 50) for _ in range(3)]
    result = paired_bootstrap_reduction(errors, [0.5 * e for e in errors], replicates=300)
    # The median of 0.5 x e is 0.5 x the median of e on every resample: 1 - 0.5 = 0.5 each time.
    assert result.reduction == pytest.approx(0.5)
    assert result.low == pytest.approx(0.5) and result.high == pytest.approx(0.5)


def test_noise_gives_an_interval_around_the_point_estimate_that_can_miss_a_goal():
    # Seeds with medians 1.0, 1.2, 0.8 (baseline) and 0.5, 0.6, 0.5 (candidate) on 5 frames each:
    # point reduction 1 - mean(0.5, 0.6, 0.5) / mean(1.0, 1.2, 0.8) = 1 - 0.5333 / 1.0 = 0.4667.
    baseline = [np.array([0.2, 0.6, 1.0, 1.4, 1.8]), np.array([0.4, 0.8, 1.2, 1.6, 2.0]),
                np.array([0.0, 0.4, 0.8, 1.2, 1.6])]
    candidate = [np.array([0.5, 0.5, 0.5, 0.9, 0.1]), np.array([0.6, 0.2, 1.0, 0.6, 0.6]),
                 np.array([0.5, 0.1, 0.9, 0.5, 0.5])]
    result = paired_bootstrap_reduction(baseline, candidate, replicates=2000, seed=0)
    assert result.reduction == pytest.approx(1 - (1.6 / 3) / 1.0)
    assert result.low < result.reduction < result.high
    assert result.low < 0.40  # five frames a seed: too few to show a 40% lower bound
    again = paired_bootstrap_reduction(baseline, candidate, replicates=2000, seed=0)
    assert (again.low, again.high) == (result.low, result.high)  # fixed seed: reproducible


def test_seed_spread_by_hand_and_bad_input():
    spread = seed_spread([np.array([1.0, 2.0, 3.0]), np.array([2.0, 4.0]), np.array([5.0])])
    # Medians 2, 3, 5: mean 10 / 3, sample sd sqrt(((2 - 10/3)^2 + (3 - 10/3)^2 + (5 - 10/3)^2) / 2) = 1.5275.
    assert spread.mean == pytest.approx(10 / 3) and spread.std == pytest.approx(1.527525, abs=1e-6)
    assert (spread.low, spread.high, spread.seeds) == (2.0, 5.0, 3)
    assert seed_spread([np.array([4.0])]).std == 0.0
    with pytest.raises(ValueError, match="same seeds and test frames"):
        paired_bootstrap_reduction([np.ones(3)], [np.ones(4)])
    with pytest.raises(ValueError, match="baseline: need at least one seed"):
        paired_bootstrap_reduction([], [])
    with pytest.raises(ValueError, match="NaN"):
        seed_spread([np.array([np.nan])])
