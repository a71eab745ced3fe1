"""Tests for real2sim.trait_metrics against hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from real2sim.trait_metrics import agreement, cut_score, error_summary, tree_bootstrap_difference


def test_error_summary_skips_unmeasured_cases():
    s = error_summary([11.0, None, 8.0, 10.0], [10.0, 12.0, 10.0, None])
    assert (s.cases, s.measured) == (4, 2)
    assert s.mae == pytest.approx(1.5)
    assert s.mape_percent == pytest.approx(100 * (0.1 + 0.2) / 2)
    assert s.rmse == pytest.approx(math.sqrt((1 + 4) / 2))
    assert s.bias == pytest.approx(-0.5)
    assert s.measured_fraction == 0.5


def test_error_summary_with_nothing_measured_is_nan_not_an_error():
    s = error_summary([None, None], [1.0, 2.0])
    assert s.measured == 0 and math.isnan(s.mae) and s.measured_fraction == 0.0
    with pytest.raises(ValueError, match="2 measurements for 1"):
        error_summary([1.0, 2.0], [1.0])


def test_agreement_matches_numpy_and_sees_a_saturating_reading():
    rng = np.random.default_rng(3)
    truth = rng.uniform(5.0, 30.0, 200)
    measured = 4.0 + 0.5 * truth + rng.normal(0.0, 1.0, 200)
    a = agreement(measured, truth)
    slope, intercept = np.polyfit(truth, measured, 1)
    assert (a.cases, a.slope, a.intercept) == (200, pytest.approx(slope), pytest.approx(intercept))
    assert a.r == pytest.approx(np.corrcoef(truth, measured)[0, 1])
    assert 0.45 < a.slope < 0.55  # half a millimetre per millimetre, though the mean error is small
    exact = agreement(2.0 * truth - 1.0, truth)
    assert (exact.slope, exact.intercept, exact.r) == (pytest.approx(2.0), pytest.approx(-1.0), pytest.approx(1.0))


def test_agreement_without_spread_is_nan_and_mismatched_input_is_refused():
    assert math.isnan(agreement(np.array([1.0, 2.0]), np.array([3.0, 3.0])).slope)
    assert math.isnan(agreement(np.array([1.0]), np.array([3.0])).r)
    constant = agreement(np.array([4.0, 4.0, 4.0]), np.array([1.0, 2.0, 3.0]))
    assert constant.slope == 0.0 and math.isnan(constant.r)
    with pytest.raises(ValueError, match="alike"):
        agreement(np.ones(3), np.ones(2))


def test_cut_score_pools_trees_and_handles_empty_sets():
    score = cut_score([{1, 2}, set(), {7}], [{2}, {4}, {7, 8}])
    assert (score.true_positive, score.predicted, score.actual) == (2, 3, 4)
    assert score.precision == pytest.approx(2 / 3) and score.recall == pytest.approx(0.5)
    empty = cut_score([set()], [set()])
    assert (empty.precision, empty.recall) == (0.0, 0.0)


def _brute_force_bootstrap(a, b, trees, resamples, seed):
    """Each resample rebuilt case by case from the same tree draws, and its mean taken directly."""
    labels = sorted(set(trees))
    draws = np.random.default_rng(seed).integers(0, len(labels), size=(resamples, len(labels)))
    means = []
    for row in draws:
        cases = [a[i] - b[i] for pick in row for i in range(len(a)) if trees[i] == labels[pick]]
        means.append(sum(cases) / len(cases))
    return np.percentile(means, [2.5, 97.5])


def test_tree_bootstrap_matches_a_case_by_case_resampling():
    rng = np.random.default_rng(3)
    trees = np.array(["t3", "t1", "t1", "t2", "t3", "t3", "t4", "t2", "t1", "t5"])
    a, b = rng.normal(3.0, 1.0, 10), rng.normal(2.5, 1.0, 10)
    result = tree_bootstrap_difference(a, b, trees, resamples=300, seed=7)
    low, high = _brute_force_bootstrap(a, b, trees, 300, 7)
    assert (result.low, result.high) == pytest.approx((low, high), abs=1e-12)
    assert result.mean == pytest.approx(np.mean(a - b)) and result.low < result.mean < result.high
    assert (result.cases, result.trees) == (10, 5)


def test_tree_bootstrap_resamples_trees_not_cases():
    """Two trees that disagree wholesale: many cases per tree must not narrow the interval."""
    trees = np.repeat(["good", "bad"], 50)
    difference = np.where(trees == "good", -1.0, 1.0)
    result = tree_bootstrap_difference(difference, np.zeros(100), trees, resamples=500)
    assert result.mean == pytest.approx(0.0)
    assert result.low == pytest.approx(-1.0) and result.high == pytest.approx(1.0)
    constant = tree_bootstrap_difference(np.full(6, 2.5), np.ones(6), np.arange(6) % 3)
    assert (constant.low, constant.mean, constant.high) == pytest.approx((1.5, 1.5, 1.5))


def test_tree_bootstrap_refuses_mismatched_or_empty_input():
    with pytest.raises(ValueError, match="alike"):
        tree_bootstrap_difference(np.zeros(3), np.zeros(4), np.zeros(3))
    with pytest.raises(ValueError, match="no cases"):
        tree_bootstrap_difference(np.zeros(0), np.zeros(0), np.zeros(0))
