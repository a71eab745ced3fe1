"""Unit sanity of point clouds: branch clouds are metres, and one that spans tens of metres was not."""

from __future__ import annotations

import numpy as np

UNIT_SCALES_TO_M = {"m": 1.0, "cm": 0.01, "mm": 0.001}
# A primary branch of an orchard tree is under 3 m long; a cloud of one spanning more is in other units
# (millimetres make a 40 cm branch 400 "m" long) or holds more than one branch.
MAX_BRANCH_EXTENT_M = 10.0


def branch_units_problem(points_m: np.ndarray, max_extent_m: float = MAX_BRANCH_EXTENT_M) -> str | None:
    """Why a branch cloud (N, 3) cannot be in metres (its bounding-box diagonal is over max_extent_m), or None."""
    points = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0:
        return None
    extent = float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))
    if extent > max_extent_m:
        return (f"spans {extent:.1f} m, more than a branch ({max_extent_m:g} m): are its coordinates millimetres "
                f"or centimetres? Import it again with that unit")
    return None


def median_point_spacing_m(points_m: np.ndarray, sample: int = 512, seed: int = 0) -> float:
    """The median distance (m) from up to `sample` of a cloud's points (N, 3) to their nearest other point; NaN
    under 2 points (the sample is seeded, so a cloud reads the same each time)."""
    points = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    if len(points) < 2:
        return float("nan")
    points = points - points.mean(axis=0)  # about the centre, |a|^2 - 2ab + |b|^2 keeps sub-millimetre spacings
    norms = np.einsum("ij,ij->i", points, points)
    picked = np.random.default_rng(seed).choice(len(points), min(sample, len(points)), replace=False)
    nearest = np.empty(len(picked))
    for start in range(0, len(picked), 64):  # 64 x N distances at a time: bounded memory on a million points
        index = picked[start:start + 64]
        squared = norms[index, None] - 2.0 * points[index] @ points.T + norms[None, :]
        squared[np.arange(len(index)), index] = np.inf
        nearest[start:start + 64] = squared.min(axis=1)
    return float(np.sqrt(max(float(np.median(nearest)), 0.0)))
