"""Voxel thinning (real2sim.sampling.voxel_thin_indices) against a per-voxel brute-force reading."""

import numpy as np
import pytest

from real2sim.sampling import voxel_thin_indices


def _voxels_brute_force(points, voxel_m):
    corner = points.min(axis=0)
    voxels = {}
    for index, point in enumerate(points):
        key = tuple(int(np.floor(c)) for c in (point - corner) / voxel_m)
        voxels.setdefault(key, []).append(index)
    return voxels


@pytest.mark.parametrize("offset_m", [0.0, 4.5e5])  # a georeferenced cloud: easting-sized coordinates
def test_one_point_from_every_occupied_voxel(offset_m):
    rng = np.random.default_rng(3)
    points = rng.normal(scale=0.05, size=(3000, 3)) + offset_m
    kept = voxel_thin_indices(points, 0.01, np.random.default_rng(0))
    voxels = _voxels_brute_force(points, 0.01)
    assert len(kept) == len(voxels) < len(points)
    assert np.all(np.diff(kept) > 0)
    for members in voxels.values():
        assert len(set(members) & set(kept.tolist())) == 1


def test_the_point_kept_in_a_voxel_is_drawn_at_random():
    points = np.array([[0.001 * i, 0.0, 0.0] for i in range(10)])  # ten points in one 1 cm voxel
    picks = {int(voxel_thin_indices(points, 0.01, np.random.default_rng(seed))[0]) for seed in range(40)}
    assert len(picks) >= 6


def test_spacing_follows_the_voxel_edge():
    # A 0.2 x 0.2 m sheet sampled every mm, thinned by 5 mm voxels, keeps about one point per 25 mm^2.
    grid = np.stack(np.meshgrid(np.arange(0, 0.2, 0.001), np.arange(0, 0.2, 0.001)), -1).reshape(-1, 2)
    sheet = np.column_stack([grid, np.zeros(len(grid))])
    kept = voxel_thin_indices(sheet, 0.005, np.random.default_rng(0))
    assert len(kept) == 40 * 40


def test_refuses_a_voxel_edge_that_is_not_positive():
    with pytest.raises(ValueError, match="voxel_m"):
        voxel_thin_indices(np.zeros((4, 3)), 0.0, np.random.default_rng(0))
    assert len(voxel_thin_indices(np.zeros((0, 3)), 0.01, np.random.default_rng(0))) == 0


def test_the_scan_subset_is_every_point_or_a_sorted_random_subset_and_padding_fills_a_batch():
    from real2sim.sampling import SCAN_PADDING, padded_scans, scan_subset_indices

    assert scan_subset_indices(5, np.random.default_rng(0), max_points=8).tolist() == [0, 1, 2, 3, 4]
    picked = scan_subset_indices(100, np.random.default_rng(0), max_points=10)
    assert len(set(picked.tolist())) == 10 and np.all(np.diff(picked) > 0)
    assert picked.tolist() == scan_subset_indices(100, np.random.default_rng(0), max_points=10).tolist()
    batch = padded_scans([np.ones((2, 3)), np.zeros((4, 3))])
    assert batch.shape == (2, 4, 3) and batch.dtype == np.float32
    assert np.all(batch[0, :2] == 1) and np.all(batch[0, 2:] == SCAN_PADDING) and np.all(batch[1] == 0)
