"""training.ops against brute-force numpy references (float32 and float64, several shapes)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from training import ops  # noqa: E402

DTYPES = [torch.float32, torch.float64]
SEARCHES = ["brute"] + (["kdtree"] if ops.cKDTree is not None else [])
SHAPES = [(1, 17, 9), (2, 64, 100), (3, 257, 130)]  # (B, N, M)


def tol(dtype):
    return dict(rtol=1e-4, atol=1e-5) if dtype == torch.float32 else dict(rtol=1e-10, atol=1e-12)


def cloud(rng, b, n, dtype, scale=1.0, offset=0.0):
    return torch.from_numpy(rng.random((b, n, 3)) * scale + offset).to(dtype)


# ---- numpy references --------------------------------------------------------------

def np_sqdist(a, b):
    diff = a[:, :, None, :] - b[:, None, :, :]
    return (diff * diff).sum(-1)


def np_fps(points, count):
    out = np.zeros((points.shape[0], count), dtype=np.int64)
    for s, p in enumerate(points):
        nearest = np.full(len(p), np.inf, dtype=p.dtype)
        current = 0
        for i in range(count):
            out[s, i] = current
            diff = p - p[current]
            nearest = np.minimum(nearest, (diff * diff).sum(-1))
            current = int(np.argmax(nearest))
    return out


def np_ball_query(query, reference, radius, k):
    d = np_sqdist(query, reference)
    out = np.zeros(query.shape[:2] + (k,), dtype=np.int64)
    for s in range(query.shape[0]):
        for m in range(query.shape[1]):
            inside = [j for j in range(reference.shape[1]) if d[s, m, j] < radius * radius][:k]
            if not inside:
                inside = [int(np.argmin(d[s, m]))]
            out[s, m] = inside + [inside[0]] * (k - len(inside))
    return out


def np_chamfer(a, b, norm):
    d = np_sqdist(a, b)
    ab, ba = d.min(2), d.min(1)
    if norm == "l2":
        return ab.mean(1) + ba.mean(1)
    return (np.sqrt(ab).mean(1) + np.sqrt(ba).mean(1)) / 2


def np_fscore(p, g, th):
    d = np.sqrt(np_sqdist(p, g))
    precision = (d.min(2) < th).mean(1)
    recall = (d.min(1) < th).mean(1)
    total = precision + recall
    return np.where(total > 0, 2 * precision * recall / np.where(total > 0, total, 1), 0.0)


# ---- furthest point sampling -------------------------------------------------------

FPS_LOOPS = {"public": ops.furthest_point_sample, "torch": ops._furthest_point_sample_torch,
             "numpy": ops._furthest_point_sample_numpy}


@pytest.mark.parametrize("loop", sorted(FPS_LOOPS))
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("b,n,count", [(1, 10, 10), (2, 100, 17), (4, 513, 128)])
def test_fps_matches_numpy_greedy(loop, dtype, b, n, count):
    rng = np.random.default_rng(n + count)
    pts = cloud(rng, b, n, dtype, scale=3.0, offset=-1.0)
    got = FPS_LOOPS[loop](pts, count)
    assert got.dtype == torch.long and got.shape == (b, count)
    np.testing.assert_array_equal(got.numpy(), np_fps(pts.numpy(), count))
    assert (got[:, 0] == 0).all()
    assert all(len(set(row.tolist())) == count for row in got)  # distinct points, no repeats


def test_fps_count_validation_and_edges():
    pts = torch.rand(2, 5, 3)
    with pytest.raises(ValueError):
        ops.furthest_point_sample(pts, 6)
    with pytest.raises(ValueError):
        ops.furthest_point_sample(pts, -1)
    assert ops.furthest_point_sample(pts, 0).shape == (2, 0)
    full = ops.furthest_point_sample(pts, 5)
    assert sorted(full[0].tolist()) == list(range(5))


@pytest.mark.parametrize("dtype", DTYPES)
def test_fps_torch_and_numpy_loops_pick_the_same_points(dtype):
    # The training step runs the numpy loop, the exported model the torch one: they must agree
    # exactly, on a cloud far from the origin, with duplicated points and exact ties.
    rng = np.random.default_rng(7)
    pts = cloud(rng, 8, 4096, dtype, scale=0.3, offset=100.0)
    pts[:, 2000:2100] = pts[:, :100]  # duplicates
    grid = torch.stack(torch.meshgrid(*[torch.arange(4.0)] * 3, indexing="ij"), -1).reshape(1, 64, 3)
    for cloud_ in (pts, grid.to(dtype).expand(2, -1, -1)):
        count = min(256, cloud_.shape[1])
        assert torch.equal(ops._furthest_point_sample_torch(cloud_, count),
                           ops._furthest_point_sample_numpy(cloud_, count))


def test_fps_traces_as_a_graph_not_as_constants():
    # Under tracing (the ONNX export) the torch loop must run: indices picked in numpy would be
    # recorded as constants and the traced graph would give the example's picks for every input.
    class Sampler(torch.nn.Module):
        def forward(self, points):
            return ops.furthest_point_sample(points, 6)

    rng = np.random.default_rng(3)
    example, other = cloud(rng, 1, 50, torch.float32), cloud(rng, 1, 50, torch.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        warnings.simplefilter("ignore", DeprecationWarning)  # torch.jit.trace is what the ONNX export uses
        traced = torch.jit.trace(Sampler(), (example,))
    assert torch.equal(traced(other), ops.furthest_point_sample(other, 6))
    assert not torch.equal(ops.furthest_point_sample(other, 6), ops.furthest_point_sample(example, 6))


def test_fps_is_deterministic_and_ignores_grad():
    pts = torch.rand(3, 200, 3, dtype=torch.float64, requires_grad=True)
    a = ops.furthest_point_sample(pts, 50)
    b = ops.furthest_point_sample(pts, 50)
    assert torch.equal(a, b) and not a.requires_grad


# ---- gathers and distances ---------------------------------------------------------

@pytest.mark.parametrize("dtype", DTYPES)
def test_gather_points_and_neighbours(dtype):
    rng = np.random.default_rng(1)
    pts = torch.from_numpy(rng.random((3, 40, 5))).to(dtype)
    idx = torch.from_numpy(rng.integers(0, 40, (3, 11)))
    nbr = torch.from_numpy(rng.integers(0, 40, (3, 11, 4)))
    np.testing.assert_array_equal(
        ops.gather_points(pts, idx).numpy(), np.take_along_axis(pts.numpy(), idx.numpy()[..., None], 1)
    )
    got = ops.gather_neighbours(pts, nbr)
    assert got.shape == (3, 11, 4, 5)
    want = np.stack([pts.numpy()[s][nbr.numpy()[s]] for s in range(3)])
    np.testing.assert_array_equal(got.numpy(), want)


def test_gather_points_gradient_accumulates():
    pts = torch.zeros(1, 3, 2, dtype=torch.float64, requires_grad=True)
    ops.gather_points(pts, torch.tensor([[2, 2, 0]])).sum().backward()
    np.testing.assert_array_equal(pts.grad[0, :, 0].numpy(), [1.0, 0.0, 2.0])


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("b,n,m", SHAPES)
def test_square_distances(dtype, b, n, m):
    rng = np.random.default_rng(n * m)
    a, c = cloud(rng, b, n, dtype), cloud(rng, b, m, dtype)
    got = ops.square_distances(a, c)
    assert got.shape == (b, n, m) and got.dtype == dtype
    np.testing.assert_allclose(got.numpy(), np_sqdist(a.numpy(), c.numpy()), **tol(dtype))


def test_square_distances_far_from_origin_and_nonnegative():
    # Metre-scale clouds tens of metres from the origin: the shift keeps float32 accurate.
    rng = np.random.default_rng(3)
    a = cloud(rng, 2, 300, torch.float32, scale=0.05, offset=40.0)
    got = ops.square_distances(a, a)
    assert (got >= 0).all()
    exact = np_sqdist(a.double().numpy(), a.double().numpy())
    # Unshifted, |a|^2 ~ 4800 in float32 would give errors ~1e-3 m^2 (distances ~ 3 cm).
    np.testing.assert_allclose(got.double().numpy(), exact, atol=1e-8)


# ---- knn -----------------------------------------------------------------------------

@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("b,n,m", SHAPES)
@pytest.mark.parametrize("k", [1, 4, 9])
def test_knn_matches_brute_force(dtype, b, n, m, k):
    rng = np.random.default_rng(k * n)
    q, r = cloud(rng, b, m, dtype), cloud(rng, b, n, dtype)
    k = min(k, n)
    d, idx = ops.knn(q, r, k)
    assert d.shape == idx.shape == (b, m, k) and idx.dtype == torch.long
    full = np_sqdist(q.numpy(), r.numpy())
    want = np.argsort(full, axis=-1, kind="stable")[..., :k]
    np.testing.assert_array_equal(idx.numpy(), want)
    np.testing.assert_allclose(d.numpy(), np.take_along_axis(full, want, -1), **tol(dtype))
    assert (d[..., 1:] >= d[..., :-1]).all()  # nearest first
    # chunked over queries: same neighbours (distances to matmul rounding only)
    d2, idx2 = ops.knn(q, r, k, chunk=7)
    assert torch.equal(idx, idx2)
    torch.testing.assert_close(d, d2, **tol(dtype))


@pytest.mark.parametrize("dtype", DTYPES)
def test_knn_ties_resolved_like_topk(dtype):
    # Integer grid with duplicated reference points: many exact ties, exact arithmetic.
    rng = np.random.default_rng(5)
    r = torch.from_numpy(rng.integers(0, 3, (2, 60, 3))).to(dtype)
    q = torch.from_numpy(rng.integers(0, 3, (2, 25, 3))).to(dtype)
    d, idx = ops.knn(q, r, 6)
    exact = torch.from_numpy(np_sqdist(q.numpy(), r.numpy()))
    want_d, want_idx = exact.topk(6, dim=-1, largest=False, sorted=True)
    assert torch.equal(idx, want_idx)
    assert torch.equal(d, want_d)


@pytest.mark.parametrize("search", SEARCHES)
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("b,n,m,k", [(1, 17, 9, 1), (2, 64, 100, 9), (3, 257, 130, 5)])
def test_knn_index_matches_brute_force(dtype, b, n, m, k, search):
    rng = np.random.default_rng(5 * n + m)
    q, r = cloud(rng, b, n, dtype, offset=2.0).requires_grad_(True), cloud(rng, b, m, dtype, offset=2.0)
    idx = ops.knn_index(q, r, k, chunk=7, search=search)
    assert idx.shape == (b, n, k) and idx.dtype == torch.long and not idx.requires_grad
    np.testing.assert_array_equal(idx.numpy(), np.argsort(np_sqdist(q.detach().numpy(), r.numpy()), axis=2)[..., :k])
    with pytest.raises(ValueError, match="k must be in"):
        ops.knn_index(q, r, m + 1, search=search)


def test_knn_validation():
    with pytest.raises(ValueError):
        ops.knn(torch.rand(1, 4, 3), torch.rand(1, 5, 3), 6)
    with pytest.raises(ValueError):
        ops.knn(torch.rand(1, 4, 3), torch.rand(2, 5, 3), 2)


# ---- ball query ----------------------------------------------------------------------

@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("b,n,m", SHAPES)
@pytest.mark.parametrize("radius,k", [(0.1, 4), (0.3, 16), (0.05, 3)])
def test_ball_query_matches_brute_force(dtype, b, n, m, radius, k):
    rng = np.random.default_rng(int(radius * 100) + k + n)
    q, r = cloud(rng, b, m, dtype), cloud(rng, b, n, dtype)
    got = ops.ball_query(q, r, radius, k)
    assert got.shape == (b, m, k) and got.dtype == torch.long
    np.testing.assert_array_equal(got.numpy(), np_ball_query(q.numpy(), r.numpy(), radius, k))


def test_ball_query_semantics():
    # Reference points on the x axis at 0, 1, ..., 9 (index i at x = i).
    ref = torch.zeros(1, 10, 3, dtype=torch.float64)
    ref[0, :, 0] = torch.arange(10, dtype=torch.float64)
    centres = torch.tensor([[[5.0, 0, 0], [0.2, 0, 0], [30.0, 0, 0], [5.5, 0, 0]]], dtype=torch.float64)
    got = ops.ball_query(centres, ref, radius=2.5, k=4)
    # index order (not distance order), at most k, strictly inside (none exactly at r here)
    assert got[0, 0].tolist() == [3, 4, 5, 6]
    # two found (0, 1, 2 are within 2.5 of 0.2 -> 0, 1, 2); remaining slot repeats the first
    assert got[0, 1].tolist() == [0, 1, 2, 0]
    # none inside: nearest neighbour (index 9) everywhere
    assert got[0, 2].tolist() == [9, 9, 9, 9]
    # 3 is exactly 2.5 from 5.5: outside (strict), so the ball holds 4..7
    assert got[0, 3].tolist() == [4, 5, 6, 7]
    # the boundary is exclusive, as pointnet2_ops: distance exactly 1 with radius 1
    assert ops.ball_query(centres[:, :1], ref, radius=1.0, k=3)[0, 0].tolist() == [5, 5, 5]
    # k larger than N: the extra slots repeat the first found index
    wide = ops.ball_query(centres[:, :1], ref, radius=100.0, k=12)[0, 0].tolist()
    assert wide == list(range(10)) + [0, 0]


def test_ball_query_scales_equal_one_query_per_scale():
    rng = np.random.default_rng(11)
    q, r = cloud(rng, 3, 40, torch.float32), cloud(rng, 3, 500, torch.float32)
    scales = [(0.05, 4), (0.1, 16), (0.3, 32), (0.02, 8)]
    assert (np_sqdist(q.numpy(), r.numpy()).min(-1) >= 0.02 ** 2).any()  # the last scale has empty balls
    groups = ops.ball_query_scales(q, r, scales)
    assert [g.shape for g in groups] == [(3, 40, k) for _, k in scales]
    for (radius, k), got in zip(scales, groups):
        np.testing.assert_array_equal(got.numpy(), np_ball_query(q.numpy(), r.numpy(), radius, k))
    with pytest.raises(ValueError):
        ops.ball_query_scales(q, r, [(0.1, 4), (0.2, 0)])


# ---- nearest neighbour, chamfer, F-score ------------------------------------------

@pytest.mark.parametrize("search", SEARCHES)
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("b,n,m", SHAPES)
def test_nearest_neighbour(dtype, b, n, m, search):
    rng = np.random.default_rng(n + 7 * m)
    a, c = cloud(rng, b, n, dtype), cloud(rng, b, m, dtype)
    dist, idx = ops.nearest_neighbour(a, c, chunk=5, search=search)
    full = np_sqdist(a.numpy(), c.numpy())
    np.testing.assert_array_equal(idx.numpy(), full.argmin(2))
    np.testing.assert_allclose(dist.numpy(), np.sqrt(full.min(2)), **tol(dtype))
    assert dist.dtype == dtype


@pytest.mark.parametrize("search", SEARCHES)
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("norm", ["l1", "l2"])
@pytest.mark.parametrize("b,n,m", SHAPES)
def test_chamfer_matches_numpy(dtype, norm, b, n, m, search):
    rng = np.random.default_rng(n * 3 + m)
    a, c = cloud(rng, b, n, dtype), cloud(rng, b, m, dtype)
    got = ops.chamfer_distance(a, c, norm=norm, chunk=33, search=search)
    assert got.shape == (b,) and got.dtype == dtype
    np.testing.assert_allclose(got.numpy(), np_chamfer(a.numpy(), c.numpy(), norm), **tol(dtype))


def test_chamfer_identical_clouds_is_zero_with_finite_gradient():
    a = torch.rand(2, 50, 3, dtype=torch.float64, requires_grad=True)
    for norm in ("l1", "l2"):
        cd = ops.chamfer_distance(a, a.detach().clone(), norm=norm)
        assert torch.equal(cd, torch.zeros(2, dtype=torch.float64))
        (g,) = torch.autograd.grad(cd.sum(), a)
        assert torch.isfinite(g).all()


@pytest.mark.parametrize("norm", ["l1", "l2"])
def test_chamfer_gradient_matches_finite_differences(norm):
    rng = np.random.default_rng(11)
    a = cloud(rng, 2, 12, torch.float64).requires_grad_(True)
    c = cloud(rng, 2, 9, torch.float64).requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda x, y: ops.chamfer_distance(x, y, norm=norm, chunk=4), (a, c), eps=1e-6, atol=1e-6
    )


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("norm", ["l1", "l2"])
def test_chunked_equals_unchunked_exactly(dtype, norm):
    rng = np.random.default_rng(13)
    a = cloud(rng, 3, 301, dtype, scale=0.2, offset=5.0).requires_grad_(True)
    c = cloud(rng, 3, 177, dtype, scale=0.2, offset=5.0).requires_grad_(True)
    ref = ops.chamfer_distance(a, c, norm=norm, chunk=None, search="brute")
    ref_grad = torch.autograd.grad(ref.sum(), (a, c))
    ref_nn = ops.nearest_neighbour(a, c, chunk=None, search="brute")
    for chunk in (1, 3, 64, 1000, 10**6):
        got = ops.chamfer_distance(a, c, norm=norm, chunk=chunk, search="brute")
        assert torch.equal(got, ref)
        for g, r in zip(torch.autograd.grad(got.sum(), (a, c)), ref_grad):
            assert torch.equal(g, r)
        nn = ops.nearest_neighbour(a, c, chunk=chunk, search="brute")
        assert torch.equal(nn[0], ref_nn[0]) and torch.equal(nn[1], ref_nn[1])


@pytest.mark.skipif(ops.cKDTree is None, reason="scipy is not installed")
@pytest.mark.parametrize("dtype", DTYPES)
def test_kdtree_search_gives_the_brute_force_pairs_and_gradients(dtype):
    # A branch-like cloud far from the origin, where the brute-force matmul expansion rounds most.
    rng = np.random.default_rng(29)
    a = cloud(rng, 2, 2000, dtype, scale=0.05, offset=3.0).requires_grad_(True)
    c = cloud(rng, 2, 1500, dtype, scale=0.05, offset=3.0).requires_grad_(True)
    brute_nn = ops.nearest_neighbour(a, c, search="brute")
    tree_nn = ops.nearest_neighbour(a, c, search="kdtree")
    assert torch.equal(tree_nn[1], brute_nn[1]) and torch.equal(tree_nn[0], brute_nn[0])
    for norm in ("l1", "l2"):
        brute = ops.chamfer_distance(a, c, norm=norm, search="brute")
        tree = ops.chamfer_distance(a, c, norm=norm, search="kdtree")
        assert torch.equal(tree, brute)
        for g, r in zip(torch.autograd.grad(tree.sum(), (a, c)), torch.autograd.grad(brute.sum(), (a, c))):
            assert torch.equal(g, r)
    auto = ops.chamfer_distance(a, c)  # CPU, finite, scipy present: the tree
    assert torch.equal(auto, ops.chamfer_distance(a, c, search="kdtree"))


@pytest.mark.skipif(ops.cKDTree is None, reason="scipy is not installed")
def test_kdtree_search_on_ties_and_empty_queries_and_nan():
    ref = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [1, 0, 0], [2, 0, 0]]])
    query = torch.tensor([[[0.5, 0, 0], [1, 0, 0], [1.9, 0, 0]]])
    dist, idx = ops.nearest_neighbour(query, ref, search="kdtree")
    assert torch.allclose(dist, torch.tensor([[0.5, 0.0, 0.1]]))  # the same distance whichever tied point
    assert idx[0, 1] in (1, 2) and idx[0, 2] == 3
    empty = ops.nearest_neighbour(torch.zeros(1, 0, 3), ref, search="kdtree")
    assert empty[0].shape == (1, 0) and empty[1].dtype == torch.long


@pytest.mark.skipif(ops.cKDTree is None, reason="scipy is not installed")
def test_auto_search_uses_the_tree_only_where_it_pays_and_can_run():
    small = torch.rand(1, 100, 3)
    large_a, large_b = torch.rand(1, 1100, 3), torch.rand(1, 1000, 3)
    assert not ops._uses_kdtree(small, small, "auto")  # below KDTREE_MIN_PAIRS brute force is faster
    assert ops._uses_kdtree(small, small, "kdtree")
    assert ops._uses_kdtree(large_a, large_b, "auto") and not ops._uses_kdtree(large_a, large_b, "brute")
    large_a[0, 0, 0] = float("nan")
    # A tree cannot hold NaN: "auto" falls back to brute force and answers as it always did.
    assert not ops._uses_kdtree(large_a, large_b, "auto")
    with pytest.raises(ValueError, match="needs finite points"):
        ops.nearest_neighbour(large_a, large_b, search="kdtree")
    assert torch.equal(ops.nearest_neighbour(large_a, large_b)[1],
                       ops.nearest_neighbour(large_a, large_b, search="brute")[1])


def test_search_choice_is_validated():
    a = torch.rand(1, 5, 3)
    with pytest.raises(ValueError, match="search must be one of"):
        ops.chamfer_distance(a, a, search="octree")
    if torch.cuda.is_available():
        with pytest.raises(ValueError, match="needs scipy and CPU tensors"):
            ops.nearest_neighbour(a.cuda(), a.cuda(), search="kdtree")


def test_chamfer_rejects_unknown_norm():
    with pytest.raises(ValueError):
        ops.chamfer_distance(torch.rand(1, 3, 3), torch.rand(1, 3, 3), norm="l3")


@pytest.mark.parametrize("search", SEARCHES)
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("threshold", [0.01, 0.05, 0.2])
def test_fscore_matches_numpy(dtype, threshold, search):
    rng = np.random.default_rng(17)
    p, g = cloud(rng, 3, 200, dtype), cloud(rng, 3, 150, dtype)
    got = ops.fscore(p, g, threshold, chunk=50, search=search)
    assert got.shape == (3,) and got.dtype == dtype
    np.testing.assert_allclose(got.numpy(), np_fscore(p.numpy(), g.numpy(), threshold), **tol(dtype))


def test_fscore_extremes():
    p = torch.rand(2, 30, 3)
    assert torch.equal(ops.fscore(p, p.clone(), 1e-3), torch.ones(2))
    assert torch.equal(ops.fscore(p, p + 10.0, 0.1), torch.zeros(2))


# ---- device / dtype agnostic --------------------------------------------------------

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.mark.parametrize("device", DEVICES)
def test_outputs_follow_input_device_and_dtype(device):
    a = torch.rand(2, 40, 3, dtype=torch.float64, device=device)
    c = torch.rand(2, 30, 3, dtype=torch.float64, device=device)
    outs = [
        ops.furthest_point_sample(a, 8),
        ops.square_distances(a, c),
        *ops.knn(a, c, 3),
        ops.ball_query(a, c, 0.3, 5),
        *ops.nearest_neighbour(a, c),
        ops.chamfer_distance(a, c),
        ops.fscore(a, c, 0.1),
    ]
    for out in outs:
        assert out.device.type == device
        assert out.dtype in (torch.long, torch.float64)
    if device == "cuda":  # same answers as on the CPU
        assert torch.equal(ops.furthest_point_sample(a.cpu(), 8), outs[0].cpu())
        torch.testing.assert_close(ops.chamfer_distance(a.cpu(), c.cpu()), outs[7].cpu())


# ---- surface offsets ---------------------------------------------------------------

def np_axis_geometry(points, centres, radii, reach):
    """One point at a time: nearest centre, its nearest other centre gives the axis; perpendicular vectors,
    surface offsets, nearest centre and near."""
    vectors, offsets = np.zeros(points.shape), np.zeros(points.shape[:2])
    index, near = np.zeros(points.shape[:2], dtype=int), np.zeros(points.shape[:2], dtype=bool)
    for b in range(len(points)):
        for n, p in enumerate(points[b]):
            i = int(np.argmin(np.linalg.norm(centres[b] - p, axis=1)))
            others = np.linalg.norm(centres[b] - centres[b, i], axis=1)
            others[i] = np.inf
            j = int(np.argmin(others))
            axis = (centres[b, j] - centres[b, i]) / others[j]
            rel = p - centres[b, i]
            along = rel @ axis
            vectors[b, n] = rel - along * axis
            perp = np.linalg.norm(vectors[b, n])
            offsets[b, n], index[b, n] = perp - radii[b, i], i
            near[b, n] = perp <= reach * radii[b, i] and abs(along) <= others[j]
    return vectors, offsets, index, near


def np_surface_offsets(points, centres, radii, reach):
    _, offsets, _, near = np_axis_geometry(points, centres, radii, reach)
    return offsets, near


def random_chain(seed, count, spread):
    """Two samples of 30 skeleton centres (in any order) along a bent curve, radii 0.02-0.03, and count points
    scattered spread around random centres: numpy (2, 30, 3), (2, 30), (2, count, 3)."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, 30)
    chain = np.stack([0.2 * np.sin(2 * t), 0.1 * t, t], axis=-1)[None] + 0.003 * rng.normal(size=(2, 30, 3))
    chain = np.stack([c[rng.permutation(30)] for c in chain])
    radii = 0.02 + 0.01 * rng.random((2, 30))
    return chain, radii, chain[:, rng.integers(0, 30, count)] + spread * rng.normal(size=(2, count, 3))


def test_arc_length_from_first_matches_numpy():
    rng = np.random.default_rng(5)
    points = rng.normal(size=(3, 40, 3))
    expected = np.concatenate([np.zeros((3, 1)), np.cumsum(np.linalg.norm(np.diff(points, axis=1), axis=-1), 1)], 1)
    arc = ops.arc_length_from_first(torch.tensor(points))
    np.testing.assert_allclose(arc.numpy(), expected, rtol=1e-12)
    assert ops.arc_length_from_first(torch.zeros(1, 1, 3)).tolist() == [[0.0]]


@pytest.mark.parametrize("dtype", DTYPES)
def test_surface_offsets_match_numpy(dtype):
    chain, radii, points = random_chain(7, 200, 0.03)
    f = lambda a: torch.from_numpy(a).to(dtype)  # noqa: E731
    offsets, near = ops.surface_offsets(f(points), f(chain), f(radii), reach=1.5)
    want_offsets, want_near = np_surface_offsets(points, chain, radii, 1.5)
    np.testing.assert_allclose(offsets.numpy(), want_offsets, **tol(dtype))
    assert (near.numpy() == want_near).mean() > 0.99  # a point exactly on a cut-off may round either way
    assert 0.2 < want_near.mean() < 0.9


@pytest.mark.parametrize("dtype", DTYPES)
def test_axis_offsets_match_numpy(dtype):
    chain, radii, points = random_chain(8, 200, 0.03)
    f = lambda a: torch.from_numpy(a).to(dtype)  # noqa: E731
    vectors, index, near = ops.axis_offsets(f(points), f(chain), f(radii), reach=1.5)
    want_vectors, _, want_index, want_near = np_axis_geometry(points, chain, radii, 1.5)
    np.testing.assert_allclose(vectors.numpy(), want_vectors, **tol(dtype))
    assert (index.numpy() == want_index).all()
    assert (near.numpy() == want_near).mean() > 0.99


def test_surface_offsets_of_a_cylinder_and_a_ring_outside_it():
    centres = torch.stack([torch.zeros(40), torch.zeros(40), torch.linspace(0, 0.39, 40)], -1)[None]
    radii = torch.full((1, 40), 0.02)
    phi = torch.linspace(0, 2 * np.pi, 36)[:-1]
    ring = torch.stack([torch.cos(phi), torch.sin(phi), torch.zeros_like(phi)], -1)
    heights = torch.tensor([0.103, 0.2, 0.255])[:, None, None] * torch.tensor([0, 0, 1.0])
    on = (heights + 0.02 * ring).reshape(1, -1, 3)
    offsets, near = ops.surface_offsets(on, centres, radii, 1.5)
    assert near.all() and offsets.abs().max() < 1e-6
    offsets, near = ops.surface_offsets(on * torch.tensor([1.2, 1.2, 1.0]), centres, radii, 1.5)
    assert near.all() and torch.allclose(offsets, torch.full_like(offsets, 0.004), atol=1e-6)
    _, near = ops.surface_offsets(on * torch.tensor([1.6, 1.6, 1.0]) + torch.tensor([0, 0, 0.5]), centres, radii, 1.5)
    assert not near.any()  # off the axis (1.6 radii) and past its end


def np_push_out_of_tube(points, centres, radii):
    """One point at a time: a point inside its local tube (reach 1) moves out from the axis onto the surface."""
    vectors, offsets, index, inside = np_axis_geometry(points, centres, radii, 1.0)
    inside &= offsets < 0
    pushed = points.copy()
    for b, n in zip(*np.nonzero(inside)):
        perp = np.linalg.norm(vectors[b, n])
        pushed[b, n] += (radii[b, index[b, n]] - perp) / perp * vectors[b, n]
    return pushed, inside


@pytest.mark.parametrize("dtype", DTYPES)
def test_push_out_of_tube_matches_numpy(dtype):
    chain, radii, points = random_chain(9, 300, 0.02)
    f = lambda a: torch.from_numpy(a).to(dtype)  # noqa: E731
    pushed = ops.push_out_of_tube(f(points), f(chain), f(radii)).numpy()
    want, inside = np_push_out_of_tube(points, chain, radii)
    assert 0.2 < inside.mean() < 0.8
    np.testing.assert_allclose(pushed, want, **tol(dtype))
    assert (pushed[~inside] == f(points).numpy()[~inside]).all()  # moved by exactly 0


def test_push_out_of_tube_puts_a_filled_cylinder_on_its_surface_and_trains_the_radii():
    centres = torch.stack([torch.zeros(40), torch.zeros(40), torch.linspace(0, 0.39, 40)], -1)[None]
    radii = torch.full((1, 40), 0.02, requires_grad=True)
    rng = np.random.default_rng(10)
    filled = torch.from_numpy(np.column_stack([rng.uniform(-0.019, 0.019, (500, 2)), rng.uniform(0.05, 0.35, 500)]))
    across = filled[:, :2].norm(dim=1)
    filled = filled[(across > 1e-3) & (across < 0.019)].float()[None]  # a blob filling the tube
    outside = torch.tensor([[[0.03, 0.0, 0.2], [0.0, 0.01, 0.45], [0.0, 0.0, -0.05]]])  # off the axis, past both ends
    pushed = ops.push_out_of_tube(torch.cat([filled, outside], 1), centres, radii)
    torch.testing.assert_close(pushed[0, :-3, :2].norm(dim=1), torch.full((filled.shape[1],), 0.02))
    torch.testing.assert_close(pushed[0, :-3, 2], filled[0, :, 2])  # radially, not along the axis
    assert torch.equal(pushed[:, -3:], outside)
    pushed[0, :-3, :2].norm(dim=1).sum().backward()
    assert radii.grad.sum() == pytest.approx(filled.shape[1], rel=1e-5)  # each pushed point sits at its radius


def test_push_out_of_tube_rejects_mismatched_radii():
    with pytest.raises(ValueError, match="radii must be"):
        ops.push_out_of_tube(torch.zeros(1, 5, 3), torch.rand(1, 4, 3), torch.ones(1, 3))


# ---- covariance eigenvalues --------------------------------------------------------

@pytest.mark.parametrize("dtype", DTYPES)
def test_symmetric_eigenvalues_3x3_match_numpy(dtype):
    rng = np.random.default_rng(0)
    spread = rng.normal(size=(200, 6, 3)) * rng.random((200, 1, 3)) * 3.0  # anisotropic, some near-flat
    matrices = np.einsum("nki,nkj->nij", spread, spread) / 6.0
    rotation, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    special = np.stack([np.eye(3) * 2.0, np.diag([1.0, 0.0, 0.0]), rotation @ np.diag([4.0, 1.0, 1.0]) @ rotation.T,
                        rotation @ np.diag([3.0, 3.0, 0.5]) @ rotation.T, np.zeros((3, 3))])  # repeated roots
    matrices = np.concatenate([matrices, special])
    got = ops.symmetric_eigenvalues_3x3(torch.from_numpy(matrices).to(dtype)).double().numpy()
    want = np.linalg.eigvalsh(matrices)[:, ::-1]
    scale = np.abs(want).max(axis=1, keepdims=True)
    atol = 1e-3 if dtype == torch.float32 else 1e-7  # relative to each matrix's largest; repeated roots cost sqrt(eps)
    assert np.all(np.abs(got - want) <= atol * np.maximum(scale, 1e-12))
    assert np.all(np.diff(got, axis=1) <= atol * scale)  # largest first


def test_symmetric_eigenvalues_3x3_rejects_other_shapes():
    with pytest.raises(ValueError, match=r"\(\.\.\., 3, 3\)"):
        ops.symmetric_eigenvalues_3x3(torch.zeros(2, 3, 2))


@pytest.mark.parametrize("dtype", DTYPES)
def test_neighbourhood_eigenvalues_match_numpy(dtype):
    rng = np.random.default_rng(3)
    query, reference = cloud(rng, 2, 9, dtype), cloud(rng, 2, 80, dtype)
    got = ops.neighbourhood_eigenvalues(query, reference, 10).double().numpy()
    q, r = query.double().numpy(), reference.double().numpy()
    nearest = np.argsort(np_sqdist(q, r), axis=-1)[..., :10]
    for b in range(2):
        for m in range(9):
            want = np.linalg.eigvalsh(np.cov(r[b, nearest[b, m]].T, bias=True))[::-1]
            np.testing.assert_allclose(got[b, m], want, atol=1e-5 if dtype == torch.float32 else 1e-10)


def test_neighbourhood_eigenvalues_of_a_scanned_half_cylinder_grow_with_its_radius():
    # The scanned half of a branch (180 degrees of arc, 20 cm long), queried near its axis with a
    # neighbourhood longer than its diameter: the two cross-section spreads are r sqrt(1/2) across the
    # arc and r sqrt(1/2 - 4/pi^2) in depth, whatever the radius. (Shorter neighbourhoods swap the
    # order of the axis and the cross-section; the radius head sees all three.)
    rng = np.random.default_rng(1)
    angle, along = rng.uniform(0.0, np.pi, 8000), rng.uniform(-0.1, 0.1, 8000)
    for radius in (0.004, 0.008, 0.012):
        surface = np.stack([radius * np.cos(angle), radius * np.sin(angle), along], axis=1)
        query = torch.tensor([[[0.0, 0.0, 0.0], [0.0, radius / 3, 0.03]]])
        eigenvalues = ops.neighbourhood_eigenvalues(query, torch.from_numpy(surface[None]), 2400)[0].numpy()
        across, depth = np.sqrt(eigenvalues[:, 1]), np.sqrt(eigenvalues[:, 2])
        np.testing.assert_allclose(across, radius * np.sqrt(0.5), rtol=0.05)
        np.testing.assert_allclose(depth, radius * np.sqrt(0.5 - 4.0 / np.pi ** 2), rtol=0.05)


# ---- circle of the points in a slab across an axis -------------------------------------

def np_slab_circle(points, centre, axis, half_length, reach, min_points):
    """Brute force: the slab's weighted points in an explicit plane basis, circle by lstsq; None if not valid."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(axis, helper)
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    rel = points - centre
    x, y, along = rel @ u, rel @ v, rel @ axis
    taper = ops.SLAB_TAPER
    weight = (np.clip((1 - np.abs(along) / half_length) / taper, 0, 1)
              * np.clip((1 - np.hypot(x, y) / reach) / taper, 0, 1))
    if weight.sum() < min_points:
        return None
    root = np.sqrt(weight)  # weighted least squares: each row scaled by the square root of its weight
    design = np.stack([2 * x, 2 * y, np.ones_like(x)], 1) * root[:, None]
    (a, b, c), *_ = np.linalg.lstsq(design, (x * x + y * y) * root, rcond=None)
    radius = np.sqrt(c + a * a + b * b)
    return (radius, a * u + b * v) if radius <= reach else None


def noisy_arc(rng, radius, start_deg, end_deg, count, half_length, noise):
    angle = np.deg2rad(rng.uniform(start_deg, end_deg, count))
    r = radius + rng.normal(0.0, noise, count)
    return np.stack([r * np.cos(angle), r * np.sin(angle), rng.uniform(-half_length, half_length, count)], 1)


@pytest.mark.parametrize("dtype", DTYPES)
def test_slab_circle_fit_matches_numpy(dtype):
    rng = np.random.default_rng(5)
    surface = noisy_arc(rng, 0.03, 0, 200, 300, 0.05, 0.002)
    centres = np.array([[0.01, -0.005, 0.0], [0.0, 0.01, 0.03], [0.0, 0.0, 0.5], [0.005, 0.0, -0.02]])
    axes = np.array([[0.0, 0.0, 1.0], [0.1, 0.0, 1.0], [0.0, 0.0, 1.0], [0.95, 0.0, 0.3]])
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    radius, shift, valid = ops.slab_circle_fit(
        torch.from_numpy(surface[None]).to(dtype), torch.from_numpy(centres[None]).to(dtype),
        torch.from_numpy(axes[None]).to(dtype), half_length=0.01, reach=0.06)
    atol = 1e-4 if dtype == torch.float32 else 1e-9
    for k in range(len(centres)):
        want = np_slab_circle(surface, centres[k], axes[k], 0.01, 0.06, 8)
        assert bool(valid[0, k]) == (want is not None)
        if want is None:
            assert float(radius[0, k]) == 0.0 and not shift[0, k].any()
        else:
            np.testing.assert_allclose(float(radius[0, k]), want[0], atol=atol)
            np.testing.assert_allclose(shift[0, k].double().numpy(), want[1], atol=atol)
    assert not bool(valid[0, 2])  # no point within 1 cm of z = 0.5


def test_slab_circle_fit_finds_the_axis_of_a_scanned_half_branch_from_off_axis_centres():
    # A partial scan sees about half of a branch's circle. From centres a radius off the axis, the
    # fit still reads the radius (within the scan noise) and its shift leads back to the axis.
    rng = np.random.default_rng(2)
    for true_radius in (0.01, 0.02, 0.04):
        surface = noisy_arc(rng, true_radius, 10, 170, 2000, 0.1, 0.0005)
        centres = np.array([[0.0, true_radius, 0.0], [true_radius, 0.0, 0.02], [0.0, 0.0, -0.04]])
        radius, shift, valid = ops.slab_circle_fit(
            torch.from_numpy(surface[None]), torch.from_numpy(centres[None]),
            torch.tensor([[[0.0, 0.0, 1.0]] * 3], dtype=torch.float64), half_length=0.01, reach=0.1)
        assert valid.all()
        np.testing.assert_allclose(radius[0].numpy(), true_radius, rtol=0.03)
        on_axis = centres + shift[0].numpy()
        np.testing.assert_allclose(on_axis[:, :2], 0.0, atol=0.05 * true_radius)
        np.testing.assert_allclose(shift[0, :, 2].numpy(), 0.0, atol=1e-12)  # the shift is across the axis


def test_slab_circle_fit_rejects_too_few_points_a_flat_patch_and_bad_arguments():
    rng = np.random.default_rng(4)
    flat = np.stack([rng.uniform(-0.05, 0.05, 400), np.full(400, 0.02), rng.uniform(-0.01, 0.01, 400)], 1)
    few = noisy_arc(rng, 0.02, 0, 180, 7, 0.01, 0.0)
    centre, axis = torch.zeros(1, 1, 3, dtype=torch.float64), torch.tensor([[[0.0, 0.0, 1.0]]], dtype=torch.float64)
    for points in (flat, few):
        radius, shift, valid = ops.slab_circle_fit(torch.from_numpy(points[None]), centre, axis, 0.01, 0.06)
        assert not valid.any() and float(radius) == 0.0 and not shift.any()
    with pytest.raises(ValueError, match="axes must be"):
        ops.slab_circle_fit(torch.zeros(1, 9, 3), torch.zeros(1, 2, 3), torch.zeros(1, 3, 3), 0.01, 0.06)
    with pytest.raises(ValueError, match="must be > 0"):
        ops.slab_circle_fit(torch.zeros(1, 9, 3), torch.zeros(1, 2, 3), torch.zeros(1, 2, 3), 0.0, 0.06)


# ---- a branch's axis from the scan's points around a centre -------------------------------

def np_scan_axis(points, centre, radius, min_points):
    """Brute force: the top eigenvector (numpy's eigh) of the ball's weighted covariance; None if too few weigh in."""
    weight = np.clip((1 - np.linalg.norm(points - centre, axis=1) / radius) / ops.SLAB_TAPER, 0, 1)
    if weight.sum() < min_points:
        return None
    mean = weight @ points / weight.sum()
    rel = points - mean
    covariance = (rel * weight[:, None]).T @ rel / weight.sum()
    return np.linalg.eigh(covariance)[1][:, -1]


def scanned_tube(rng, radius, axis, length, count, noise):
    """A half tube's surface (count, 3) around the line through 0 along the unit axis, with radial noise."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(axis, helper)
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    angle = rng.uniform(0, np.pi, count)
    r = radius + rng.normal(0.0, noise, count)
    along = rng.uniform(-length / 2, length / 2, count)
    return along[:, None] * axis + (r * np.cos(angle))[:, None] * u + (r * np.sin(angle))[:, None] * v


@pytest.mark.parametrize("dtype", DTYPES)
def test_scan_axes_match_numpy(dtype):
    rng = np.random.default_rng(8)
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    surface = np.vstack([scanned_tube(rng, 0.01, axis, 0.4, 3000, 0.001), rng.uniform(-0.3, 0.3, (200, 3))])
    centres = np.array([[0.0, 0.0, 0.0], [0.05, 0.02, 0.0], [0.0, 0.6, 0.6], [-0.04, 0.07, -0.1]])
    start = rng.normal(size=(4, 3))
    start /= np.linalg.norm(start, axis=1, keepdims=True)
    axes, found = ops.scan_axes(torch.from_numpy(surface[None]).to(dtype), torch.from_numpy(centres[None]).to(dtype),
                                torch.from_numpy(start[None]).to(dtype), radius=0.08, iterations=30)
    for k in range(len(centres)):
        want = np_scan_axis(surface, centres[k], 0.08, 8)
        assert bool(found[0, k]) == (want is not None)
        got = axes[0, k].double().numpy()
        if want is None:
            np.testing.assert_allclose(got, start[k], atol=1e-6)
        else:
            assert got @ start[k] >= 0  # signed like the start
            np.testing.assert_allclose(abs(got @ want), 1.0, atol=1e-4 if dtype == torch.float32 else 1e-9)
    assert not bool(found[0, 2])  # no point within 8 cm of (0, 0.6, 0.6)


def test_scan_axes_turn_a_tilted_start_onto_a_scanned_branch_far_from_the_origin():
    # The skeleton's local axes lean a median 25-27 degrees off a branch's (docs/training.md, session 49); a
    # ball three or more diameters wide around a centre on a noisy half-scanned branch gives its axis within a
    # degree, in metres far from the origin too (float32, as the ONNX graph runs).
    rng = np.random.default_rng(3)
    axis = np.array([0.0, 0.6, 0.8])
    origin = np.array([40.0, -25.0, 3.0])
    for radius in (0.004, 0.01, 0.03):
        surface = origin + scanned_tube(rng, radius, axis, 1.0, 20000, 0.0015)
        across = np.array([[0.0, 0.0, 0.0], [radius, 0.0, 0.0], [0.0, 0.8 * radius, -0.6 * radius]])
        centres = origin + across + np.array([0.0, 0.1, -0.2])[:, None] * axis  # a radius off the axis at most
        start = np.array([[np.sin(a), 0.6 * np.cos(a), 0.8 * np.cos(a)] for a in np.deg2rad([25.0, -30.0, 40.0])])
        axes, found = ops.scan_axes(torch.tensor(surface[None], dtype=torch.float32),
                                    torch.tensor(centres[None], dtype=torch.float32),
                                    torch.tensor(start[None], dtype=torch.float32), radius=max(0.05, 6 * radius))
        assert found.all()
        tilt_deg = np.degrees(np.arccos(np.clip(axes[0].double().numpy() @ axis, -1.0, 1.0)))
        assert (tilt_deg < 1.0).all(), (radius, tilt_deg)


def test_scan_axes_reject_bad_arguments():
    with pytest.raises(ValueError, match="start_axes must be"):
        ops.scan_axes(torch.zeros(1, 9, 3), torch.zeros(1, 2, 3), torch.zeros(1, 3, 3), 0.05)
    with pytest.raises(ValueError, match="must be > 0"):
        ops.scan_axes(torch.zeros(1, 9, 3), torch.zeros(1, 2, 3), torch.zeros(1, 2, 3), 0.0)
