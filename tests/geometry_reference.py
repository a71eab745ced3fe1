"""Brute-force geometric references for tests: slow, obvious, and independent of the code under test."""

from __future__ import annotations

import numpy as np


def ray_mesh_distances(origins: np.ndarray, directions: np.ndarray, vertices: np.ndarray, triangles: np.ndarray):
    """Nearest hit distance (k,) of each ray against every triangle (Moller-Trumbore); inf where none."""
    a, b, c = (vertices[triangles[:, i]] for i in range(3))
    e1, e2 = b - a, c - a
    out = np.full(len(origins), np.inf)
    for i, (o, d) in enumerate(zip(origins, directions)):
        p = np.cross(d, e2)
        det = (e1 * p).sum(axis=1)
        ok = np.abs(det) > 1e-18
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        s = o - a
        u = (s * p).sum(axis=1) * inv
        q = np.cross(s, e1)
        v = (q * d).sum(axis=1) * inv
        t = (e2 * q).sum(axis=1) * inv
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
        if hit.any():
            out[i] = t[hit].min()
    return out


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    t = np.clip(((p - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-300), 0, 1)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)


def point_mesh_distances(points: np.ndarray, vertices: np.ndarray, triangles: np.ndarray, chunk: int = 64):
    """Exact distance (k,) from each point to the nearest triangle of the mesh."""
    a, b, c = (vertices[triangles[:, i]][None] for i in range(3))
    n = np.cross(b - a, c - a)
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-300)
    out = np.empty(len(points))
    for start in range(0, len(points), chunk):
        p = points[start:start + chunk, None, :]
        plane = ((p - a) * n).sum(-1)
        foot = p - plane[..., None] * n
        inside = np.ones(plane.shape, dtype=bool)
        for x, y in ((a, b), (b, c), (c, a)):
            inside &= (np.cross(y - x, foot - x) * n).sum(-1) >= -1e-12
        edge = np.minimum.reduce([_segment_distance(p, a, b), _segment_distance(p, b, c), _segment_distance(p, c, a)])
        out[start:start + chunk] = np.where(inside, np.abs(plane), edge).min(axis=1)
    return out


def edge_face_counts(triangles: np.ndarray) -> np.ndarray:
    """How many triangles share each undirected edge."""
    edges = np.sort(np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return counts


def perpendicular_directions(tangent: np.ndarray, count: int) -> np.ndarray:
    """count unit vectors (count, 3) evenly around a unit tangent."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(tangent[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(tangent, helper)
    u /= np.linalg.norm(u)
    v = np.cross(tangent, u)
    angles = np.linspace(0, 2 * np.pi, count, endpoint=False)
    return np.cos(angles)[:, None] * u + np.sin(angles)[:, None] * v


def circle_consensus_loop(p: np.ndarray, trials: int = 40):
    """real2sim.traits._circle_consensus one trial at a time, as it was first written (0/1 weights (n,) or None)."""
    from real2sim.traits import _kasa

    rng = np.random.default_rng(len(p))
    extent = float(np.ptp(p, axis=0).max())
    best, best_count = None, 0
    for _ in range(trials):
        a, b, c = p[rng.choice(len(p), 3, replace=False)]
        d = 2.0 * (a[0] * (b[1] - c[1]) + b[0] * (c[1] - a[1]) + c[0] * (a[1] - b[1]))
        if abs(d) < 1e-18:
            continue
        sa, sb, sc = a @ a, b @ b, c @ c
        centre = np.array([sa * (b[1] - c[1]) + sb * (c[1] - a[1]) + sc * (a[1] - b[1]),
                           sa * (c[0] - b[0]) + sb * (a[0] - c[0]) + sc * (b[0] - a[0])]) / d
        r = float(np.linalg.norm(a - centre))
        if r > extent:
            continue
        near = np.abs(np.linalg.norm(p - centre, axis=1) - r) <= max(0.05 * r, 3e-4)
        if near.sum() > best_count:
            best, best_count = near, int(near.sum())
    if best is None or best_count < 3:
        return None if _kasa(p, np.ones(len(p))) is None else np.ones(len(p))
    return best.astype(np.float64)
