"""Batched point-cloud tensor operations in pure PyTorch (no compiled extensions).

Every operation takes a leading batch dimension B, works on any device and floating dtype
(nothing is allocated on a fixed device), and uses only ops that export to ONNX opset 17
(matmul, topk, gather, argmin/argmax, where). Indices are int64 ("long").

Conventions:
- Points are (B, N, 3); the distance ops also accept any last dimension C.
- ``knn`` returns *squared* distances (as PyTorch3D's ``knn_points`` does: topk ranks them
  and no square root is needed inside the model); ``nearest_neighbour`` returns Euclidean
  distances, which chamfer-l1 and the F-score use.
- Searches (which index is nearest) run without autograd; the distances returned by
  ``nearest_neighbour`` and used by ``chamfer_distance`` are recomputed from the selected
  pairs, so gradients flow to both clouds through exactly those pairs, and no B x N x M
  graph is kept for the backward pass.
- The nearest-neighbour search behind ``nearest_neighbour``, ``chamfer_distance``, ``fscore``
  and ``knn_index`` runs on a KD-tree (scipy) for finite CPU tensors of at least 1024 x 1024
  pairs when scipy is installed, and by brute force otherwise (``search=`` chooses). Both
  are exact; on CPU the tree is 38x faster at 8 x 16384 points (docs/BENCHMARKS.md): the
  full-resolution validation chamfer had been half of a training epoch. The model's own
  ``knn`` stays brute force: it is traced into the ONNX graph.
- ``furthest_point_sample`` runs its loop in numpy on CPU tensors outside a trace (2-4x
  faster alone, 6-16x beside another torch process: docs/BENCHMARKS.md) and in torch ops
  otherwise; both pick the same indices.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

try:  # the KD-tree search is an optional speed-up on CPU; brute force needs nothing
    from scipy.spatial import cKDTree
except ImportError:  # pragma: no cover - exercised where scipy is absent
    cKDTree = None

__all__ = [
    "DEFAULT_CHUNK",
    "SEARCHES",
    "arc_length_from_first",
    "axis_offsets",
    "ball_query",
    "ball_query_scales",
    "chamfer_distance",
    "furthest_point_sample",
    "fscore",
    "gather_neighbours",
    "gather_points",
    "knn",
    "knn_index",
    "local_axes",
    "nearest_neighbour",
    "neighbourhood_eigenvalues",
    "push_out_of_tube",
    "scan_axes",
    "slab_circle_fit",
    "square_distances",
    "surface_offsets",
    "symmetric_eigenvalues_3x3",
]

# Rows of the distance matrix (summed over the batch) that the chunked searches hold at
# once: 4096 x 16384 float32 is 256 MiB per buffer.
DEFAULT_CHUNK = 4096


def _check_cloud(name: str, x: Tensor) -> None:
    if x.dim() != 3:
        raise ValueError(f"{name} must be (B, N, C), got shape {tuple(x.shape)}")


def _check_pair(a: Tensor, b: Tensor, names: tuple[str, str]) -> None:
    _check_cloud(names[0], a)
    _check_cloud(names[1], b)
    if a.shape[0] != b.shape[0] or a.shape[2] != b.shape[2]:
        raise ValueError(
            f"{names[0]} {tuple(a.shape)} and {names[1]} {tuple(b.shape)} must share B and C"
        )


def furthest_point_sample(points: Tensor, count: int) -> Tensor:
    """(B, N, 3) points -> (B, count) long indices chosen by greedy furthest point sampling."""
    _check_cloud("points", points)
    n = points.shape[1]
    if count < 0 or count > n:
        raise ValueError(f"count must be in [0, N={n}], got {count}")
    # Sampling picks indices only; no gradient is defined, and detaching keeps the
    # count-step loop from building a graph.
    points = points.detach()
    if count == 0:
        return torch.zeros((points.shape[0], 0), dtype=torch.long, device=points.device)
    if _fps_in_numpy(points):
        return _furthest_point_sample_numpy(points, count)
    return _furthest_point_sample_torch(points, count)


def _fps_in_numpy(points: Tensor) -> bool:
    # The loop is count steps of tiny ops: on a CPU, torch's per-op dispatch and thread hand-offs
    # cost 2-4x more than numpy's alone and 6-16x beside another torch process (8 x 4096 -> 128
    # points: 49 against 13 ms, 233 against 15 ms; docs/BENCHMARKS.md). A traced or compiled
    # graph (the ONNX export) needs the torch loop, and so does any other device.
    return (points.device.type == "cpu" and points.dtype in (torch.float32, torch.float64)
            and not (torch.jit.is_tracing() or torch.onnx.is_in_onnx_export() or torch.compiler.is_compiling()))


def _furthest_point_sample_torch(points: Tensor, count: int) -> Tensor:
    """furthest_point_sample in torch ops, traceable; points (B, N, C) detached, count >= 1."""
    batch, n, channels = points.shape
    # Squared distance from every point to the selected set; +inf so the first step's
    # minimum is simply the distance to the first pick.
    nearest = torch.full((batch, n), float("inf"), dtype=points.dtype, device=points.device)
    # Deterministic start at index 0 of every cloud (as pointnet2_ops does).
    farthest = torch.zeros(batch, dtype=torch.long, device=points.device)
    selected = []
    for _ in range(count):
        selected.append(farthest)
        centre = points.gather(1, farthest.view(batch, 1, 1).expand(batch, 1, channels))
        diff = points - centre
        nearest = torch.minimum(nearest, (diff * diff).sum(-1))
        # argmax returns the first maximum, so ties (and exhausted duplicates, where all
        # remaining distances are 0) resolve to the lowest index, like numpy.
        farthest = nearest.argmax(dim=1)
    # Collected and stacked rather than written into a buffer: no in-place index writes.
    return torch.stack(selected, dim=1)


def _furthest_point_sample_numpy(points: Tensor, count: int) -> Tensor:
    """The same picks as _furthest_point_sample_torch (the same float ops in the same order), in numpy."""
    coordinates = np.ascontiguousarray(points.numpy().transpose(0, 2, 1))  # (B, C, N): rows are contiguous
    batch, channels, n = coordinates.shape
    nearest = np.full((batch, n), np.inf, dtype=coordinates.dtype)
    square, term = np.empty_like(nearest), np.empty_like(nearest)
    selected = np.zeros((batch, count), dtype=np.int64)
    samples, farthest = np.arange(batch), np.zeros(batch, dtype=np.int64)
    for i in range(count):
        selected[:, i] = farthest
        centre = coordinates[samples, :, farthest]  # (B, C)
        # (dx^2 + dy^2) + dz^2, left to right as torch's sum over the last dimension adds them
        # (the tests compare both loops' picks for equality).
        np.subtract(coordinates[:, 0], centre[:, :1], out=square)
        np.multiply(square, square, out=square)
        for c in range(1, channels):
            np.subtract(coordinates[:, c], centre[:, c : c + 1], out=term)
            np.multiply(term, term, out=term)
            np.add(square, term, out=square)
        np.minimum(nearest, square, out=nearest)
        farthest = nearest.argmax(axis=1)
    return torch.from_numpy(selected)


def gather_points(points: Tensor, index: Tensor) -> Tensor:
    """(B, N, C) points, (B, M) long index -> (B, M, C) the indexed points of each sample."""
    _check_cloud("points", points)
    if index.dim() != 2 or index.shape[0] != points.shape[0]:
        raise ValueError(f"index must be (B, M) with B={points.shape[0]}, got {tuple(index.shape)}")
    # gather (ONNX GatherElements) along N with the index repeated over channels;
    # differentiable in points (scatter-add backward).
    return points.gather(1, index.unsqueeze(-1).expand(-1, -1, points.shape[-1]))


def gather_neighbours(points: Tensor, index: Tensor) -> Tensor:
    """(B, N, C) points, (B, M, k) long index -> (B, M, k, C) the indexed neighbourhoods."""
    _check_cloud("points", points)
    if index.dim() != 3 or index.shape[0] != points.shape[0]:
        raise ValueError(
            f"index must be (B, M, k) with B={points.shape[0]}, got {tuple(index.shape)}"
        )
    batch, m, k = index.shape
    # Flatten neighbourhoods to one (B, M*k) gather, then restore the shape.
    flat = gather_points(points, index.reshape(batch, m * k))
    return flat.reshape(batch, m, k, points.shape[-1])


def square_distances(a: Tensor, b: Tensor) -> Tensor:
    """(B, N, C), (B, M, C) -> (B, N, M) squared Euclidean distances, clamped at 0."""
    _check_pair(a, b, ("a", "b"))
    if b.shape[1] == 0 or a.shape[1] == 0:
        return a.new_zeros((a.shape[0], a.shape[1], b.shape[1]))
    # |a|^2 + |b|^2 - 2 a.b loses precision when the clouds lie far from the origin
    # (coordinates here are metres, unnormalised). Shifting both by one shared point
    # (the first of b) leaves distances unchanged but makes the norms the size of the
    # cloud; a shift by an input point (not a mean) keeps integer inputs exact.
    origin = b[:, :1, :]
    a = a - origin
    b = b - origin
    # One fused |b|^2 - 2ab and in-place additions: 3-4x faster on a CPU than separate temporaries.
    d = torch.baddbmm((b * b).sum(-1).unsqueeze(1), a, b.transpose(1, 2), alpha=-2.0)
    d.add_((a * a).sum(-1).unsqueeze(2))
    # Rounding can make the expansion slightly negative for (near-)coincident points.
    return d.clamp_min_(0.0)


def knn(query: Tensor, reference: Tensor, k: int, chunk: int | None = None) -> tuple[Tensor, Tensor]:
    """(B, M, 3) query, (B, N, 3) reference -> (B, M, k) squared distances, (B, M, k) long index.

    Sorted nearest first. Ties are resolved as ``torch.topk(largest=False)`` resolves them.
    ``chunk`` (optional) bounds memory to about chunk x N distances by searching
    max(1, chunk // B) queries of every sample at a time; None searches all at once.
    """
    _check_pair(query, reference, ("query", "reference"))
    n = reference.shape[1]
    if k < 1 or k > n:
        raise ValueError(f"k must be in [1, N={n}], got {k}")
    rows = None if chunk is None else _rows_per_step(chunk, query.shape[0])  # refuses a chunk < 1
    if rows is None or query.shape[1] == 0:
        d = square_distances(query, reference)
        values, index = d.topk(k, dim=-1, largest=False, sorted=True)
        return values, index
    parts = [
        knn(query[:, s : s + rows], reference, k, chunk=None)
        for s in range(0, query.shape[1], rows)
    ]
    return torch.cat([p[0] for p in parts], 1), torch.cat([p[1] for p in parts], 1)


def ball_query(query: Tensor, reference: Tensor, radius: float, k: int) -> Tensor:
    """(B, M, 3) centres, (B, N, 3) reference -> (B, M, k) long index of points within radius.

    As PointNet++ (pointnet2_ops) does: the first k reference points in index order with
    squared distance strictly below radius^2; the slots beyond the found ones repeat the
    first found index. Unlike pointnet2_ops (which leaves index 0 there), a centre with no
    point inside the ball gets its nearest neighbour in every slot, so every group holds
    a real, nearby point. k may exceed N (the extra slots are filled the same way).
    """
    return ball_query_scales(query, reference, [(radius, k)])[0]


def ball_query_scales(query: Tensor, reference: Tensor, scales) -> list[Tensor]:
    """``ball_query`` at several (radius, k) scales of one centre set: a list of (B, M, k_i) long indices.

    The distance matrix and each centre's nearest point are computed once for all scales
    (PointNet++'s multi-scale grouping queries the same centres three times).
    """
    _check_pair(query, reference, ("query", "reference"))
    n = reference.shape[1]
    scales = [(float(radius), int(k)) for radius, k in scales]
    if n < 1 or any(k < 1 for _, k in scales):
        raise ValueError(f"need k >= 1 and N >= 1, got scales {scales}, N={n}")
    d = square_distances(query, reference)  # (B, M, N)
    order = torch.arange(n, device=reference.device).expand(d.shape)
    sentinel = torch.full_like(order, n)
    nearest = d.argmin(dim=-1, keepdim=True)
    groups = []
    for radius, k in scales:
        # Key = the point's index inside the ball, N (a sentinel larger than any index)
        # outside; the k smallest keys are then the first k in-ball points in index order.
        key = torch.where(d < radius * radius, order, sentinel)
        if k > n:
            key = torch.cat([key, sentinel[..., :1].expand(-1, -1, k - n)], -1)
        first_k = key.topk(k, dim=-1, largest=False, sorted=True).values
        found = first_k < n
        first = torch.where(found[..., :1], first_k[..., :1], nearest)
        groups.append(torch.where(found, first_k, first.expand_as(first_k)))
    return groups


def _rows_per_step(chunk: int, batch: int) -> int:
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1 or None, got {chunk}")
    # chunk counts (sample, point) rows over the whole batch.
    return max(1, chunk // max(batch, 1))


NEAREST_CANDIDATES = 4
SEARCHES = ("auto", "brute", "kdtree")
# "auto" builds trees only from this many pairs per sample (N x M): below it a tree's fixed cost
# loses to brute force (CD-l1 forward+backward, 2 cores: 256^2 points 1.3 ms brute, 12 ms tree;
# 1024^2 even; 2048^2 48 ms brute, 29 ms tree, 3x at B = 8), and the `tiny` step slowed 1.8x.
KDTREE_MIN_PAIRS = 1 << 20


def _uses_kdtree(a: Tensor, b: Tensor, search: str) -> bool:
    if search not in SEARCHES:
        raise ValueError(f"search must be one of {SEARCHES}, got {search!r}")
    possible = cKDTree is not None and a.device.type == "cpu" and b.device.type == "cpu"
    if search == "kdtree" and not possible:
        raise ValueError("search='kdtree' needs scipy and CPU tensors")
    if search == "brute" or not possible:
        return False
    if search == "auto" and a.shape[1] * b.shape[1] < KDTREE_MIN_PAIRS:
        return False
    finite = bool(torch.isfinite(a).all() and torch.isfinite(b).all())
    if search == "kdtree" and not finite:
        raise ValueError("search='kdtree' needs finite points (a KD-tree cannot hold NaN or inf)")
    # Under "auto", brute force gives non-finite points some index, as it always did.
    return finite


def _kdtree_knn_index(a: Tensor, b: Tensor, k: int) -> Tensor:
    """(B, N, C), (B, M, C) CPU -> (B, N, k) long index of each a point's k nearest b points, nearest first."""
    a64 = a.detach().to(torch.float64).numpy()
    b64 = b.detach().to(torch.float64).numpy()
    index = np.zeros(a64.shape[:2] + (k,), dtype=np.int64)
    if a64.shape[1] == 0:
        return torch.from_numpy(index)
    workers = max(1, torch.get_num_threads())
    for s in range(len(a64)):
        index[s] = cKDTree(b64[s]).query(a64[s], k=k, workers=workers)[1].reshape(-1, k)
    return torch.from_numpy(index)


def knn_index(query: Tensor, reference: Tensor, k: int, chunk: int | None = DEFAULT_CHUNK,
              search: str = "auto") -> Tensor:
    """(B, M, 3) query, (B, N, 3) reference -> (B, M, k) long index of the k nearest, nearest first (no grad).

    The search of ``knn`` for losses (not traced into a model): "kdtree", "brute" (``knn``,
    chunked) or "auto", as ``nearest_neighbour`` chooses; ties may order differently.
    """
    _check_pair(query, reference, ("query", "reference"))
    if k < 1 or k > reference.shape[1]:
        raise ValueError(f"k must be in [1, N={reference.shape[1]}], got {k}")
    if _uses_kdtree(query, reference, search):
        return _kdtree_knn_index(query, reference, k)
    with torch.no_grad():
        return knn(query.detach(), reference.detach(), k, chunk=chunk)[1]


def _nearest_index(a: Tensor, b: Tensor, chunk: int | None, search: str = "auto") -> Tensor:
    """(B, N, C), (B, M, C) -> (B, N) long index of each a point's nearest b point (no grad)."""
    if b.shape[1] == 0:
        raise ValueError("the reference cloud is empty")
    if _uses_kdtree(a, b, search):
        return _kdtree_knn_index(a, b, 1)[..., 0]
    with torch.no_grad():
        a, b = a.detach(), b.detach()
        # knn's matmul expansion finds a few candidates fast, but its rounding depends on the
        # matmul's shape; the winner is chosen by exact per-coordinate differences, the same ops
        # whatever the chunk, so chunked and unchunked searches agree unless more than
        # NEAREST_CANDIDATES points tie within float rounding. 2.3x faster than differences
        # over all pairs (8 x 16384^2, docs/BENCHMARKS.md).
        _, candidates = knn(a, b, min(NEAREST_CANDIDATES, b.shape[1]), chunk=chunk)
        candidates = candidates.sort(dim=-1).values
        diff = a.unsqueeze(2) - gather_neighbours(b, candidates)  # (B, N, k, C)
        exact = None
        for c in range(a.shape[-1]):
            square = diff[..., c] * diff[..., c]
            exact = square if exact is None else exact + square
        # Candidates are sorted by index and argmin returns the first minimum: ties go to the lowest index.
        return candidates.gather(-1, exact.argmin(dim=-1, keepdim=True)).squeeze(-1)


def _pair_square_norm(a: Tensor, b: Tensor, index: Tensor) -> Tensor:
    """(B, N, C), (B, M, C), (B, N) -> (B, N) squared distance of each a to b[index] (differentiable)."""
    diff = a - gather_points(b, index)
    return (diff * diff).sum(-1)


def _safe_sqrt(x: Tensor) -> Tensor:
    """Elementwise sqrt with gradient 0 (not inf x 0 = nan) where x == 0."""
    positive = x > 0
    return torch.where(positive, torch.sqrt(torch.where(positive, x, torch.ones_like(x))), torch.zeros_like(x))


def nearest_neighbour(a: Tensor, b: Tensor, chunk: int | None = DEFAULT_CHUNK,
                      search: str = "auto") -> tuple[Tensor, Tensor]:
    """(B, N, 3), (B, M, 3) -> (B, N) Euclidean distance and (B, N) long index of each a's nearest b.

    search: "kdtree" (scipy, CPU, finite points; memory O(N + M), chunk unused), "brute",
    or "auto" (the tree where it can run and pays: scipy installed, CPU tensors, finite
    points, at least KDTREE_MIN_PAIRS = N x M pairs per sample). Brute force bounds memory
    by searching max(1, chunk // B) points of every sample at a time (about chunk x M
    distances); None searches all N at once. Its result does not depend on chunk
    (unless more than NEAREST_CANDIDATES points tie within float rounding) and ties go to
    the lowest index; the tree finds the same distances, and among exactly tied points it
    may pick another. Differentiable in a and b through the selected pairs.
    """
    _check_pair(a, b, ("a", "b"))
    index = _nearest_index(a, b, chunk, search)
    return _safe_sqrt(_pair_square_norm(a, b, index)), index


def chamfer_distance(a: Tensor, b: Tensor, norm: str = "l1", chunk: int | None = DEFAULT_CHUNK,
                     search: str = "auto") -> Tensor:
    """(B, N, 3), (B, M, 3) -> (B,) chamfer distance per sample, as PoinTr defines it.

    l1: (mean_a |a - nn_b(a)| + mean_b |b - nn_a(b)|) / 2 (Euclidean distances);
    l2: mean_a |a - nn_b(a)|^2 + mean_b |b - nn_a(b)|^2 (squared distances, no halving).
    Searched as ``nearest_neighbour`` (chunk, search); gradients flow through the selected
    pairs' distances (a zero distance contributes gradient 0 to l1).
    """
    if norm not in ("l1", "l2"):
        raise ValueError(f"norm must be 'l1' or 'l2', got {norm!r}")
    _check_pair(a, b, ("a", "b"))
    a_to_b = _pair_square_norm(a, b, _nearest_index(a, b, chunk, search))
    b_to_a = _pair_square_norm(b, a, _nearest_index(b, a, chunk, search))
    if norm == "l2":
        return a_to_b.mean(1) + b_to_a.mean(1)
    return (_safe_sqrt(a_to_b).mean(1) + _safe_sqrt(b_to_a).mean(1)) / 2


def fscore(pred: Tensor, gt: Tensor, threshold: float, chunk: int | None = DEFAULT_CHUNK,
           search: str = "auto") -> Tensor:
    """(B, N, 3) prediction, (B, M, 3) ground truth -> (B,) F-score at a distance threshold.

    As PoinTr: precision = share of predicted points whose nearest ground-truth point is
    closer than threshold (strictly, Euclidean), recall = the same from ground truth to
    prediction, F = 2PR / (P + R), and 0 where P + R = 0. Not differentiable (a metric).
    """
    _check_pair(pred, gt, ("pred", "gt"))
    with torch.no_grad():
        to_gt, _ = nearest_neighbour(pred.detach(), gt.detach(), chunk, search)
        to_pred, _ = nearest_neighbour(gt.detach(), pred.detach(), chunk, search)
        precision = (to_gt < threshold).to(pred.dtype).mean(1)
        recall = (to_pred < threshold).to(pred.dtype).mean(1)
        total = precision + recall
        return torch.where(
            total > 0, 2 * precision * recall / torch.where(total > 0, total, torch.ones_like(total)),
            torch.zeros_like(total),
        )


def arc_length_from_first(points: Tensor) -> Tensor:
    """Arc length (B, N) along each polyline (B, N, 3) from its first point, in the points' units."""
    _check_cloud("points", points)
    steps = (points[:, 1:] - points[:, :-1]).norm(dim=-1)
    return torch.cat([steps.new_zeros(steps.shape[0], 1), steps.cumsum(1)], dim=1)


def symmetric_eigenvalues_3x3(matrix: Tensor) -> Tensor:
    """(..., 3, 3) symmetric matrices (the upper triangle is read) -> (..., 3) their eigenvalues, largest first.

    The trigonometric roots of the characteristic cubic: ONNX opset 17 has no eigen-solver, and
    this is arithmetic, acos and cos. An isotropic matrix (all three equal) is exact.
    """
    if matrix.shape[-2:] != (3, 3):
        raise ValueError(f"matrix must be (..., 3, 3), got {tuple(matrix.shape)}")
    a = matrix
    q = (a[..., 0, 0] + a[..., 1, 1] + a[..., 2, 2]) / 3.0
    off = a[..., 0, 1] ** 2 + a[..., 0, 2] ** 2 + a[..., 1, 2] ** 2
    spread = (a[..., 0, 0] - q) ** 2 + (a[..., 1, 1] - q) ** 2 + (a[..., 2, 2] - q) ** 2 + 2.0 * off
    p = _safe_sqrt(spread / 6.0)
    safe_p = torch.where(p > 0, p, torch.ones_like(p))
    # B = (A - qI) / p, whose Frobenius norm^2 is 6, so its determinant's rounding stays small.
    b00, b11, b22 = ((a[..., i, i] - q) / safe_p for i in range(3))
    b01, b02, b12 = (a[..., i, j] / safe_p for i, j in ((0, 1), (0, 2), (1, 2)))
    det = b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02)
    phi = torch.acos((det / 2.0).clamp(-1.0, 1.0)) / 3.0
    largest = q + 2.0 * p * torch.cos(phi)
    smallest = q + 2.0 * p * torch.cos(phi + 2.0 * np.pi / 3.0)
    return torch.stack([largest, 3.0 * q - largest - smallest, smallest], dim=-1)


def neighbourhood_eigenvalues(query: Tensor, reference: Tensor, k: int) -> Tensor:
    """(B, M, 3) query, (B, N, 3) reference -> (B, M, 3) covariance eigenvalues of its k nearest, largest first.

    The population covariance of the k nearest reference points (squared units of the points).
    On a branch, where the neighbourhood is longer than the diameter, the first follows its axis
    and the other two its cross-section, whose square roots grow with the radius: a radius cue
    that needs no centre (a shorter neighbourhood swaps the axis and the cross-section).
    The search is :func:`knn` (brute force), so this traces into an ONNX graph.
    """
    _check_pair(query, reference, ("query", "reference"))
    _, index = knn(query, reference, k)
    neighbours = gather_neighbours(reference, index)  # (B, M, k, 3)
    rel = neighbours - neighbours.mean(dim=2, keepdim=True)
    covariance = rel.transpose(2, 3) @ rel / k
    return symmetric_eigenvalues_3x3(covariance).clamp_min(0.0)


def _check_tube(points: Tensor, centres: Tensor, radii: Tensor) -> None:
    _check_pair(points, centres, ("points", "centres"))
    if centres.shape[-1] != 3 or centres.shape[1] < 2:
        raise ValueError(f"centres must be (B, S >= 2, 3), got {tuple(centres.shape)}")
    if radii.shape != centres.shape[:2]:
        raise ValueError(f"radii must be {tuple(centres.shape[:2])}, got {tuple(radii.shape)}")


def local_axes(centres: Tensor) -> tuple[Tensor, Tensor]:
    """(B, S, 3) centres -> (B, S, 3) unit axis toward each centre's nearest other centre, (B, S) that spacing."""
    order = torch.arange(centres.shape[1], device=centres.device)
    itself = order.unsqueeze(1) == order  # not torch.diag or a boolean eye: ONNX / onnxruntime lack them
    neighbour = square_distances(centres, centres).detach().masked_fill(itself, float("inf")).argmin(dim=2)
    towards = torch.gather(centres, 1, neighbour.unsqueeze(-1).expand_as(centres)) - centres
    spacing = _safe_sqrt((towards ** 2).sum(-1))
    return towards / spacing.clamp_min(1e-12).unsqueeze(-1), spacing


def _from_local_axis(points: Tensor, centres: Tensor, axis: Tensor, index: Tensor) -> tuple[Tensor, Tensor]:
    """(B, N, 3) points, (B, N) index of their centre -> (B, N, 3) vector from that centre's axis, (B, N) offset along it."""
    rel, direction = points - gather_points(centres, index), gather_points(axis, index)
    along = (rel * direction).sum(-1)
    return rel - along.unsqueeze(-1) * direction, along


def axis_offsets(points: Tensor, centres: Tensor, radii: Tensor, reach: float) -> tuple[Tensor, Tensor, Tensor]:
    """(B, N, 3) points, (B, S, 3) centres, (B, S) radii -> (B, N, 3) perpendicular vector from the local axis,
    (B, N) index of the nearest centre, (B, N) near; the axis and near as in :func:`surface_offsets`."""
    _check_tube(points, centres, radii)
    s, r = centres.detach(), radii.detach()
    axis, spacing = local_axes(s)
    index = _nearest_index(points.detach(), s, DEFAULT_CHUNK)
    perp_vector, along = _from_local_axis(points, s, axis, index)
    radius = r.gather(1, index)
    near = (_safe_sqrt((perp_vector ** 2).sum(-1)) <= reach * radius) & (along.abs() <= spacing.gather(1, index))
    return perp_vector, index, near


def surface_offsets(points: Tensor, centres: Tensor, radii: Tensor, reach: float) -> tuple[Tensor, Tensor]:
    """(B, N, 3) points, (B, S, 3) skeleton centres, (B, S) radii -> (B, N) signed offset from the surface, (B, N) near.

    offset = distance to the local axis - its radius (negative inside the branch), where the
    local axis runs through a point's nearest centre toward that centre's nearest other centre
    (a chain of centres in any order). near: the point lies within reach x that radius of the
    axis and within one centre spacing along it (False for sub-branches, the trunk around the
    junction and points past the ends). Differentiable in points; centres and radii are constant.
    """
    perp_vector, index, near = axis_offsets(points, centres, radii, reach)
    return _safe_sqrt((perp_vector ** 2).sum(-1)) - radii.detach().gather(1, index), near


def push_out_of_tube(points: Tensor, centres: Tensor, radii: Tensor) -> Tensor:
    """(B, N, 3) points, (B, S, 3) skeleton centres, (B, S) radii -> (B, N, 3), no point left inside the tube.

    A point lying inside its local tube (as in :func:`axis_offsets`: within the radius of the
    axis through its nearest centre and within one centre spacing along it) moves straight out
    from that axis onto the surface; every other point is returned as it was. Differentiable in
    all three inputs, so a chamfer on the result trains the radii; the search is brute force
    (argmin), so it traces into an ONNX graph.
    """
    _check_tube(points, centres, radii)
    axis, spacing = local_axes(centres)
    with torch.no_grad():
        index = square_distances(points, centres).argmin(dim=2)  # (B, N)
    perp_vector, along = _from_local_axis(points, centres, axis, index)
    perp = _safe_sqrt((perp_vector ** 2).sum(-1))
    radius = radii.gather(1, index)
    inside = (perp < radius) & (along.abs() <= spacing.gather(1, index))
    outward = (radius - perp) / perp.clamp_min(1e-6)  # a point on the axis stays put, its gradient finite
    return points + torch.where(inside, outward, torch.zeros_like(outward)).unsqueeze(-1) * perp_vector


def _plane_basis(axes: Tensor) -> tuple[Tensor, Tensor]:
    """(..., 3) unit axes -> two (..., 3) unit vectors that complete each to a right-handed frame."""
    x_like = axes[..., :1].abs() < 0.9  # a helper not parallel to the axis
    helper = torch.where(x_like, torch.tensor([1.0, 0.0, 0.0], dtype=axes.dtype, device=axes.device),
                         torch.tensor([0.0, 1.0, 0.0], dtype=axes.dtype, device=axes.device))
    u = torch.cross(axes, helper.expand_as(axes), dim=-1)
    u = u / _safe_sqrt((u ** 2).sum(-1, keepdim=True)).clamp_min(1e-12)
    return u, torch.cross(axes, u, dim=-1)


SLAB_TAPER = 0.2  # the outer part of slab_circle_fit's window over which its weights taper


def _taper(distance: Tensor) -> Tensor:
    """Weight 1 up to 1 - SLAB_TAPER of the window, falling linearly to 0 at its edge (distance 1)."""
    return ((1.0 - distance) / SLAB_TAPER).clamp(0.0, 1.0)


def _along(points: Tensor, centres: Tensor, directions: Tensor) -> Tensor:
    """(B, N, 3) points, (B, K, 3) centres and directions -> (B, K, N) (point - centre) . direction.

    As one matrix product less each centre's own projection: no (B, K, N, 3) offsets are held, which at a
    whole scan's N are what bound the memory and the time (real2sim.sampling.MAX_SCAN_POINTS).
    """
    return directions @ points.transpose(1, 2) - (directions * centres).sum(-1, keepdim=True)


def scan_axes(points: Tensor, centres: Tensor, start_axes: Tensor, radius: float, min_points: int = 8,
              iterations: int = 8) -> tuple[Tensor, Tensor]:
    """(B, N, 3) points, (B, K, 3) centres and unit start axes -> (B, K, 3) unit axes, (B, K) found.

    Each axis is the dominant direction of the points within radius of its centre (weighted 1 but over the
    ball's outer fifth, SLAB_TAPER): their covariance's top eigenvector, by power iteration from the start
    axis and signed like it. Where the points weigh less than min_points (found False) the start axis is
    kept. On a branch a ball a few diameters wide holds a piece of it longer than it is wide, whose long
    direction is its axis. Matrix products only (no (B, K, N, 3) offsets), so it traces into an ONNX graph.
    """
    _check_pair(points, centres, ("points", "centres"))
    if start_axes.shape != centres.shape:
        raise ValueError(f"start_axes must be {tuple(centres.shape)}, got {tuple(start_axes.shape)}")
    if radius <= 0:
        raise ValueError(f"radius must be > 0, got {radius}")
    w = _taper(_safe_sqrt(square_distances(centres, points)) / radius).to(points.dtype)
    total = w.sum(-1, keepdim=True)
    # About the centres' mean, not the origin: in metres far from it the second moments would lose the
    # ball's covariance to float32 rounding.
    shifted = points - centres.mean(dim=1, keepdim=True)
    mean = (w @ shifted) / total.clamp_min(1e-12)
    products = (shifted.unsqueeze(-1) * shifted.unsqueeze(-2)).flatten(2)  # (B, N, 9)
    second = ((w @ products) / total.clamp_min(1e-12)).unflatten(-1, (3, 3))
    covariance = second - mean.unsqueeze(-1) * mean.unsqueeze(-2)
    axis = start_axes
    for _ in range(iterations):
        axis = (covariance @ axis.unsqueeze(-1)).squeeze(-1)
        axis = axis / _safe_sqrt((axis * axis).sum(-1, keepdim=True)).clamp_min(1e-30)
    axis = torch.where((axis * start_axes).sum(-1, keepdim=True) < 0, -axis, axis)
    found = (total.squeeze(-1) >= min_points) & ((axis * axis).sum(-1) > 0.5)
    return torch.where(found.unsqueeze(-1), axis, start_axes), found


def slab_circle_fit(points: Tensor, centres: Tensor, axes: Tensor, half_length: float, reach: float,
                    min_points: int = 8) -> tuple[Tensor, Tensor, Tensor]:
    """Algebraic (Kasa) circle of the points in a slab around each centre, in the plane across its axis.

    (B, N, 3) points, (B, K, 3) centres, (B, K, 3) unit axes -> (B, K) radius, (B, K, 3) shift from
    the centre to the circle's centre (across the axis), (B, K) valid. The slab holds the points
    within half_length of the centre along the axis and within reach of it across, weighted 1 but
    over its outer fifth (SLAB_TAPER), where the weight falls to 0; a fit is valid with a total
    weight of at least min_points, a non-singular system and a circle no wider than the slab's
    reach (a near-flat patch fits a huge circle). Invalid fits give radius 0 and shift 0. Units
    are the points'. A partial scan of a branch sees an arc of its circle, which the fit reads
    without the mean distance's bias toward the scanned side. Arithmetic only (about the slab's
    mean, a 2x2 solve), so it traces into an ONNX graph; no gradient is meant to pass it (callers detach).
    """
    _check_pair(points, centres, ("points", "centres"))
    if axes.shape != centres.shape:
        raise ValueError(f"axes must be {tuple(centres.shape)}, got {tuple(axes.shape)}")
    if half_length <= 0 or reach <= 0:
        raise ValueError(f"half_length and reach must be > 0, got {half_length}, {reach}")
    u, v = _plane_basis(axes)
    # In units of the reach, so the normal equations stay well scaled in float32.
    along = _along(points, centres, axes)
    x = _along(points, centres, u) / reach
    y = _along(points, centres, v) / reach
    # Weights taper to 0 over the slab's outer fifth, so that a point on its edge does not flip the fit
    # (and torch and onnxruntime, which may round it to either side, agree).
    w = (_taper(along.abs() / half_length) * _taper(_safe_sqrt(x * x + y * y))).to(points.dtype)
    sw = w.sum(-1)
    # About the slab's weighted mean, the least squares of 2 a x + 2 b y + c = x^2 + y^2 separate:
    # c is the mean of x^2 + y^2, and (a, b) solve a 2x2 system (better conditioned in float32, too).
    mean_x = (w * x).sum(-1) / sw.clamp_min(1.0)
    mean_y = (w * y).sum(-1) / sw.clamp_min(1.0)
    x, y = x - mean_x.unsqueeze(-1), y - mean_y.unsqueeze(-1)
    z = x * x + y * y
    sxx, syy, sxy = (w * x * x).sum(-1), (w * y * y).sum(-1), (w * x * y).sum(-1)
    sxz, syz = (w * x * z).sum(-1), (w * y * z).sum(-1)
    det = sxx * syy - sxy * sxy
    # Relative to the diagonal's product, so the test does not depend on the point count.
    solvable = det > 1e-9 * (sxx * syy).clamp_min(1e-30)
    safe_det = torch.where(solvable, det, torch.ones_like(det))
    a = (sxz * syy - syz * sxy) / (2.0 * safe_det)
    b = (syz * sxx - sxz * sxy) / (2.0 * safe_det)
    square = (w * z).sum(-1) / sw.clamp_min(1e-12) + a * a + b * b
    valid = solvable & (sw >= min_points) & (square > 0) & (square <= 1.0)
    radius = torch.where(valid, reach * _safe_sqrt(square.clamp_min(0.0)), torch.zeros_like(square))
    shift = reach * ((a + mean_x).unsqueeze(-1) * u + (b + mean_y).unsqueeze(-1) * v)
    return radius, torch.where(valid.unsqueeze(-1), shift, torch.zeros_like(shift)), valid
