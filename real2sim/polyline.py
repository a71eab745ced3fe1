"""Polyline geometry in metres: arc length, resampling, tangents, nearest points, tube membership."""

from __future__ import annotations

import numpy as np


def arc_length_m(points_m: np.ndarray) -> np.ndarray:
    """Cumulative arc length (n,) in metres of a polyline (n, 3), starting at 0."""
    steps = np.linalg.norm(np.diff(points_m, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def drop_close_points(points_m: np.ndarray, min_step_m: float, *values: np.ndarray):
    """Drop points closer than min_step_m to the last kept one (the tip is always kept); returns (points, *values)."""
    keep = [0]
    for i in range(1, len(points_m)):
        if np.linalg.norm(points_m[i] - points_m[keep[-1]]) >= min_step_m:
            keep.append(i)
    last = len(points_m) - 1
    if keep[-1] != last:
        if len(keep) > 1:
            keep[-1] = last  # the tip is a real end; a near-duplicate before it is what goes
        else:
            keep.append(last)
    keep = np.asarray(keep)
    return (points_m[keep], *(v[keep] for v in values))


def interpolate_at_arc(points_m: np.ndarray, values: np.ndarray, arc_m: np.ndarray) -> np.ndarray:
    """Linearly interpolate per-point values (n, ...) at arc positions (k,) along the polyline."""
    s = arc_length_m(points_m)
    arc_m = np.clip(arc_m, 0.0, s[-1])
    segment = np.clip(np.searchsorted(s, arc_m, side="right") - 1, 0, len(s) - 2)
    span = s[segment + 1] - s[segment]
    t = np.divide(arc_m - s[segment], span, out=np.zeros_like(arc_m), where=span > 0)
    t = t.reshape((-1,) + (1,) * (values.ndim - 1))
    return values[segment] * (1 - t) + values[segment + 1] * t


def resample_by_arc(points_m: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Points (count, 3) evenly spaced by arc length from end to end, and their arc positions (count,)."""
    arc = np.linspace(0.0, arc_length_m(points_m)[-1], count)
    return interpolate_at_arc(points_m, points_m, arc), arc


def tangents_at_arc(points_m: np.ndarray, arc_m: np.ndarray) -> np.ndarray:
    """Unit tangents (k, 3) of the segments that hold each arc position."""
    s = arc_length_m(points_m)
    segment = np.clip(np.searchsorted(s, np.clip(arc_m, 0, s[-1]), side="right") - 1, 0, len(s) - 2)
    direction = points_m[segment + 1] - points_m[segment]
    return direction / np.linalg.norm(direction, axis=1, keepdims=True)


def nearest_on_polyline(points_m: np.ndarray, query_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For queries (k, 3): nearest polyline points (k, 3), their arc positions (k,), distances (k,)."""
    a = points_m[:-1]
    ab = points_m[1:] - a
    length_sq = np.maximum(np.einsum("ni,ni->n", ab, ab), 1e-300)
    rel = query_m[:, None, :] - a[None]
    t = np.clip(np.einsum("kni,ni->kn", rel, ab) / length_sq, 0.0, 1.0)
    away = rel - t[..., None] * ab
    best = np.einsum("kni,kni->kn", away, away).argmin(axis=1)
    rows = np.arange(len(query_m))
    t_best = t[rows, best]
    foot = a[best] + t_best[:, None] * ab[best]
    s = arc_length_m(points_m)
    arc = s[best] + t_best * np.sqrt(length_sq[best])
    return foot, arc, np.linalg.norm(query_m - foot, axis=1)


def tube_offset_m(points_m: np.ndarray, radii_m: np.ndarray, query_m: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """Each query's (k, 3) distance (k,) m from the polyline less the tube's linear radius (n,) there: < 0 inside."""
    offset = np.empty(len(query_m))
    for start in range(0, len(query_m), chunk):
        _, arc, distance = nearest_on_polyline(points_m, query_m[start:start + chunk])
        offset[start:start + chunk] = distance - interpolate_at_arc(points_m, radii_m, arc)
    return offset


def inside_tube(points_m: np.ndarray, radii_m: np.ndarray, query_m: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """Which queries (k, 3) lie strictly inside the tube swept by a polyline with linear radii (n,)."""
    return tube_offset_m(points_m, radii_m, query_m, chunk) < 0


def order_along_curve(points_m: np.ndarray, start_near_m: np.ndarray | None = None) -> np.ndarray:
    """Order (n,) of unordered points (n, 3) along their principal direction, from the end nearer start_near_m.

    A predicted skeleton is a set, not a polyline (its loss is a chamfer distance); a branch's
    centres are close to monotone along its principal direction, so sorting by projection
    orders them without the jumps a nearest-neighbour chain makes on noisy centres.
    """
    points = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    if len(points) < 2:
        return np.arange(len(points))
    centred = points - points.mean(axis=0)
    direction = np.linalg.svd(centred, full_matrices=False)[2][0]
    order = np.argsort(centred @ direction, kind="stable")
    if start_near_m is not None:
        start = np.asarray(start_near_m, dtype=np.float64).reshape(3)
        if np.linalg.norm(points[order[-1]] - start) < np.linalg.norm(points[order[0]] - start):
            order = order[::-1]
    return order


def skeleton_order(centres_m: np.ndarray, radii_m: np.ndarray, junction_m: np.ndarray | None = None) -> np.ndarray:
    """The order (S,) that makes a predicted skeleton set, centres (S, 3) with radii (S,), a polyline from its
    base: the end nearer the junction, else the thicker end."""
    centres = np.asarray(centres_m, dtype=np.float64).reshape(-1, 3)
    radii = np.asarray(radii_m, dtype=np.float64).reshape(-1)
    order = order_along_curve(centres, junction_m)
    if junction_m is None and len(order) >= 4:
        tenth = max(len(order) // 10, 1)
        if radii[order[-tenth:]].mean() > radii[order[:tenth]].mean():
            order = order[::-1]
    return order
