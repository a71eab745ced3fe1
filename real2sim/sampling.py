"""Sampling points: from triangle meshes, resampling a cloud to the model input's count, thinning, the scan input."""

from __future__ import annotations

import numpy as np


# A format 3 model's circles are fitted to the scan itself, not to its resample (onnx_export.runtime), and so is
# training's with [train] circles_on_scan: at most this many of a cloud's points (a random subset of more). The
# circle fit holds (batch, skeleton_points, scan_points) arrays; at 8192, 4x the resample, a batch of 16 peaked
# at 0.8 GB and ran 1.3-1.8x the time of the resample alone; at 16384, 1.5 GB and 1.2-2.2x
# (bench/bench_scan_input.py).
MAX_SCAN_POINTS = 8192
# Where a batch's shorter scans are padded to the longest: normalised units, far outside every circle's window
# (the unit ball's), so a padding point weighs 0 and a cloud reads the same alone or in a batch.
SCAN_PADDING = 1000.0


def triangle_areas_m2(vertices_m: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Area (F,) in square metres of each triangle (F, 3) of vertices (V, 3)."""
    a, b, c = (vertices_m[triangles[:, i]] for i in range(3))
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def sample_surface(
    vertices_m: np.ndarray, triangles: np.ndarray, count: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted uniform surface points (count, 3) and the triangle index (count,) of each, grouped by triangle."""
    areas = triangle_areas_m2(vertices_m, triangles)
    total = areas.sum()
    if not total > 0:
        raise ValueError("cannot sample a mesh with zero surface area")
    # Per-triangle counts from one multinomial draw: area-weighted like choice(p=...), several times faster.
    face = np.repeat(np.arange(len(triangles)), rng.multinomial(count, areas / total))
    u, v = rng.random(count), rng.random(count)
    flip = u + v > 1  # fold the unit square onto the triangle so the density stays uniform
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    weights = np.column_stack([1 - u - v, u, v])
    return np.einsum("kc,kcd->kd", weights, vertices_m[triangles[face]]), face


def resample_indices(n: int, points: int, rng: np.random.Generator) -> np.ndarray:
    """Indices (points,) into a cloud of n >= 1 points (the one rule of training and the ONNX runtime).

    n >= points: a random subset without replacement. n < points: every point once plus
    ``points - n`` random repeats of them (with replacement), in shuffled order. Repeats, not
    zero padding (the published loader's choice): zeros would be fake points at the frame's
    origin, which after normalisation sit inside the branch and bias the encoder; a repeated
    point adds no geometry that is not there.
    """
    if n < 1:
        raise ValueError(f"cannot resample a cloud of {n} points")
    if n >= points:
        return rng.choice(n, size=points, replace=False)
    idx = np.concatenate([np.arange(n), rng.integers(0, n, size=points - n)])
    return rng.permutation(idx)


def voxel_thin_indices(points_m: np.ndarray, voxel_m: float, rng: np.random.Generator) -> np.ndarray:
    """Sorted indices (K,) of one point drawn at random from each occupied voxel (edge voxel_m, metres) of a cloud
    (N, 3): the cloud as a sparser scanner, or a farther one, would have sampled the same surface."""
    if not voxel_m > 0:
        raise ValueError(f"voxel_m must be > 0, got {voxel_m}")
    points = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    voxel = np.floor((points - points.min(axis=0)) / voxel_m).astype(np.int64)  # from the corner: no overflow
    order = rng.permutation(len(points))
    _, first = np.unique(voxel[order], axis=0, return_index=True)
    return np.sort(order[first])


def scan_subset_indices(n: int, rng: np.random.Generator, max_points: int = MAX_SCAN_POINTS) -> np.ndarray:
    """Sorted indices (min(n, max_points),) of a scan's points that its circles are fitted to: all, or a random
    max_points of more."""
    if n <= max_points:
        return np.arange(n)
    return np.sort(rng.choice(n, size=max_points, replace=False))


def padded_scans(scans: list[np.ndarray]) -> np.ndarray:
    """(S_i, 3) scans -> (len, max S_i, 3) float32, each padded with SCAN_PADDING points (which weigh 0 in every
    circle)."""
    batch = np.full((len(scans), max(len(scan) for scan in scans), 3), SCAN_PADDING, dtype=np.float32)
    for row, scan in enumerate(scans):
        batch[row, :len(scan)] = scan
    return batch
