"""Sanity of branch clouds: their units and their point spacing (real2sim.cloud_units)."""

from __future__ import annotations

import numpy as np
import pytest

from real2sim.cloud_units import branch_units_problem, median_point_spacing_m


def _brute_force_spacing_m(points: np.ndarray) -> float:
    distances = np.linalg.norm(points[:, None] - points[None], axis=-1)
    np.fill_diagonal(distances, np.inf)
    return float(np.median(distances.min(axis=1)))


def test_spacing_of_a_small_cloud_is_the_brute_force_median():
    points = np.random.default_rng(3).uniform(0, 0.2, (400, 3))
    assert median_point_spacing_m(points, sample=400) == pytest.approx(_brute_force_spacing_m(points), rel=1e-9)


def test_spacing_of_a_grid_is_its_step_and_survives_georeferenced_coordinates():
    step_m = 0.005
    grid = np.stack(np.meshgrid(*[np.arange(20) * step_m] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    assert median_point_spacing_m(grid) == pytest.approx(step_m, rel=1e-6)
    utm = grid + [512_345.0, 5_432_100.0, 250.0]
    assert median_point_spacing_m(utm) == pytest.approx(step_m, rel=1e-4)


def test_spacing_reads_a_sample_the_same_each_time_and_needs_two_points():
    points = np.random.default_rng(4).normal(size=(5000, 3))
    assert median_point_spacing_m(points) == median_point_spacing_m(points)
    assert median_point_spacing_m(points) == pytest.approx(_brute_force_spacing_m(points), rel=0.1)
    assert np.isnan(median_point_spacing_m(np.zeros((1, 3))))
    assert median_point_spacing_m(np.zeros((2, 3))) == 0.0


def test_a_cloud_in_millimetres_is_named_as_such():
    branch_m = np.random.default_rng(5).uniform(0, 0.5, (100, 3))
    assert branch_units_problem(branch_m) is None
    assert "millimetres" in branch_units_problem(branch_m * 1000.0)
