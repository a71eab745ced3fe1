"""The virtual TLS scanner against geometry whose answer is known: a cylinder, a plate, a wall behind."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from geometry_reference import point_mesh_distances
from real2sim.orchard_scene import SceneMesh, concatenate, cylinder_mesh
from real2sim.raycast import BruteForceCaster, available_engines, make_caster
from real2sim.scanner import (
    ScannerProfile,
    Station,
    edge_beams,
    first_echo,
    footprint_pattern,
    footprint_radius_m,
    scan_station,
    scan_view,
    window_around,
)

QUIET = ScannerProfile(range_noise_sd_m=0.0, beam_divergence_rad=0.0, beam_exit_diameter_m=0.0,
                       angular_step_deg=0.01, min_range_m=0.1)
RADIUS = 0.01
STATION = np.array([0.0, 0.0, 0.0])


# Embree where installed (fast); the brute-force reference otherwise: both are exact to 1e-6 m.
CASTER = (lambda v, t: make_caster(v, t, "embree")) if "embree" in available_engines() else BruteForceCaster


def labelled(vertices, triangles, tree, branch) -> SceneMesh:
    return SceneMesh(vertices, triangles, np.full(len(triangles), tree), np.full(len(triangles), branch))


def target_cylinder(x_m: float = 2.0, sides: int = 96) -> SceneMesh:
    """A vertical 10 mm cylinder, 6 cm tall, x_m in front of the station."""
    vertices, triangles = cylinder_mesh(np.array([x_m, 0.0, -0.03]), np.array([x_m, 0.0, 0.03]), RADIUS, sides)
    return labelled(vertices, triangles, 0, 7)


def plate(x_m: float, half_m: float = 0.2) -> SceneMesh:
    """A square plate facing the station, perpendicular to x."""
    vertices = np.array([[x_m, -half_m, -half_m], [x_m, half_m, -half_m], [x_m, half_m, half_m], [x_m, -half_m, half_m]])
    return labelled(vertices, np.array([[0, 1, 2], [0, 2, 3]]), -1, -1)


def station_over(scene: SceneMesh, margin_deg=0.05) -> Station:
    azimuth, elevation = window_around(STATION, scene.vertices_m.min(0), scene.vertices_m.max(0), margin_deg)
    return Station(0, tuple(STATION), azimuth, elevation)


def scan(scene: SceneMesh, profile: ScannerProfile, seed: int = 0, station: Station | None = None):
    caster = CASTER(scene.vertices_m, scene.triangles)
    normals = np.cross(*(scene.vertices_m[scene.triangles[:, i]] - scene.vertices_m[scene.triangles[:, 0]]
                         for i in (1, 2)))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return scan_station(station or station_over(scene), profile, caster.cast, np.random.default_rng(seed), normals)


def test_cylinder_without_artefacts_gives_points_on_the_surface():
    cylinder = target_cylinder()
    points = scan(cylinder, QUIET)
    assert len(points.points_m) > 500
    assert point_mesh_distances(points.points_m, cylinder.vertices_m, cylinder.triangles).max() < 1e-5  # 0.01 mm
    assert not points.ghost.any()


def test_range_noise_residual_has_the_configured_sd():
    cylinder = target_cylinder()
    exact = scan(cylinder, QUIET)
    noisy = scan(cylinder, replace(QUIET, range_noise_sd_m=0.002), seed=4)
    np.testing.assert_array_equal(noisy.face, exact.face)  # noise moves returns along their beams, nothing else
    residual = np.linalg.norm(noisy.points_m, axis=1) - np.linalg.norm(exact.points_m, axis=1)
    assert abs(residual.std() - 0.002) < 0.0002
    assert abs(residual.mean()) < 0.0002


def test_a_plate_between_station_and_target_removes_the_target():
    cylinder = target_cylinder()
    alone = scan(cylinder, QUIET)
    hidden = scan(concatenate([cylinder, plate(1.0)]), QUIET, station=station_over(cylinder))
    assert (cylinder.face_branch[alone.face] == 7).all() and len(alone.face) > 0
    scene = concatenate([cylinder, plate(1.0)])
    assert (scene.face_branch[hidden.face] == -1).all()


def _closest_approach_to_axis(points_m: np.ndarray, axis_x_m: float) -> np.ndarray:
    """Distance from each beam (station -> point) to the vertical cylinder axis, in the horizontal plane."""
    direction = points_m[:, :2] / np.linalg.norm(points_m[:, :2], axis=1, keepdims=True)
    return np.abs(direction[:, 1] * axis_x_m)  # |direction x (axis_x_m, 0)|: a 2D cross, numpy 2 deprecates


def test_ghost_points_lie_within_one_footprint_of_the_silhouette():
    cylinder, wall = target_cylinder(), plate(2.3)
    scene = concatenate([cylinder, wall])
    profile = replace(QUIET, beam_divergence_rad=0.0003, beam_exit_diameter_m=0.007)
    # A window on the cylinder's middle: its sides are the only silhouette in view.
    sides_only = Station(0, tuple(STATION), (-0.6, 0.6), (-0.5, 0.5))
    points = scan(scene, profile, station=sides_only)
    ghosts = points.points_m[points.ghost]
    assert len(ghosts) > 10, "a footprint straddling a 30 cm depth step must mix"
    range_m = np.linalg.norm(ghosts, axis=1)
    # ghosts float between the cylinder and the wall ...
    assert ((range_m > 2.0 - RADIUS) & (range_m < 2.3)).all()
    # ... and only where the beam passes within one footprint of the silhouette
    from_silhouette = np.abs(_closest_approach_to_axis(ghosts, 2.0) - RADIUS)
    assert (from_silhouette <= footprint_radius_m(profile, np.full(len(ghosts), 2.3)) + 1e-4).all()


def test_no_ghosts_without_divergence():
    scene = concatenate([target_cylinder(), plate(2.3)])
    points = scan(scene, QUIET, station=station_over(target_cylinder(), margin_deg=0.3))
    assert not points.ghost.any()
    range_m = np.linalg.norm(points.points_m, axis=1)
    on_cylinder = range_m < 2.0 + RADIUS + 1e-6
    assert (on_cylinder | (np.abs(points.points_m[:, 0] - 2.3) < 1e-6)).all()  # every return on a surface


def test_labels_name_the_branch_whose_face_was_hit():
    left = target_cylinder()
    vertices, triangles = cylinder_mesh(np.array([2.0, 0.05, -0.03]), np.array([2.0, 0.05, 0.03]), RADIUS, 96)
    right = labelled(vertices, triangles, 0, 9)
    scene = concatenate([left, right])
    points = scan(scene, QUIET)
    branch = scene.face_branch[points.face]
    assert set(branch.tolist()) == {7, 9}
    assert (points.points_m[branch == 9, 1] > 0.025).all() and (points.points_m[branch == 7, 1] < 0.025).all()


def test_same_seed_same_scan_and_other_seed_other_noise():
    scene = concatenate([target_cylinder(), plate(2.3)])
    profile = replace(QUIET, range_noise_sd_m=0.003, beam_divergence_rad=0.0003, beam_exit_diameter_m=0.007)
    station = station_over(target_cylinder(), margin_deg=0.3)
    a, b, c = (scan(scene, profile, seed=s, station=station) for s in (1, 1, 2))
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a.points_m, c.points_m)


def test_grazing_dropout_removes_mostly_the_silhouette_returns():
    cylinder = target_cylinder()
    kept = scan(cylinder, replace(QUIET, grazing_dropout_at_90deg=1.0, grazing_dropout_start_deg=30.0), seed=3)
    full = scan(cylinder, QUIET)
    assert len(kept.points_m) < len(full.points_m)
    lateral = lambda p: np.abs(p[:, 1])  # noqa: E731  distance across the beam from the cylinder's centre line
    assert np.median(lateral(kept.points_m)) < np.median(lateral(full.points_m))


def test_footprint_pattern_is_a_centred_disc_of_unit_radius():
    offsets, weights = footprint_pattern(19)
    assert offsets.shape == (19, 2) and np.allclose(offsets.mean(axis=0), 0, atol=1e-12)
    assert math.isclose(np.linalg.norm(offsets, axis=1).max(), 1.0)
    assert weights[0] == 1.0 and math.isclose(weights.min(), math.exp(-2))


def test_first_echo_merges_near_depths_and_separates_far_ones():
    weights = np.ones(4)
    profile = ScannerProfile(echo_separation_m=0.5, min_return_fraction=0.2, ghost_tolerance_m=0.002,
                             ghost_min_depth_gap_m=0.01)
    ranges = np.array([[2.0, 2.0, 2.3, 2.3],  # 30 cm apart: one echo halfway, a ghost
                       [2.0, 2.0, 3.0, 3.0],  # a metre apart: the first surface, clean
                       [2.0, 2.0, 2.0, 2.0001],  # one surface
                       [np.inf, np.inf, np.inf, 2.0],  # a quarter of the beam: still detected
                       [2.0, 2.0, 2.008, 2.008]])  # 8 mm of curved bark across the footprint: not a ghost
    faces = np.array([[1, 1, 2, 2], [1, 1, 2, 2], [3, 3, 3, 3], [-1, -1, -1, 4], [5, 5, 6, 6]])
    echo, face, ghost = first_echo(ranges, faces, weights, profile)
    np.testing.assert_allclose(echo, [2.15, 2.0, 2.000025, 2.0, 2.004])
    assert ghost.tolist() == [True, False, False, False, False]
    assert face[1] == 1 and face[3] == 4


def test_edge_beams_mark_depth_steps_and_dilate():
    depth = np.full((5, 9), np.inf)
    depth[:, 4] = 2.0
    marked = edge_beams(depth.ravel(), depth.shape, 0.01, reach=1).reshape(depth.shape)
    assert marked[:, 2:7].all() and not marked[:, :2].any() and not marked[:, 7:].any()


def test_scan_view_applies_registration_error_per_station():
    cylinder = target_cylinder()
    stations = [station_over(cylinder), replace(station_over(cylinder), station_id=1)]
    profile = replace(QUIET, angular_step_deg=0.02, registration_translation_sd_m=0.01)
    result = scan_view(stations, profile, cylinder.vertices_m, cylinder.triangles, cylinder.face_tree,
                       cylinder.face_branch, [], CASTER, np.random.default_rng(0))
    first, second = (result.points_m[result.station_id == k] for k in (0, 1))
    assert len(first) == len(second) > 0
    shift = (second - first).mean(axis=0)  # the same beams, each station moved by its own rigid error
    assert np.linalg.norm(shift) > 0.002
    np.testing.assert_allclose(second - first, np.broadcast_to(shift, first.shape), atol=1e-9)


@pytest.mark.parametrize("tip_sd", [0.0, 0.01])
def test_wind_sway_moves_a_branch_rigidly_about_its_junction(tip_sd):
    from real2sim.scanner import SwayGroup, swayed_vertices

    vertices, _ = cylinder_mesh(np.array([0.0, 0.0, 1.0]), np.array([0.5, 0.0, 1.0]), RADIUS, 12)
    group = SwayGroup(np.arange(len(vertices)), np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]), 0.5)
    moved = swayed_vertices(vertices, [group], tip_sd, np.random.default_rng(1))
    pivot = group.pivot_m
    np.testing.assert_allclose(np.linalg.norm(moved - pivot, axis=1), np.linalg.norm(vertices - pivot, axis=1))
    displacement = np.linalg.norm(moved - vertices, axis=1).max()
    assert (displacement == 0) if tip_sd == 0 else (0 < displacement < 0.1)
