"""Tests for ordering a predicted skeleton set into a polyline from the branch base."""

from __future__ import annotations

import numpy as np

from real2sim.polyline import arc_length_m, order_along_curve, skeleton_order


def _drooping_branch(n=100):
    s = np.linspace(0.0, 0.5, n)
    centres = np.column_stack([s, 0.1 * s, -0.4 * s ** 2])  # a 50 cm branch drooping 10 cm
    radii = 0.012 - 0.016 * s
    return centres, radii


def test_a_shuffled_branch_comes_back_in_order_from_its_base():
    centres, radii = _drooping_branch()
    shuffle = np.random.default_rng(3).permutation(len(centres))
    order = skeleton_order(centres[shuffle], radii[shuffle])
    ordered, ordered_radii = centres[shuffle][order], radii[shuffle][order]
    np.testing.assert_allclose(ordered, centres)  # the thicker end first: the base
    np.testing.assert_allclose(ordered_radii, radii)
    assert arc_length_m(ordered)[-1] < 1.01 * arc_length_m(centres)[-1]


def test_the_junction_decides_the_start_over_the_radii():
    centres, radii = _drooping_branch()
    order = skeleton_order(centres[::-1], radii[::-1] * 0 + 0.01, junction_m=centres[-1] + 0.01)
    np.testing.assert_allclose(centres[::-1][order][0], centres[-1])


def test_tiny_inputs():
    assert order_along_curve(np.zeros((1, 3))).tolist() == [0]
    assert sorted(order_along_curve(np.array([[0, 0, 1.0], [0, 0, 0], [0, 0, 2]])).tolist()) == [0, 1, 2]


def test_tube_offset_is_the_radial_distance_less_the_linear_radius_and_its_sign_says_inside():
    from real2sim.polyline import inside_tube, tube_offset_m

    axis = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.5], [0.0, 0.0, 1.0]])
    radii = np.array([0.05, 0.03, 0.01])  # linear in arc: 0.05 - 0.04 z
    rng = np.random.default_rng(2)
    z = rng.uniform(0.0, 1.0, 500)
    angle, radial = rng.uniform(0, 2 * np.pi, 500), rng.uniform(0.0, 0.1, 500)
    query = np.column_stack([radial * np.cos(angle), radial * np.sin(angle), z])
    expected = radial - (0.05 - 0.04 * z)
    np.testing.assert_allclose(tube_offset_m(axis, radii, query, chunk=64), expected, atol=1e-12)
    np.testing.assert_array_equal(inside_tube(axis, radii, query), expected < 0)
