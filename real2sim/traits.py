"""Branch traits (DESIGN 4.4, 6): diameter, crotch angle, length, height of one branch cloud, AppleQSM's way.

    python -m real2sim.traits CLOUDS... [--trunk TRUNK_CLOUD | --trunk-spheres QSM.csv] --out traits.csv

Method (AppleQSM, suptimq/AppleQSM):

* skeleton: given, or estimated from the cloud (points ordered along the principal
  direction from the junction end, a robust circle per 1 cm bin, then refined with slices
  along the local tangent), resampled every ``spacing_m`` from the junction;
* radius per skeleton point: slices 2 mm thick along the local axis within +-5 mm of it,
  a CPC circle per slice (centre minimising mean|p - c| + lambda Var|p - c| / mean|p - c|,
  after a robust algebraic start and rejection of points off the circle), radius = mean
  distance; a RANSAC line through the slice centres keeps the inliers; the skeleton
  point's radius is the median inlier radius;
* radii of 0, above half the local trunk radius, or of skeleton points still inside the
  trunk are rejected; a penalised (Whittaker) smoothing of radius and centres from the
  junction is resampled; diameter = 2 x median radius of the first 5 measured samples;
* crotch angle: trunk axis = RANSAC line over trunk centres within 0.2 m of the branch's z
  range, the WHOLE vector turned to point up (the published code flips only its z
  component, which is wrong for a leaning trunk); branch direction = median over 4
  sliding windows of 4 points along the first 7 spline samples; angle = atan2(|t x b|, t . b);
* length: polyline length from the junction to the tip; height: junction z minus the
  lowest trunk centre z.

Where the trunk is known (points, or an axis with radii), cloud points within the trunk
surface (plus a margin) are dropped first: a sample cloud carries the trunk patch around
its junction. A trait that cannot be measured is None with a reason in ``reasons``;
nothing is ever a silent NaN. numpy only (runs inside Blender).
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import re
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .atomic import atomic_write_bytes
from .polyline import arc_length_m, interpolate_at_arc, nearest_on_polyline

__all__ = [
    "TraitOptions",
    "BranchTraits",
    "TrunkAxis",
    "TrunkDiameter",
    "fit_circle_cpc",
    "ransac_line",
    "whittaker_smooth",
    "trunk_axis_from_points",
    "trunk_axis_from_centres",
    "estimate_skeleton",
    "density_filter",
    "measure_branch",
    "median_traits",
    "measure_completion",
    "scan_and_completion_traits",
    "blended_angle",
    "SCAN_FIRST_ANGLE_WEIGHT",
    "scan_diameter_if_thick",
    "without_diameter",
    "skeleton_diameter_mm",
    "with_skeleton_diameter",
    "skeleton_diameter_reading",
    "trunk_axis_of",
    "measure_readings",
    "trunk_diameter_mm",
    "ids_from_path",
    "write_traits_csv",
    "add_branch_cloud_arguments",
    "branch_cloud_inputs",
    "branch_points",
    "main",
]

_RING = np.column_stack([np.cos(np.linspace(0, 2 * np.pi, 24, endpoint=False)),
                         np.sin(np.linspace(0, 2 * np.pi, 24, endpoint=False))])  # unit circle samples (24, 2)
TRAITS = ("diameter_mm", "crotch_angle_deg", "length_cm", "height_cm")
# A scan-first crotch angle, where the scan and the median of its mirrored completions both read one, is their
# mean: the two readings' errors are nearly independent (correlation -0.09 to 0.36), so the mean reads 0.91x,
# 0.89x and 0.74x the scan's error on the bundled model's validation, test and 20 unseen trees (weights 0.25
# and 1/3 read within 0.05 degrees of it on validation; one completion's mean 1.13x; docs/training.md, session 45).
# Branches of 20 mm and over, whose dense scans read the angle well, are the exception (1.14x on 159 of them,
# session 46); keeping the scan's angle where the skeleton reads 20 mm or more cost fb36's unseen trees 0.08
# degrees, so the mean stands for all.
SCAN_FIRST_ANGLE_WEIGHT = 0.5
CSV_COLUMNS = ("tree_id", "branch_id", *TRAITS, "notes")


# appleqsm: AppleQSM's median of the first samples; base: the radius profile's line extrapolated to the trunk surface.
DIAMETER_METHODS = ("appleqsm", "base")


@dataclass(frozen=True)
class TraitOptions:
    """Every knob of the characterizer; defaults are AppleQSM's where it states one (lengths in metres)."""

    slice_thickness_m: float = 0.002  # AppleQSM: 2 mm slices
    slice_half_window_m: float = 0.005  # slices within +-5 mm of each skeleton point
    spacing_m: float = 0.01  # skeleton / spline sample spacing
    cpc_lambda: float = 1000.0  # weight of the variance term (dimensionless: Var is divided by the mean distance)
    density_voxel_m: float = 0.005  # ghost filter: voxel size of the neighbourhood count
    density_fraction: float = 0.1  # ... a point is a ghost below this fraction of the median count
    cpc_iterations: int = 8
    min_slice_points: int = 8
    min_arc_coverage_deg: float = 90.0  # a slice must see at least this much of its circle
    ransac_iterations: int = 64
    ransac_tolerance_m: float = 0.0015  # slice centres this close to the RANSAC line are inliers
    smoothing: float = 2.0  # Whittaker penalty on second differences (per sample)
    base_samples: int = 5  # diameter = 2 x median radius of the first 5 samples
    min_radius_m: float = 0.0005  # "radius 0": below this a fit is noise
    max_trunk_radius_fraction: float | None = 0.5  # reject radii above half the trunk radius (None: keep all)
    trunk_margin_m: float = 0.003  # points within trunk radius + this are trunk, not branch
    trunk_margin_fraction: float = 0.1  # ... or + this fraction of the trunk radius, whichever is larger
    trunk_window_m: float = 0.2  # trunk centres within 0.2 m of the branch's z range
    trunk_slice_m: float = 0.02  # trunk slices (trunk clouds are sparser per mm than branches)
    trunk_step_m: float = 0.01
    direction_points: int = 7  # first 7 spline samples
    direction_window: int = 4  # 4 sliding windows of 4 points
    min_points: int = 20
    seed: int = 0
    diameter_method: str = "appleqsm"  # one of DIAMETER_METHODS


@dataclass
class TrunkAxis:
    """A trunk as centres (T, 3) from bottom or top, metres, with radii (T,) or None."""

    centres_m: np.ndarray
    radii_m: np.ndarray | None = None
    source: str = "axis"


@dataclass
class BranchTraits:
    """Traits of one branch; a None trait has its reason in ``reasons``; ``method`` says what was used."""

    diameter_mm: float | None = None
    crotch_angle_deg: float | None = None
    length_cm: float | None = None
    height_cm: float | None = None
    reasons: dict[str, str] = field(default_factory=dict)
    method: dict[str, str] = field(default_factory=dict)
    junction_m: np.ndarray | None = None  # (3,) the junction, input frame
    direction: np.ndarray | None = None  # (3,) unit branch direction at the base
    polyline_m: np.ndarray | None = None  # (K, 3) smoothed skeleton from the junction to the tip
    radii_m: np.ndarray | None = None  # (K,) smoothed radius per polyline sample, NaN where not measured
    diameter_arc_m: float | None = None  # arc from the junction at the middle of the diameter samples
    filled_from: dict[str, str] = field(default_factory=dict)  # trait -> the cloud it came from (fill_unmeasured)

    def unmeasured(self) -> list[str]:
        """The names of the traits that could not be measured."""
        return [name for name in TRAITS if getattr(self, name) is None]

    def row(self) -> dict:
        """The four traits (None where unmeasured) and notes: the reasons, then where each filled trait came from."""
        out = {name: getattr(self, name) for name in TRAITS}
        notes = [f"{k}: {v}" for k, v in self.reasons.items()]
        notes += [f"{k}: {self.method[k]}" for k in self.filled_from]
        out["notes"] = "; ".join(notes)
        return out


@dataclass(frozen=True)
class TrunkDiameter:
    """Trunk diameter (mm) at a height above the trunk's lowest point, or None and the reason."""

    diameter_mm: float | None
    height_m: float
    reason: str = ""


# --------------------------------------------------------------------------- small geometry

def _unit(v: np.ndarray) -> np.ndarray:
    """v / |v| along the last axis (zero vectors stay zero)."""
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.divide(v, n, out=np.zeros_like(v, dtype=np.float64), where=n > 0)


def _plane_basis(direction: np.ndarray) -> np.ndarray:
    """Two unit vectors (2, 3) spanning the plane perpendicular to a unit direction (3,)."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(direction[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = _unit(np.cross(direction, helper))
    return np.stack([u, np.cross(direction, u)])


def _principal_direction(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Unit principal direction (3,) of points (n, 3) and the spread (std, metres) along it."""
    centred = points - points.mean(axis=0)
    _, s, vt = np.linalg.svd(centred, full_matrices=False)
    return vt[0], float(s[0] / math.sqrt(max(len(points), 1)))


def _points_to_line(points: np.ndarray, origin: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """Distances (n,) of points (n, 3) from a line through origin (3,) along unit direction (3,)."""
    rel = points - origin
    return np.linalg.norm(rel - np.outer(rel @ direction, direction), axis=1)


# --------------------------------------------------------------------------- circle fit (CPC)

def _kasa(p: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, float] | None:
    """Weighted algebraic circle (centre (2,), radius) through 2-D points (n, 2), or None if degenerate."""
    a = np.column_stack([p, np.ones(len(p))]) * w[:, None]
    b = (p * p).sum(axis=1) * w
    sol, _, rank, _ = np.linalg.lstsq(a, b, rcond=None)
    if rank < 3:
        return None
    centre = sol[:2] / 2.0
    r2 = sol[2] + centre @ centre
    return (centre, math.sqrt(r2)) if r2 > 0 else None


def _cpc_objective(p: np.ndarray, c: np.ndarray, lam: float) -> float:
    d = np.linalg.norm(p - c, axis=1)
    mean = d.mean()
    return float(mean + lam * d.var() / max(mean, 1e-12))


def _cpc_refine(p: np.ndarray, c: np.ndarray, lam: float, iterations: int) -> np.ndarray:
    """Gauss-Newton steps with backtracking on mean|p - c| + lam Var|p - c| / mean|p - c| (2-D)."""
    best = _cpc_objective(p, c, lam)
    for _ in range(iterations):
        rel = p - c
        d = np.maximum(np.linalg.norm(rel, axis=1), 1e-12)
        u = rel / d[:, None]
        mean = d.mean()
        jac = -(u - u.mean(axis=0))  # d(d_i - mean d)/dc
        e = d - mean
        k = 2.0 * lam / (mean * len(p))
        grad = -u.mean(axis=0) + k * (jac.T @ e)
        hess = k * (jac.T @ jac) + 1e-9 * np.eye(2)
        try:
            step = -np.linalg.solve(hess, grad)
        except np.linalg.LinAlgError:
            break
        for _ in range(8):  # backtracking: the mean term is not quadratic
            trial = c + step
            value = _cpc_objective(p, trial, lam)
            if value < best:
                c, best = trial, value
                break
            step = step / 2.0
        else:
            break
        if np.linalg.norm(step) < 1e-7:
            break
    return c


def _arc_coverage_deg(p: np.ndarray, c: np.ndarray) -> float:
    """How much of the circle (degrees) the points (n, 2) around c (2,) cover: 360 minus the largest gap."""
    angles = np.sort(np.arctan2(p[:, 1] - c[1], p[:, 0] - c[0]))
    gaps = np.diff(np.concatenate([angles, angles[:1] + 2 * math.pi]))
    return float(360.0 - math.degrees(gaps.max()))


def _circle_consensus(p: np.ndarray, trials: int = 40) -> np.ndarray | None:
    """0/1 weights (n,) of the largest set near one 3-point circle (RANSAC start), or None for a collinear set.

    The inlier band is 5 % of the radius (at least 0.3 mm), so noise wider than that only
    shrinks the start set; the Tukey iterations after it take the rest back in. All trials'
    circles are scored at once; the triples are drawn one per trial, as a loop over trials would.
    """
    rng = np.random.default_rng(len(p))
    extent = float(np.ptp(p, axis=0).max())
    a, b, c = np.moveaxis(p[np.array([rng.choice(len(p), 3, replace=False) for _ in range(trials)])], 1, 0)
    d = 2.0 * (a[:, 0] * (b[:, 1] - c[:, 1]) + b[:, 0] * (c[:, 1] - a[:, 1]) + c[:, 0] * (a[:, 1] - b[:, 1]))
    valid = np.abs(d) >= 1e-18
    d = np.where(valid, d, 1.0)
    sa, sb, sc = (a * a).sum(axis=1), (b * b).sum(axis=1), (c * c).sum(axis=1)
    centres = np.column_stack([sa * (b[:, 1] - c[:, 1]) + sb * (c[:, 1] - a[:, 1]) + sc * (a[:, 1] - b[:, 1]),
                               sa * (c[:, 0] - b[:, 0]) + sb * (a[:, 0] - c[:, 0]) + sc * (b[:, 0] - a[:, 0])])
    centres /= d[:, None]
    radii = np.linalg.norm(a - centres, axis=1)
    valid &= radii <= extent  # a near-straight arc: no real circle
    near = np.abs(np.linalg.norm(p[None, :, :] - centres[:, None, :], axis=2) - radii[:, None]) <= np.maximum(
        0.05 * radii, 3e-4)[:, None]
    counts = np.where(valid, near.sum(axis=1), 0)
    best = int(np.argmax(counts))  # the first trial with the most, as a strict > over the trials keeps
    if counts[best] < 3:
        return None if _kasa(p, np.ones(len(p))) is None else np.ones(len(p))
    return near[best].astype(np.float64)


def fit_circle_cpc(points_2d: np.ndarray, lam: float = 1000.0, iterations: int = 8, min_points: int = 8,
                   min_coverage_deg: float = 90.0) -> tuple[np.ndarray, float, np.ndarray] | None:
    """Robust CPC circle of 2-D points (n, 2) metres: (centre (2,), radius = mean inlier distance, inlier mask (n,)).

    A Tukey-reweighted algebraic fit gives the start and drops points off the circle
    (ghosts, sub-branch pieces, noise tails); CPC then refines the centre on the inliers.
    None when too few points, a collinear set, or less than min_coverage_deg of arc.
    """
    p = np.asarray(points_2d, dtype=np.float64)
    if len(p) < min_points:
        return None
    w = _circle_consensus(p)
    if w is None:
        return None
    fit = None
    for _ in range(6):
        fit = _kasa(p, w)
        if fit is None:
            return None
        centre, radius = fit
        resid = np.linalg.norm(p - centre, axis=1) - radius
        scale = max(1.4826 * np.median(np.abs(resid[w > 0])), 1e-4 * max(radius, 1e-3))
        t = resid / (4.685 * scale)
        w = np.where(np.abs(t) < 1, (1 - t * t) ** 2, 0.0)
        if (w > 0).sum() < min_points:
            return None
    inliers = w > 0
    q = p[inliers]
    centre = _cpc_refine(q, fit[0], lam, iterations)
    if _arc_coverage_deg(q, centre) < min_coverage_deg:
        return None
    d = np.linalg.norm(q - centre, axis=1)
    return centre, float(d.mean()), inliers


# --------------------------------------------------------------------------- RANSAC line, smoothing

def ransac_line(points: np.ndarray, tolerance_m: float, iterations: int = 64,
                rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """RANSAC line through points (k, 3): (point (3,), unit direction (3,), inlier mask (k,)); None if degenerate.

    The line is refitted (PCA) to the best consensus set; a single point or a set with no
    extent has no line.
    """
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < 2:
        return None
    rng = rng if rng is not None else np.random.default_rng(0)
    best = None
    pairs = [(i, j) for i in range(len(pts)) for j in range(i + 1, len(pts))]
    if len(pairs) > iterations:
        pick = rng.choice(len(pairs), iterations, replace=False)
        pairs = [pairs[k] for k in pick]
    for i, j in pairs:
        d = pts[j] - pts[i]
        n = np.linalg.norm(d)
        if n < 1e-9:
            continue
        inl = _points_to_line(pts, pts[i], d / n) <= tolerance_m
        count = int(inl.sum())
        if best is None or count > best[0]:
            best = (count, inl)
    if best is None:
        return None
    inl = best[1]
    sel = pts[inl]
    direction, spread = _principal_direction(sel)
    if spread < 1e-9:
        return None
    return sel.mean(axis=0), direction, inl


def whittaker_smooth(values: np.ndarray, weights: np.ndarray | None = None, lam: float = 2.0) -> np.ndarray:
    """Penalised smoothing of evenly spaced samples (n,) or (n, d): minimises sum w (y - z)^2 + lam sum (D2 z)^2.

    Zero weights mark missing samples (they are interpolated, or extrapolated linearly at
    the ends). A discrete cubic smoothing spline; n x n dense solve, fine for n of hundreds.
    """
    y = np.asarray(values, dtype=np.float64)
    n = len(y)
    w = np.ones(n) if weights is None else np.asarray(weights, dtype=np.float64)
    y = np.where(w.reshape((-1,) + (1,) * (y.ndim - 1)) > 0, y, 0.0)
    if n < 3:
        return y.copy()
    d2 = np.diff(np.eye(n), 2, axis=0)
    a = np.diag(w) + lam * d2.T @ d2
    rhs = y * w.reshape((-1,) + (1,) * (y.ndim - 1))
    return np.linalg.solve(a, rhs)


# --------------------------------------------------------------------------- trunk

def _orient_up(direction: np.ndarray) -> np.ndarray:
    """Reverse the WHOLE vector when it points down (not only its z component: the published bug)."""
    return -direction if direction[2] < 0 else direction


def trunk_axis_from_centres(centres_m: np.ndarray, radii_m: np.ndarray | None = None) -> TrunkAxis:
    """A trunk axis from its centres (T, 3) in any order along it, and optional radii (T,)."""
    centres = np.asarray(centres_m, dtype=np.float64).reshape(-1, 3)
    radii = None if radii_m is None else np.asarray(radii_m, dtype=np.float64).reshape(-1)
    return TrunkAxis(centres, radii, "axis")


def trunk_axis_from_points(points_m: np.ndarray, options: TraitOptions = TraitOptions()) -> TrunkAxis:
    """Trunk centres and radii from a trunk cloud (M, 3): robust circles in slices along its principal direction.

    Levels run from the cloud's lowest end upward every trunk_step_m; each uses the points
    within trunk_slice_m / 2 of it (the lowest level sees only the half above it, so the
    lowest centre sits at the trunk's bottom).
    """
    pts = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    if len(pts) < options.min_points:
        return TrunkAxis(np.zeros((0, 3)), np.zeros(0), "points")
    axis, _ = _principal_direction(pts)
    axis = _orient_up(axis)
    basis = _plane_basis(axis)
    h = pts @ axis
    flat = pts @ basis.T
    centres, radii = [], []
    for level in np.arange(h.min(), h.max() + 1e-9, options.trunk_step_m):
        sel = np.abs(h - level) <= options.trunk_slice_m / 2
        fit = fit_circle_cpc(flat[sel], options.cpc_lambda, options.cpc_iterations, options.min_slice_points,
                             options.min_arc_coverage_deg)
        if fit is None:
            continue
        c2, r, _ = fit
        centres.append(level * axis + c2 @ basis)
        radii.append(r)
    return TrunkAxis(np.array(centres).reshape(-1, 3), np.array(radii), "points")


def _trunk_radius_near(trunk: TrunkAxis, point: np.ndarray) -> float | None:
    """Median trunk radius over centres within 5 cm (along the axis) of the one nearest a point."""
    if trunk.radii_m is None or len(trunk.radii_m) == 0:
        return None
    d = np.linalg.norm(trunk.centres_m - point, axis=1)
    near = np.abs(d - d.min()) < 0.05
    return float(np.median(trunk.radii_m[near]))


def _trunk_distance(trunk: TrunkAxis, points: np.ndarray) -> np.ndarray:
    """Distance (n,) of points (n, 3) from the trunk polyline (or its single centre)."""
    if len(trunk.centres_m) == 1:
        return np.linalg.norm(points - trunk.centres_m[0], axis=1)
    return nearest_on_polyline(_ordered_bottom_up(trunk.centres_m), points)[2]


def _ordered_bottom_up(centres: np.ndarray) -> np.ndarray:
    """Trunk centres ordered along the trunk's principal direction, upward (input order does not matter)."""
    if len(centres) < 2:
        return centres
    axis, _ = _principal_direction(centres)
    return centres[np.argsort(centres @ _orient_up(axis), kind="stable")]


def _trunk_radius_at(trunk: TrunkAxis, points: np.ndarray) -> np.ndarray | None:
    """Trunk radius (n,) at the nearest trunk axis position of each point, or None without radii."""
    if trunk.radii_m is None or len(trunk.radii_m) != len(trunk.centres_m) or len(trunk.centres_m) == 0:
        return None
    if len(trunk.centres_m) == 1:
        return np.full(len(points), float(trunk.radii_m[0]))
    axis, _ = _principal_direction(trunk.centres_m)
    order = np.argsort(trunk.centres_m @ _orient_up(axis), kind="stable")
    line, radii = trunk.centres_m[order], trunk.radii_m[order]
    _, arc, _ = nearest_on_polyline(line, points)
    return interpolate_at_arc(line, radii, arc)


# --------------------------------------------------------------------------- skeleton

def _slice_radius(points: np.ndarray, centre: np.ndarray, tangent: np.ndarray, reach_m: float,
                  options: TraitOptions, rng: np.random.Generator, blocked=None) -> tuple[np.ndarray, float] | None:
    """AppleQSM's per-skeleton-point fit: slices along the tangent, CPC circles, RANSAC line, median inlier radius.

    blocked(points (k, 3)) -> mask says which places lie in the trunk: a slice whose circle
    reaches there was cut by the trunk and is not used. Returns (refined centre (3,),
    radius) or None when fewer than 2 slices give a circle.
    """
    rel = points - centre
    along = rel @ tangent
    basis = _plane_basis(tangent)
    half = options.slice_half_window_m
    near = (np.abs(along) <= half + options.slice_thickness_m) & (np.linalg.norm(rel - np.outer(along, tangent), axis=1) <= reach_m)
    rel, along = rel[near], along[near]
    flat = rel @ basis.T
    centres, radii = [], []
    for offset in np.arange(-half, half + 1e-9, options.slice_thickness_m):
        sel = np.abs(along - offset) <= options.slice_thickness_m / 2
        fit = fit_circle_cpc(flat[sel], options.cpc_lambda, options.cpc_iterations, options.min_slice_points,
                             options.min_arc_coverage_deg)
        if fit is None:
            continue
        c2, r, _ = fit
        c3 = centre + offset * tangent + c2 @ basis
        if blocked is not None and blocked(c3 + r * (_RING @ basis)).any():
            continue
        centres.append(c3)
        radii.append(r)
    if len(centres) < 2:
        return None
    centres, radii = np.array(centres), np.array(radii)
    line = ransac_line(centres, max(options.ransac_tolerance_m, 0.1 * float(np.median(radii))),
                       options.ransac_iterations, rng)
    keep = line[2] if line is not None else np.ones(len(radii), dtype=bool)
    if keep.sum() < 2:
        return None
    return np.median(centres[keep], axis=0), float(np.median(radii[keep]))


def _coarse_skeleton(points: np.ndarray, base_hint: np.ndarray | None, options: TraitOptions) -> np.ndarray | None:
    """Robust circle centres (S, 3) of bins along the principal direction, from the end nearer base_hint."""
    direction, spread = _principal_direction(points)
    if spread < 1e-4:
        return None
    t = (points - points.mean(axis=0)) @ direction
    if base_hint is not None:
        lo_end = points[t <= np.quantile(t, 0.02)].mean(axis=0)
        hi_end = points[t >= np.quantile(t, 0.98)].mean(axis=0)
        if np.linalg.norm(hi_end - base_hint) < np.linalg.norm(lo_end - base_hint):
            direction, t = -direction, -t
    basis = _plane_basis(direction)
    flat = points @ basis.T
    mean = points.mean(axis=0)
    centres = []
    for level in np.arange(t.min() + options.spacing_m / 2, t.max(), options.spacing_m):
        sel = np.abs(t - level) <= options.spacing_m / 2
        fit = fit_circle_cpc(flat[sel], options.cpc_lambda, options.cpc_iterations, options.min_slice_points,
                             options.min_arc_coverage_deg)
        if fit is not None:
            c = mean + level * direction
            c = c - (c @ basis.T) @ basis + fit[0] @ basis  # replace the in-plane part by the circle centre
            centres.append(c)
    return np.array(centres) if len(centres) >= 2 else None


def _resample(points: np.ndarray, spacing_m: float) -> np.ndarray:
    """A polyline (n, 3) resampled every spacing_m from its first point (the last sample is the end; n >= 2)."""
    s = arc_length_m(points)
    arc = np.arange(0.0, s[-1], spacing_m)
    # A last gap under a quarter spacing merges into the end, unless that would leave the start alone.
    keep_last = s[-1] - arc[-1] > spacing_m * 0.25 or len(arc) == 1
    arc = np.append(arc, s[-1]) if keep_last else np.append(arc[:-1], s[-1])
    return interpolate_at_arc(points, points, arc)


def _tangents(points: np.ndarray) -> np.ndarray:
    """Unit tangents (n, 3) of a polyline by central differences."""
    g = np.gradient(points, axis=0)
    return _unit(g)


def estimate_skeleton(points_m: np.ndarray, base_hint_m: np.ndarray | None = None,
                      options: TraitOptions = TraitOptions()) -> np.ndarray | None:
    """Skeleton centres (S, 3) from a branch cloud (N, 3), spaced options.spacing_m, starting at the end nearer base_hint.

    Coarse robust circle centres of bins along the principal direction, smoothed, then
    each refined by slices along the local tangent. None if the cloud has no extent.
    """
    pts = np.asarray(points_m, dtype=np.float64)
    coarse = _coarse_skeleton(pts, base_hint_m, options)
    if coarse is None:
        return None
    smooth = whittaker_smooth(coarse, lam=options.smoothing * 4)
    line = _resample(smooth, options.spacing_m) if arc_length_m(smooth)[-1] > options.spacing_m else smooth
    return line


# --------------------------------------------------------------------------- the characterizer

def _branch_direction(samples: np.ndarray, options: TraitOptions) -> np.ndarray | None:
    """Median over sliding windows of unit directions along the first spline samples (k, 3)."""
    first = samples[: options.direction_points]
    win = options.direction_window
    if len(first) < 2:
        return None
    win = min(win, len(first))
    dirs = np.array([first[i + win - 1] - first[i] for i in range(len(first) - win + 1)])
    dirs = _unit(dirs)
    b = _unit(np.median(dirs, axis=0))
    return b if np.linalg.norm(b) > 0 else None


def _closest_on_line(p0: np.ndarray, d0: np.ndarray, p1: np.ndarray, d1: np.ndarray) -> np.ndarray:
    """The point on line (p1, d1) closest to line (p0, d0); unit directions."""
    w = p0 - p1
    b = d0 @ d1
    denom = 1.0 - b * b
    if denom < 1e-9:  # parallel: the foot of p0
        return p1 + (w @ d1) * d1
    t1 = ((w @ d1) - b * (w @ d0)) / denom
    return p1 + t1 * d1


def _local_trunk_line(trunk: TrunkAxis, z_lo: float, z_hi: float, options: TraitOptions,
                      rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray] | str:
    """RANSAC trunk line (point, upward unit direction) over centres within trunk_window_m of [z_lo, z_hi], or a reason."""
    c = trunk.centres_m
    sel = (c[:, 2] >= z_lo - options.trunk_window_m) & (c[:, 2] <= z_hi + options.trunk_window_m)
    if sel.sum() < 2:
        return f"{int(sel.sum())} trunk centre(s) within {options.trunk_window_m:g} m of the branch's z range; need 2"
    r = trunk.radii_m[sel] if trunk.radii_m is not None and len(trunk.radii_m) == len(c) else None
    tol = max(0.005, 0.25 * float(np.median(r))) if r is not None else 0.005
    line = ransac_line(c[sel], tol, options.ransac_iterations * 2, rng)
    if line is None:
        return "trunk centres near the branch are all at one point (degenerate line)"
    return line[0], _orient_up(line[1])


def _cannot(traits: BranchTraits, reason: str, names=TRAITS) -> BranchTraits:
    for name in names:
        if getattr(traits, name) is None:
            traits.reasons.setdefault(name, reason)
    return traits


def trunk_axis_of(trunk_points, trunk_axis, trunk_radii, options: TraitOptions = TraitOptions()) -> TrunkAxis | None:
    """measure_branch's trunk from its trunk arguments: the axis (a TrunkAxis, or centres with radii), else the
    trunk cloud's fitted axis, else None."""
    if trunk_axis is not None:
        return trunk_axis if isinstance(trunk_axis, TrunkAxis) else trunk_axis_from_centres(trunk_axis, trunk_radii)
    if trunk_points is not None:
        return trunk_axis_from_points(trunk_points, options)
    return None


def measure_branch(points_m: np.ndarray, skeleton_centres_m: np.ndarray | None = None,
                   skeleton_radii_m: np.ndarray | None = None, *, trunk_points_m: np.ndarray | None = None,
                   trunk_axis_m: np.ndarray | TrunkAxis | None = None, trunk_radii_m: np.ndarray | None = None,
                   junction_m: np.ndarray | None = None, options: TraitOptions = TraitOptions()) -> BranchTraits:
    """Traits of one branch cloud (N, 3) metres, z up, with optional skeleton (S, 3)/(S,) from the junction and trunk.

    The trunk is a cloud (M, 3), or an axis of centres (T, 3) in any order with optional
    radii (T,). Without a skeleton one is estimated; its base is the end nearer the trunk,
    else nearer junction_m, else nearer the origin (the junction of a branch-local sample).
    """
    traits = BranchTraits()
    rng = np.random.default_rng(options.seed)
    pts = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    finite = np.isfinite(pts).all(axis=1)
    if not finite.all():
        traits.method["input"] = f"dropped {int((~finite).sum())} non-finite points"
        pts = pts[finite]
    trunk = trunk_axis_of(trunk_points_m, trunk_axis_m, trunk_radii_m, options)
    if trunk is not None and len(trunk.centres_m) == 0:
        traits.method["trunk"] = "trunk given but no trunk centre could be fitted"
        trunk = None
    traits.method["trunk"] = traits.method.get("trunk", "none") if trunk is None else (
        f"{trunk.source} ({len(trunk.centres_m)} centres{'' if trunk.radii_m is not None else ', no radii'})")
    if len(pts) < options.min_points:
        return _cannot(traits, f"only {len(pts)} points; need at least {options.min_points}")

    # The trunk patch around the junction is not branch: drop points within the trunk surface.
    trunk_r_at = _trunk_radius_at(trunk, pts) if trunk is not None else None
    if trunk_r_at is not None:
        margin = np.maximum(options.trunk_margin_m, options.trunk_margin_fraction * trunk_r_at)
        on_branch = _trunk_distance(trunk, pts) > trunk_r_at + margin
        traits.method["trunk_removal"] = f"dropped {int((~on_branch).sum())} points within the trunk surface"
        pts = pts[on_branch]
        if len(pts) < options.min_points:
            return _cannot(traits, f"only {len(pts)} points off the trunk; need at least {options.min_points}")
    dense = density_filter(pts, options.density_voxel_m, options.density_fraction)
    if not dense.all():
        traits.method["ghosts"] = f"dropped {int((~dense).sum())} isolated points (voxel density)"
        pts = pts[dense]
    if len(pts) < options.min_points:
        return _cannot(traits, f"only {len(pts)} dense points; need at least {options.min_points}")
    _, spread = _principal_direction(pts)
    if spread < 1e-4:
        return _cannot(traits, "the cloud has no extent (all points at one place): degenerate")

    # Skeleton from the junction.
    if skeleton_centres_m is not None:
        skel = np.asarray(skeleton_centres_m, dtype=np.float64).reshape(-1, 3)
        if len(skel) < 2 or arc_length_m(skel)[-1] < 1e-6:
            return _cannot(traits, "the given skeleton has fewer than 2 distinct centres")
        junction = skel[0].copy() if junction_m is None else np.asarray(junction_m, dtype=np.float64)
        given_r = None if skeleton_radii_m is None else np.asarray(skeleton_radii_m, dtype=np.float64).reshape(-1)
        line = _resample(skel, options.spacing_m)
        guess_r = (interpolate_at_arc(skel, given_r, arc_length_m(line)) if given_r is not None and len(given_r) == len(skel)
                   else None)
        traits.method["skeleton"] = f"given ({len(skel)} centres), resampled every {options.spacing_m * 100:g} cm"
        estimated = False
    else:
        hint = (trunk.centres_m[np.argmin(np.abs(trunk.centres_m[:, 2] - np.median(pts[:, 2])))]
                if trunk is not None else (np.zeros(3) if junction_m is None else np.asarray(junction_m, float)))
        line = estimate_skeleton(pts, hint, options)
        if line is None:
            return _cannot(traits, "no skeleton: no slice of the cloud fits a circle (a line or a scatter, not a branch)")
        junction = None if junction_m is None else np.asarray(junction_m, dtype=np.float64)
        guess_r = None
        traits.method["skeleton"] = f"estimated ({len(line)} centres every {options.spacing_m * 100:g} cm)"
        estimated = True

    # Radius per skeleton point, AppleQSM's slices; reject 0, > half trunk radius, inside the trunk.
    tangents = _tangents(line)
    extent = float(np.linalg.norm(np.ptp(pts, axis=0)))
    trunk_r_line = _trunk_radius_at(trunk, line) if trunk is not None else None
    centres = line.copy()
    radii = np.full(len(line), np.nan)
    inside = np.zeros(len(line), dtype=bool)
    if trunk_r_line is not None:
        inside = _trunk_distance(trunk, line) <= trunk_r_line
    rejected_big = 0
    blocked = None
    if trunk_r_line is not None:
        def blocked(q: np.ndarray) -> np.ndarray:
            r_t = _trunk_radius_at(trunk, q)
            return _trunk_distance(trunk, q) <= r_t + np.maximum(options.trunk_margin_m, options.trunk_margin_fraction * r_t)
    for i in range(len(line)):
        if inside[i]:
            continue
        reach = (3.0 * guess_r[i] + 0.005) if guess_r is not None else min(0.1, max(0.03, 0.25 * extent))
        fit = _slice_radius(pts, line[i], tangents[i], reach, options, rng, blocked)
        if fit is None:
            continue
        c, r = fit
        if r < options.min_radius_m:
            continue
        if (trunk_r_line is not None and options.max_trunk_radius_fraction is not None
                and r > options.max_trunk_radius_fraction * trunk_r_line[i]):
            rejected_big += 1
            continue
        radii[i] = r
        if estimated:
            centres[i] = c
    measured = np.flatnonzero(np.isfinite(radii))
    traits.method["diameter"] = (
        f"AppleQSM: {options.slice_thickness_m * 1000:g} mm slices, CPC circles (lambda {options.cpc_lambda:g}), "
        f"RANSAC, median inlier radius, Whittaker smoothing, 2 x median of first {options.base_samples} samples"
        + (", extrapolated to the trunk surface" if options.diameter_method == "base" else ""))
    if rejected_big:
        traits.method["rejected"] = f"{rejected_big} skeleton radii above {options.max_trunk_radius_fraction:g} x trunk radius"

    # Smoothed polyline from the junction.
    if estimated:
        if len(measured) < 2:
            why = f"{len(measured)} skeleton point(s) gave a circle off the trunk; need 2 (too sparse, or not a cylinder)"
            if rejected_big:
                why += f"; {rejected_big} radii were above half the trunk radius"
            return _cannot(traits, why)
        body = centres[measured[0]:]
        weights = np.isfinite(radii[measured[0]:]).astype(float)
        body = whittaker_smooth(body, weights, options.smoothing)
        base_dir = _branch_direction(body, options)
        if base_dir is None:
            return _cannot(traits, "branch too short for a direction")
        if junction is None and trunk is not None:
            tl = _local_trunk_line(trunk, float(pts[:, 2].min()), float(pts[:, 2].max()), options, rng)
            if not isinstance(tl, str):
                junction = _closest_on_line(body[0], base_dir, tl[0], tl[1])
        reach = 3.0 * float(np.nanmedian(radii)) + 0.005
        if junction is None:  # the base end of the cloud itself
            junction = _end_along(pts, body[0], -base_dir, reach)
        tip = _end_along(pts, body[-1], _unit(body[-1] - body[max(len(body) - 4, 0)]), reach)
        poly = np.vstack([junction, body, tip])
        prefix = 1
        rad = np.concatenate([[np.nan], radii[measured[0]:], [np.nan]])
    else:
        poly = whittaker_smooth(line, lam=options.smoothing)
        poly[0], poly[-1] = line[0], line[-1]  # the ends are data, not noise
        if junction_m is not None:
            poly = np.vstack([junction, poly])
        prefix = 1 if junction_m is not None else 0
        rad = np.concatenate([[np.nan] * prefix, radii])
    traits.junction_m = junction
    traits.polyline_m = poly
    arc = arc_length_m(poly)
    traits.length_cm = float(arc[-1] * 100.0)
    traits.method["length"] = "polyline length from the junction to the tip"

    # Diameter: smoothed radius profile from the first measured sample.
    ok = np.isfinite(rad)
    if ok.sum() == 0:
        traits.reasons["diameter_mm"] = ("no skeleton point gave a circle off the trunk "
                                         f"({rejected_big} above half the trunk radius)" if rejected_big else
                                         "no skeleton point gave a circle off the trunk (too sparse, a line, or a scatter)")
    else:
        first = int(np.flatnonzero(ok)[0])
        r_body = rad[first:]
        w = np.isfinite(r_body).astype(float)
        smooth_r = whittaker_smooth(np.nan_to_num(r_body), w, options.smoothing)
        last_ok = int(np.flatnonzero(w)[-1])
        smooth_r[last_ok + 1:] = np.nan  # no extrapolation past the last measured point
        full = np.full(len(rad), np.nan)
        full[first:] = smooth_r
        traits.radii_m = full
        samples = smooth_r[: options.base_samples]
        samples = samples[np.isfinite(samples)]
        if options.diameter_method == "base":
            r0 = _extrapolate_to_surface(smooth_r, arc[first:], arc[first], options)
            traits.diameter_mm = float(2000.0 * r0)
            traits.diameter_arc_m = float(arc[first])
        else:
            traits.diameter_mm = float(2000.0 * np.median(samples))
            traits.diameter_arc_m = float(np.median(arc[first:first + options.base_samples]))
        if not math.isfinite(traits.diameter_mm) or traits.diameter_mm <= 0:
            traits.diameter_mm = None
            traits.reasons["diameter_mm"] = "the smoothed radius profile is not positive at the base"

    # Direction at the base and crotch angle.
    start = int(np.flatnonzero(ok)[0]) if ok.any() else prefix
    b = _branch_direction(poly[start:], options)
    traits.direction = b
    if trunk is None:
        traits.reasons["crotch_angle_deg"] = "no trunk given"
        traits.reasons["height_cm"] = "no trunk given"
        return traits
    if b is None:
        traits.reasons["crotch_angle_deg"] = "branch too short for a direction"
    else:
        tl = _local_trunk_line(trunk, float(pts[:, 2].min()), float(pts[:, 2].max()), options, rng)
        if isinstance(tl, str):
            traits.reasons["crotch_angle_deg"] = tl
        else:
            t = tl[1]
            traits.crotch_angle_deg = float(math.degrees(math.atan2(np.linalg.norm(np.cross(t, b)), t @ b)))
            traits.method["crotch_angle"] = ("atan2(|t x b|, t.b): t = RANSAC trunk line, whole vector up; "
                                             f"b = median of {options.direction_window}-point windows over the first "
                                             f"{options.direction_points} samples")
    traits.height_cm = float((junction[2] - trunk.centres_m[:, 2].min()) * 100.0)
    traits.method["height"] = "junction z minus the lowest trunk centre z"
    return traits


def diameter_from_fallback(primary: BranchTraits, fallback: BranchTraits) -> bool:
    """Whether fill_unmeasured takes the diameter (and the geometry with it) from fallback."""
    return primary.diameter_mm is None and fallback.diameter_mm is not None


def fill_unmeasured(primary: BranchTraits, fallback: BranchTraits, primary_name: str = "scan",
                    fallback_name: str = "completion") -> BranchTraits:
    """primary's traits, each one primary could not measure taken from fallback; inputs are not changed.

    For a scan and its completion: the scan is trusted where it measures, the completion fills in
    where it cannot. ``method[trait]`` names the source of each filled trait and why primary had
    none (``filled_from`` lists them); a trait neither measures keeps both reasons. The geometry
    (junction, direction, polyline, radii) comes with the diameter: from fallback when its diameter
    was used, else from primary.
    """
    diameter_source = fallback if diameter_from_fallback(primary, fallback) else primary
    merged = BranchTraits(
        reasons={}, method=dict(primary.method), junction_m=diameter_source.junction_m,
        direction=diameter_source.direction, polyline_m=diameter_source.polyline_m, radii_m=diameter_source.radii_m,
        diameter_arc_m=diameter_source.diameter_arc_m)
    for name in TRAITS:
        value = getattr(primary, name)
        if value is None and getattr(fallback, name) is not None:
            value = getattr(fallback, name)
            merged.method[name] = f"from {fallback_name} ({primary_name}: {primary.reasons.get(name, 'not measured')})"
            merged.filled_from[name] = fallback_name
        elif value is None:
            sources = ((primary_name, primary), (fallback_name, fallback))
            reasons = [f"{source}: {traits.reasons[name]}" for source, traits in sources if name in traits.reasons]
            merged.reasons[name] = "; ".join(reasons) or "not measured"
        setattr(merged, name, value)
    return merged


def scan_first(scan: BranchTraits, measure_completion, completion_angle_weight: float) -> BranchTraits:
    """The scan's traits if it measures all four, else fill_unmeasured(scan, measure_completion()); either way
    the completion's diameter where it came from its model's skeleton (with_skeleton_diameter), which reads
    closer than a scan, and where both read a crotch angle, their weighted mean (blended_angle; docs/traits.md).

    measure_completion () -> BranchTraits is called once; completion_angle_weight in [0, 1] (0: the scan's angle;
    the mean helps only over a scan's mirrored completions, CompletionReading.scan_first_angle_weight_for).
    """
    completion = measure_completion()
    merged = scan if not scan.unmeasured() else fill_unmeasured(scan, completion)
    merged = blended_angle(merged, scan, completion, completion_angle_weight)
    if completion.filled_from.get("diameter_mm") != "skeleton":
        return merged
    return _with_diameter(merged, completion.diameter_mm, f"from completion: {completion.method['diameter_mm']}",
                          "skeleton")


def blended_angle(traits: BranchTraits, scan: BranchTraits, completion: BranchTraits,
                  completion_weight: float) -> BranchTraits:
    """traits with the crotch angle (1 - w) x scan's + w x completion's where both read one and w > 0, else traits.

    The method names both readings and filled_from says "scan and completion". Inputs are not changed.
    """
    if not 0.0 <= completion_weight <= 1.0:
        raise ValueError(f"the completion's angle weight must be 0 to 1, got {completion_weight}")
    scan_deg, completion_deg = scan.crotch_angle_deg, completion.crotch_angle_deg
    if completion_weight == 0.0 or scan_deg is None or completion_deg is None:
        return traits
    angle_deg = (1.0 - completion_weight) * scan_deg + completion_weight * completion_deg
    method = (f"{1.0 - completion_weight:g} x scan ({scan_deg:.1f} deg) + {completion_weight:g} x completion "
              f"({completion_deg:.1f} deg)")
    return replace(traits, crotch_angle_deg=float(angle_deg), method={**traits.method, "crotch_angle_deg": method},
                   filled_from={**traits.filled_from, "crotch_angle_deg": "scan and completion"})


def _with_diameter(traits: BranchTraits, diameter_mm: float, method: str, source: str, **geometry) -> BranchTraits:
    """A copy of traits with another reading's diameter: its method, its source in filled_from, and any geometry."""
    reasons = {name: reason for name, reason in traits.reasons.items() if name != "diameter_mm"}
    return replace(traits, diameter_mm=diameter_mm, reasons=reasons, method={**traits.method, "diameter_mm": method},
                   filled_from={**traits.filled_from, "diameter_mm": source}, **geometry)


def scan_diameter_if_thick(completion: BranchTraits, measure_scan, from_mm: float) -> BranchTraits:
    """completion's traits, with its scan's diameter where the completion reads one of at least from_mm mm.

    The scanner's noise, fixed in millimetres, makes a scan read thin shoots thick, while a
    completion reads thick limbs thin; the completion's own reading says which a branch is
    (docs/traits.md). measure_scan () -> BranchTraits is called only for a thick branch. The
    geometry (junction, direction, polyline, radii) comes with the diameter, as in
    fill_unmeasured. from_mm 0, a completion without a diameter, one whose diameter came from its
    model's skeleton (with_skeleton_diameter: that reading has no thin bias to mend), or a scan
    without one: completion as it is. Inputs are not changed.
    """
    thick = (from_mm > 0 and completion.diameter_mm is not None and completion.diameter_mm >= from_mm
             and completion.filled_from.get("diameter_mm") != "skeleton")
    scan = measure_scan() if thick else None
    if scan is None or scan.diameter_mm is None:
        return completion
    method = (f"from scan (completion: {completion.diameter_mm:.1f} mm, at least {from_mm:g} mm; a thick branch "
              f"reads closer in its scan)")
    return _with_diameter(completion, scan.diameter_mm, method, "scan", junction_m=scan.junction_m,
                          direction=scan.direction, polyline_m=scan.polyline_m, radii_m=scan.radii_m,
                          diameter_arc_m=scan.diameter_arc_m)


def without_diameter(traits: BranchTraits, reason: str) -> BranchTraits:
    """A copy of traits with no diameter (nor the arc it was read at), reason its reason; inputs are not changed."""
    return replace(traits, diameter_mm=None, diameter_arc_m=None, reasons={**traits.reasons, "diameter_mm": reason},
                   method={k: v for k, v in traits.method.items() if k != "diameter_mm"},
                   filled_from={k: v for k, v in traits.filled_from.items() if k != "diameter_mm"})


def skeleton_diameter_mm(centres_m: np.ndarray, radii_m: np.ndarray, trunk: TrunkAxis | None,
                         window_m: tuple[float, float], radius_reach: np.ndarray | None = None) -> float | None:
    """2 x the median radius (mm) of the skeleton centres (S, 3) with radii (S,) metres lying window_m beyond the trunk.

    A centre's place is its distance from the trunk's axis less the trunk's radius there, so the
    window starts where the branch leaves the trunk's surface, where the true diameter is defined
    (real2sim.reference_traits). The centres' order does not matter. None without a trunk with radii,
    or when no centre with a positive radius lies in the window.

    radius_reach (S,) int, where the model says which of its scan-circle reaches gave each radius (0: its
    radius head's; onnx_export.runtime.RADIUS_REACH_OUTPUT): only the window's centres of the narrowest
    reach that fits any of them count, all of them where none fits. The trained reach's circles read a
    diameter within a millimetre, the wider ones take in neighbouring points (2-12 mm thick) and the
    head's estimates read thick limbs up to 14 mm thin (docs/training.md, session 47).
    """
    return skeleton_diameter_reading(centres_m, radii_m, trunk, window_m, radius_reach)[0]


def skeleton_diameter_reading(centres_m: np.ndarray, radii_m: np.ndarray, trunk: TrunkAxis | None,
                              window_m: tuple[float, float],
                              radius_reach: np.ndarray | None = None) -> tuple[float | None, bool]:
    """(skeleton_diameter_mm's diameter, whether it is the radius head's estimates alone) of one skeleton.

    An estimate: the model says which radii are scan circles' (radius_reach, 0: the head's) and none in the
    window is. Such a reading is the sparse view's (no slab around a centre there holds enough of the scan)
    and reads far off: 1.3 mm for a 16.6 mm branch (docs/training.md, session 50), so the reading says so.
    """
    if trunk is None or len(trunk.centres_m) == 0:
        return None, False
    centres = np.asarray(centres_m, dtype=np.float64).reshape(-1, 3)
    radii = np.asarray(radii_m, dtype=np.float64).reshape(-1)
    trunk_radii = _trunk_radius_at(trunk, centres)
    if trunk_radii is None:
        return None, False
    beyond_surface = _trunk_distance(trunk, centres) - trunk_radii
    inside = (beyond_surface >= window_m[0]) & (beyond_surface <= window_m[1]) & np.isfinite(radii) & (radii > 0)
    reach = None if radius_reach is None else np.asarray(radius_reach).reshape(-1)
    if reach is not None:
        inside = _of_narrowest_reach(inside, reach)
    if not inside.any():
        return None, False
    return 2000.0 * float(np.median(radii[inside])), reach is not None and not (reach[inside] > 0).any()


def _of_narrowest_reach(inside: np.ndarray, radius_reach: np.ndarray) -> np.ndarray:
    """The mask (S,) of the centres inside whose reach is the narrowest fitted one among them; inside where none is."""
    if len(radius_reach) != len(inside):
        raise ValueError(f"{len(inside)} skeleton centres but {len(radius_reach)} radius reaches")
    fitted = radius_reach[inside & (radius_reach > 0)]
    return inside & (radius_reach == fitted.min()) if len(fitted) else inside


def with_skeleton_diameter(traits: BranchTraits, skeleton_diameters_mm, source: str = "skeletons",
                           estimates: int = 0) -> BranchTraits:
    """traits with the median of the skeleton_diameters_mm (skeleton_diameter_mm's, None where it reads none) as
    its diameter; traits as it is where every one is None. Inputs are not changed.

    One diameter per completion of the branch (e.g. one per mirror). The geometry stays the
    cloud's: the skeleton gives the number, the cloud where it was read. estimates: how many of the
    diameters are the radius head's alone (skeleton_diameter_reading), which the method then says.
    """
    diameters = [d for d in skeleton_diameters_mm if d is not None]
    if not diameters:
        return traits
    method = f"2 x the median skeleton radius where the branch leaves the trunk, median of {len(diameters)} {source}"
    if estimates:
        method += (f" ({estimates} of them with no scan circle there: the model's radius estimates, which read far "
                   "off on a sparse scan)")
    return _with_diameter(traits, float(np.median(diameters)), method, "skeleton")


def median_traits(readings, source: str = "readings") -> BranchTraits:
    """One branch's traits from several readings of it: each trait the median of the readings that measure it.

    readings: BranchTraits of the same branch (e.g. its completions under the four mirrors of
    ``onnx_export.runtime.MIRRORS``), not changed. The geometry (junction, direction, polyline,
    radii) is that of the reading whose diameter lies nearest the median diameter, so a drawn
    skeleton belongs to the reported number. ``method[trait]`` says how many readings it is the
    median of; a trait no reading measures keeps their reasons.
    """
    readings = list(readings)
    if not readings:
        raise ValueError("median_traits needs at least one reading")
    diameters = [(i, r.diameter_mm) for i, r in enumerate(readings) if r.diameter_mm is not None]
    if diameters:
        middle = float(np.median([d for _, d in diameters]))
        chosen = readings[min(diameters, key=lambda item: abs(item[1] - middle))[0]]
    else:
        chosen = readings[0]
    merged = BranchTraits(
        reasons={}, method=dict(chosen.method), junction_m=chosen.junction_m, direction=chosen.direction,
        polyline_m=chosen.polyline_m, radii_m=chosen.radii_m, diameter_arc_m=chosen.diameter_arc_m)
    for name in TRAITS:
        values = [getattr(r, name) for r in readings if getattr(r, name) is not None]
        if values:
            setattr(merged, name, float(np.median(values)))
            merged.method[name] = f"median of {len(values)} of {len(readings)} {source}"
        else:
            reasons = sorted({r.reasons[name] for r in readings if name in r.reasons})
            merged.reasons[name] = f"none of the {len(readings)} {source} measures it: " + ("; ".join(reasons) or "not measured")
    return merged


def measure_readings(clouds_m, source: str = "readings", **measure_inputs) -> BranchTraits:
    """median_traits of measure_branch(cloud, **measure_inputs) for each cloud (N_i, 3) metres of one branch.

    One cloud gives its own traits. For a completion and its mirrors' completions (the Blender
    extension's reading of a completed cloud; the Sim2Real report does the same in parallel).
    """
    readings = [measure_branch(cloud, **measure_inputs) for cloud in clouds_m]
    return readings[0] if len(readings) == 1 else median_traits(readings, source)


def scan_and_completion_traits(measure_scan, measure_completion, scan_is_first: bool, scan_diameter_from_mm: float,
                               completion_angle_weight: float) -> BranchTraits:
    """A completed branch's traits from its scan's and its completion's readings (each () -> BranchTraits).

    Scan first: scan_first(scan, completion, completion_angle_weight); else the completion's, with the scan's
    diameter where the completion reads scan_diameter_from_mm or more (scan_diameter_if_thick). The extension's
    Compute Traits and ``python -m onnx_export.complete`` choose so.
    """
    if scan_is_first:
        return scan_first(measure_scan(), measure_completion, completion_angle_weight)
    return scan_diameter_if_thick(measure_completion(), measure_scan, scan_diameter_from_mm)


def measure_completion(clouds_m, skeletons, window_m: tuple[float, float], trunk: TrunkAxis | None,
                       source: str = "mirrored completions", **measure_inputs) -> BranchTraits:
    """measure_readings of one branch's clouds (N_i, 3) m along trunk; the diameter its skeletons' where they read one.

    skeletons: (centres (S, 3), radii (S,) metres, the radii's reaches (S,) or None where the model
    does not give them) per completion, [] for none (a scan, or a model whose radii are not the scan's
    circles); each reads skeleton_diameter_mm over window_m beyond the trunk's surface, and
    with_skeleton_diameter takes their median. This is how the
    Blender extension and ``python -m onnx_export.complete`` read a completed branch.
    """
    measured = measure_readings(clouds_m, source, trunk_axis_m=trunk, **measure_inputs)
    readings = [skeleton_diameter_reading(centres, radii, trunk, window_m, reach) for centres, radii, reach in skeletons]
    return with_skeleton_diameter(measured, [d for d, _ in readings], source, sum(e for _, e in readings))


def _end_along(points: np.ndarray, start: np.ndarray, direction: np.ndarray, reach_m: float) -> np.ndarray:
    """The farthest point's projection beyond start (3,) along unit direction, among points within reach of that ray."""
    rel = points - start
    along = rel @ direction
    near = (along > 0) & (np.linalg.norm(rel - np.outer(along, direction), axis=1) <= reach_m)
    return start + (float(along[near].max()) if near.any() else 0.0) * direction


def density_filter(points_m: np.ndarray, voxel_m: float = 0.005, fraction: float = 0.1) -> np.ndarray:
    """Mask (N,) of points whose 3x3x3-voxel neighbourhood holds at least fraction x the median count (and 3).

    Surface points sit among many; ghost points and stray returns float alone.
    """
    keys = np.floor(points_m / voxel_m).astype(np.int64)
    keys -= keys.min(axis=0)
    dims = keys.max(axis=0) + 3
    flat = ((keys[:, 0] + 1) * dims[1] + keys[:, 1] + 1) * dims[2] + keys[:, 2] + 1
    cells, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    total = np.zeros(len(cells), dtype=np.int64)
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                q = cells + (dx * dims[1] + dy) * dims[2] + dz
                at = np.clip(np.searchsorted(cells, q), 0, len(cells) - 1)
                total += np.where(cells[at] == q, counts[at], 0)
    per_point = total[inverse.reshape(-1)]
    return per_point >= max(3.0, fraction * float(np.median(per_point)))


def _extrapolate_to_surface(smooth_r: np.ndarray, arc: np.ndarray, arc0: float, options: TraitOptions) -> float:
    """The line through the first 2 x base_samples smoothed radii, evaluated at the first measured arc."""
    k = min(len(smooth_r), 2 * options.base_samples)
    a, r = arc[:k], smooth_r[:k]
    ok = np.isfinite(r)
    if ok.sum() < 2:
        return float(np.nanmedian(r))
    slope, intercept = np.polyfit(a[ok], r[ok], 1)
    slope = min(slope, 0.0)  # a branch does not thicken outward; a rising fit is noise
    return float(intercept + slope * arc0) if slope < 0 else float(np.median(r[ok]))


def trunk_diameter_mm(trunk_points_m: np.ndarray, height_m: float = 0.3,
                      options: TraitOptions = TraitOptions()) -> TrunkDiameter:
    """Trunk diameter (mm) at height_m above the cloud's lowest point (along the trunk), same robust circle fit."""
    pts = np.asarray(trunk_points_m, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) < options.min_points:
        return TrunkDiameter(None, height_m, f"only {len(pts)} trunk points; need at least {options.min_points}")
    axis, spread = _principal_direction(pts)
    if spread < 1e-4:
        return TrunkDiameter(None, height_m, "the trunk cloud has no extent (degenerate)")
    axis = _orient_up(axis)
    h = pts @ axis
    level = h.min() + height_m
    sel = np.abs(h - level) <= options.trunk_slice_m / 2
    if sel.sum() < options.min_slice_points:
        return TrunkDiameter(None, height_m, f"{int(sel.sum())} trunk points within "
                             f"{options.trunk_slice_m * 50:g} cm of {height_m:g} m up; need {options.min_slice_points}")
    basis = _plane_basis(axis)
    fit = fit_circle_cpc(pts[sel] @ basis.T, options.cpc_lambda, options.cpc_iterations, options.min_slice_points,
                         options.min_arc_coverage_deg)
    if fit is None:
        return TrunkDiameter(None, height_m, f"the trunk slice at {height_m:g} m fits no circle")
    return TrunkDiameter(float(2000.0 * fit[1]), height_m)


# --------------------------------------------------------------------------- command line

_SAMPLE_ID = re.compile(r"^(?P<tree>.+)_b(?P<branch>\d+)$")


def ids_from_path(path: str | Path) -> tuple[str, str]:
    """(tree_id, branch_id) from a dataset file name: <tree>_b<NNN>.pcd, <tree>_b<NNN>/<v>.pcd, trees/<tree>/branches/<b>/."""
    path = Path(path)
    for name in (path.stem, path.parent.name):
        m = _SAMPLE_ID.match(name)
        if m:
            return m["tree"], str(int(m["branch"]))
    parts = path.parts
    if "branches" in parts:
        i = len(parts) - 1 - parts[::-1].index("branches")
        if i >= 1 and i + 1 < len(parts):
            return parts[i - 1], parts[i + 1]
    return "", path.stem


def write_traits_csv(path: str | Path, rows: list[dict]) -> None:
    """Write rows ({tree_id, branch_id, traits..., notes}) as CSV atomically; None is an empty cell."""
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=CSV_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: ("" if row.get(k) is None else (f"{row[k]:.3f}" if isinstance(row[k], float) else row[k]))
                         for k in CSV_COLUMNS})
    atomic_write_bytes(path, buffer.getvalue().encode("utf-8"))


def _parse_ids(text: str, count: int) -> list[tuple[str, str]]:
    ids = [item.strip() for item in text.split(",") if item.strip()]
    if len(ids) != count:
        raise ValueError(f"--ids names {len(ids)} clouds but {count} were given")
    return [tuple(item.split(":", 1)) if ":" in item else ("", item) for item in ids]


def _origins(tree_json: Path | None) -> dict[str, np.ndarray]:
    if tree_json is None:
        return {}
    record = json.loads(Path(tree_json).read_text())
    return {str(b["branch_id"]): np.asarray(b["origin_m"], dtype=np.float64) for b in record.get("branches", [])}


def _trunk_from_args(args) -> TrunkAxis | None:
    if args.trunk is not None:
        from .io_points import read_points
        return trunk_axis_from_points(read_points(args.trunk))
    if args.trunk_spheres is not None:
        from .qsm import read_qsm
        tree = read_qsm(args.trunk_spheres)[0]
        return trunk_axis_from_centres(tree.trunk.centers_m, tree.trunk.radii_m)
    return None


def branch_points(path: Path, branch_id: str, tree_json: Path | None,
                  origins: dict[str, np.ndarray]) -> np.ndarray | str:
    """A branch cloud in the trunk's frame (shifted by its tree.json origin when given), or why it cannot be read."""
    from .io_points import PointCloudFormatError, read_points

    try:
        points = read_points(path)
    except (OSError, PointCloudFormatError) as exc:
        return f"unreadable: {exc}"
    if tree_json is None:
        return points
    if branch_id not in origins:
        return f"branch {branch_id} not in {tree_json}"
    return points + origins[branch_id]


def _measure_cli_branch(path: Path, completed: Path | None, branch_id: str, args, origins, trunk_axis,
                        options: TraitOptions) -> dict:
    """One CSV row's traits and notes: the scan's, with its completion's where the scan cannot measure."""
    junction = origins.get(branch_id)
    scan = branch_points(path, branch_id, args.tree_json, origins)
    if isinstance(scan, str):
        return {"notes": scan}
    traits = measure_branch(scan, trunk_axis_m=trunk_axis, junction_m=junction, options=options)
    if completed is None:
        return traits.row()

    def measure_completed_cloud() -> BranchTraits:
        points = branch_points(completed, branch_id, args.tree_json, origins)
        if isinstance(points, str):
            return _cannot(BranchTraits(), points)
        return measure_branch(points, trunk_axis_m=trunk_axis, junction_m=junction, options=options)

    # One completion per scan: its angle meaned with the scan's reads worse than the scan's alone (the mean helps
    # only for the median over a scan's mirrored completions; docs/training.md, session 45), so the scan's stands.
    return scan_first(traits, measure_completed_cloud, 0.0).row()


def add_branch_cloud_arguments(parser: argparse.ArgumentParser) -> None:
    """The arguments of the trait CLIs (this one and ``python -m onnx_export.complete``): clouds, trunk, frame, out."""
    parser.add_argument("clouds", nargs="+", type=Path, help="branch point clouds (.pcd/.ply/.las/.xyz), metres, z up")
    trunk = parser.add_mutually_exclusive_group()
    trunk.add_argument("--trunk", type=Path, help="trunk point cloud, same frame as the branches (after --tree-json)")
    trunk.add_argument("--trunk-spheres", type=Path, help="a QSM file whose trunk axis (centres, radii) is used")
    parser.add_argument("--tree-json", type=Path, help="tree.json: shift each branch-local cloud by its branch's origin_m")
    parser.add_argument("--ids", help="comma-separated tree_id:branch_id per cloud (default: from the file names)")
    parser.add_argument("--out", type=Path, required=True, help="CSV to write")
    parser.add_argument("--diameter-method", choices=DIAMETER_METHODS, default=TraitOptions.diameter_method)


def branch_cloud_inputs(args: argparse.Namespace) -> tuple[list[tuple[str, str]], TrunkAxis | None, dict]:
    """(tree_id, branch_id) per cloud, the trunk axis (or None) and {branch_id: origin (3,) m} of the parsed
    add_branch_cloud_arguments; OSError or ValueError naming the file or argument at fault."""
    ids = _parse_ids(args.ids, len(args.clouds)) if args.ids else [ids_from_path(p) for p in args.clouds]
    return ids, _trunk_from_args(args), _origins(args.tree_json)


def main(argv: list[str] | None = None) -> int:
    """Measure each cloud and write one CSV row per cloud; returns 0, or 1 on a bad argument or file."""
    parser = argparse.ArgumentParser(prog="python -m real2sim.traits", description=__doc__.split("\n")[0])
    add_branch_cloud_arguments(parser)
    parser.add_argument("--completed", nargs="+", type=Path,
                        help="scan first: each cloud's completion, in the same order and frame; a trait the scan "
                             "cannot measure is taken from its completion (the notes say which)")
    args = parser.parse_args(argv)
    try:
        if args.completed is not None and len(args.completed) != len(args.clouds):
            raise ValueError(f"--completed names {len(args.completed)} clouds but {len(args.clouds)} scans were given")
        ids, trunk_axis, origins = branch_cloud_inputs(args)
    except (OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    options = TraitOptions(diameter_method=args.diameter_method)
    completed = args.completed or [None] * len(args.clouds)
    rows = [{"tree_id": tree_id, "branch_id": branch_id,
             **_measure_cli_branch(path, completion, branch_id, args, origins, trunk_axis, options)}
            for path, completion, (tree_id, branch_id) in zip(args.clouds, completed, ids)]
    write_traits_csv(args.out, rows)
    print(f"{len(rows)} rows -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
