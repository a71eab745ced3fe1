"""Training losses of the branch completion network (DESIGN 5), each a batch-mean scalar.

Every loss is computed per sample and then averaged over the batch, so its value does not
depend on the batch size (two copies of a sample give the value of one). The published code
summed over the batch in places (skeleton loss) and took variances over the whole batch: not
copied. Distances are Euclidean in the model's normalised coordinates
(:mod:`real2sim.normalization`); the published constants (repulsion radius 0.007, h 0.03)
were metres, and a normalised branch is about 1 / 0.25-0.3 m larger.

Losses run in float32 with autocast off whatever the caller's autocast state (half-precision
distances lose the millimetre scale), and use :mod:`training.ops` (chunked nearest-neighbour
searches without autograd; the distances of the selected pairs are recomputed with autograd).
"""

from __future__ import annotations

import math
from contextlib import contextmanager

import torch
from torch import Tensor

from training import ops

__all__ = [
    "chamfer_l1_per_sample",
    "chamfer_l1",
    "chamfer_l2_per_sample",
    "completion_terms",
    "completion_loss",
    "denoise_loss",
    "repulsion_loss",
    "lsgan_generator_loss",
    "lsgan_discriminator_loss",
    "fibonacci_sphere",
    "skeleton_sampling_loss",
    "skeleton_cd_loss",
    "skeleton_radius_loss",
    "junction_weights",
    "variance_loss",
    "surface_loss",
    "balance_loss",
]


@contextmanager
def _full_precision(x: Tensor):
    """Autocast off on x's device, so matmuls inside the block stay float32."""
    with torch.autocast(device_type=x.device.type, enabled=False):
        yield


def _f32(x: Tensor) -> Tensor:
    return x.float() if x.dtype != torch.float32 else x


def _safe_sqrt(x: Tensor) -> Tensor:
    """sqrt with gradient 0 (not nan) where x == 0."""
    positive = x > 0
    return torch.where(positive, torch.sqrt(torch.where(positive, x, torch.ones_like(x))), torch.zeros_like(x))


def _check_points(name: str, x: Tensor) -> None:
    if x.dim() != 3 or x.shape[-1] != 3:
        raise ValueError(f"{name} must be (B, N, 3), got shape {tuple(x.shape)}")
    if x.shape[1] == 0:
        raise ValueError(f"{name} holds no points")


def _radii(name: str, r: Tensor, batch: int, count: int) -> Tensor:
    """(B, S) or (B, S, 1) radii as (B, S) float32."""
    if r.dim() == 3 and r.shape[-1] == 1:
        r = r.squeeze(-1)
    if r.shape != (batch, count):
        raise ValueError(f"{name} must be ({batch}, {count}) or ({batch}, {count}, 1), got {tuple(r.shape)}")
    return _f32(r)


# --------------------------------------------------------------------------- chamfer

def chamfer_l1_per_sample(a: Tensor, b: Tensor) -> Tensor:
    """(B,) CD-l1 as PoinTr: (mean_a |a - nn_b(a)| + mean_b |b - nn_a(b)|) / 2, Euclidean distances."""
    _check_points("a", a)
    _check_points("b", b)
    with _full_precision(a):
        return ops.chamfer_distance(_f32(a), _f32(b), norm="l1")


def chamfer_l1(a: Tensor, b: Tensor) -> Tensor:
    """Batch mean of :func:`chamfer_l1_per_sample`."""
    return chamfer_l1_per_sample(a, b).mean()


def chamfer_l2_per_sample(a: Tensor, b: Tensor) -> Tensor:
    """(B,) CD-l2 as PoinTr: mean_a |a - nn_b(a)|^2 + mean_b |b - nn_a(b)|^2 (squared, not halved)."""
    _check_points("a", a)
    _check_points("b", b)
    with _full_precision(a):
        return ops.chamfer_distance(_f32(a), _f32(b), norm="l2")


def completion_terms(coarse: Tensor, dense: Tensor, complete: Tensor) -> dict[str, Tensor]:
    """{"coarse": CD-l1(coarse, complete), "dense": CD-l1(dense, complete), "total": their sum}, batch means."""
    coarse_cd, dense_cd = chamfer_l1(coarse, complete), chamfer_l1(dense, complete)
    return {"coarse": coarse_cd, "dense": dense_cd, "total": coarse_cd + dense_cd}


def completion_loss(coarse: Tensor, dense: Tensor, complete: Tensor) -> Tensor:
    """L_CD = CD-l1(coarse, complete) + CD-l1(dense, complete), batch mean (terms: :func:`completion_terms`)."""
    return completion_terms(coarse, dense, complete)["total"]


def denoise_loss(pred: Tensor, target: Tensor, mode: str = "chamfer") -> Tensor:
    """The denoising loss of the jittered input queries, batch mean.

    ``mode="chamfer"`` (default, AdaPoinTr's): CD-l1 between the points predicted around the
    noisy queries (B, M, 3) and their target (B, M', 3), in AdaPoinTr the ground truth's k
    nearest points of each noisy query; AdaPoinTr weights it 0.5 (a weight for the config).
    ``mode="pointwise"``: pred and target correspond point by point (same shape); the mean
    Euclidean distance |pred_i - target_i| (unsquared, the "l1" of CD-l1).
    """
    if mode == "chamfer":
        return chamfer_l1(pred, target)
    if mode != "pointwise":
        raise ValueError(f"mode must be 'chamfer' or 'pointwise', got {mode!r}")
    _check_points("pred", pred)
    if pred.shape != target.shape:
        raise ValueError(f"pointwise denoising needs equal shapes, got {tuple(pred.shape)} and {tuple(target.shape)}")
    with _full_precision(pred):
        diff = _f32(pred) - _f32(target)
        return _safe_sqrt((diff * diff).sum(-1)).mean(1).mean()


# --------------------------------------------------------------------------- repulsion

def repulsion_loss(points: Tensor, k: int = 8, radius: float = 0.007, h: float = 0.03,
                   chunk: int | None = ops.DEFAULT_CHUNK) -> Tensor:
    """Repulsion (PU-Net's L_rep in the form of the published branch code), batch mean.

    For each point p and each of its k nearest other points (self excluded), at distance d:
    ``relu(radius - d) * exp(-d^2 / h^2)``, averaged over the k neighbours and the N points of a
    sample, then over the batch. This is the published code's ``(radius - d) * exp(-d^2/h^2)``
    over 8-NN (PU-Net: eta(d) = -d, w(d) = exp(-d^2/h^2), plus the constant radius) with two
    changes: the point itself is not counted as its own neighbour (it only added the constant
    ``radius``), and neighbours at d >= radius contribute 0 (the published term goes negative
    there and pulls far neighbours together). On [0, radius) the term decreases with d, so the
    loss only ever pushes points closer than ``radius`` apart. Exactly coincident points get no
    gradient (the direction is undefined). The neighbour search (``ops.knn_index``: a KD-tree
    on CPU, chunked brute force elsewhere) runs without autograd; the distances are
    recomputed from the selected pairs.
    """
    _check_points("points", points)
    batch, n, _ = points.shape
    if not 1 <= k < n:
        raise ValueError(f"k must be in [1, N - 1 = {n - 1}], got {k}")
    if not (radius > 0 and h > 0):
        raise ValueError(f"radius and h must be positive, got {radius}, {h}")
    with _full_precision(points):
        x = _f32(points)
        index = ops.knn_index(x, x, k + 1, chunk=chunk)  # (B, N, k + 1), self among them
        own = torch.arange(n, device=x.device).view(1, n, 1)
        is_self = index == own
        # Rows where duplicates pushed self out of the k + 1: drop the farthest instead.
        no_self = ~is_self.any(-1, keepdim=True)
        drop = is_self | (no_self & (torch.arange(k + 1, device=x.device) == k))
        index = index.masked_select(~drop).view(batch, n, k)
        neighbours = ops.gather_neighbours(x, index)  # (B, N, k, 3)
        diff = neighbours - x.unsqueeze(2)
        d = _safe_sqrt((diff * diff).sum(-1))
        term = torch.relu(radius - d) * torch.exp(-(d * d) / (h * h))
        return term.mean(dim=(1, 2)).mean()


# --------------------------------------------------------------------------- adversarial (least squares)

def lsgan_generator_loss(fake_logits: Tensor) -> Tensor:
    """LSGAN generator term mean((D(fake) - 1)^2) over the batch's logits (B,) or (B, 1).

    ``fake_logits`` must be D applied to the completion network's output *without* detaching
    it: the published code detached it (and used BCE), so the completion network never
    received the adversarial gradient. With autograd on, a logit tensor that carries no graph
    raises ValueError rather than silently training nothing.
    """
    if torch.is_grad_enabled() and not fake_logits.requires_grad:
        raise ValueError("lsgan_generator_loss got logits without a graph: D must see the generator's output "
                         "undetached, or the adversarial gradient never reaches the completion network")
    return ((_f32(fake_logits) - 1.0) ** 2).mean()


def lsgan_discriminator_loss(real_logits: Tensor, fake_logits: Tensor) -> Tensor:
    """LSGAN discriminator loss 0.5 * (mean((D(real) - 1)^2) + mean(D(fake)^2)).

    Here the fake output should be detached (the discriminator step must not update the
    completion network).
    """
    return 0.5 * (((_f32(real_logits) - 1.0) ** 2).mean() + (_f32(fake_logits) ** 2).mean())


# --------------------------------------------------------------------------- skeleton

def fibonacci_sphere(count: int = 16, device=None, dtype=torch.float32) -> Tensor:
    """(count, 3) unit vectors spread evenly over the sphere (golden-angle spiral), deterministic."""
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    i = torch.arange(count, dtype=torch.float64)
    z = 1.0 - (2.0 * i + 1.0) / count
    rho = torch.sqrt(torch.clamp(1.0 - z * z, min=0.0))
    theta = i * math.pi * (3.0 - math.sqrt(5.0))
    u = torch.stack([rho * torch.cos(theta), rho * torch.sin(theta), z], dim=-1)
    return u.to(device=device, dtype=dtype)


def skeleton_sampling_loss(skeleton: Tensor, radii: Tensor, points: Tensor, directions: int = 16) -> Tensor:
    """Point2Skeleton's unsupervised sampling loss, batch mean.

    Each skeletal sphere (centre c, radius r) is sampled at ``directions`` fixed unit vectors u
    (a Fibonacci sphere; Point2Skeleton used the 8 cube corners) as c + r u. Per sample:
    mean over sphere samples of the distance to the nearest input point plus mean over input
    points of the distance to the nearest sphere sample (Euclidean, both directions summed as
    in Point2Skeleton), then the batch mean (Point2Skeleton summed over the batch). Gradients
    reach both the centres and the radii. ``skeleton`` (B, S, 3), ``radii`` (B, S) or
    (B, S, 1), ``points`` (B, N, 3), e.g. the complete cloud or the input.
    """
    _check_points("skeleton", skeleton)
    _check_points("points", points)
    batch, count, _ = skeleton.shape
    with _full_precision(skeleton):
        r = _radii("radii", radii, batch, count)
        u = fibonacci_sphere(directions, device=skeleton.device)  # (D, 3)
        samples = _f32(skeleton).unsqueeze(2) + r.unsqueeze(-1).unsqueeze(-1) * u  # (B, S, D, 3)
        samples = samples.reshape(batch, count * directions, 3)
        return 2.0 * ops.chamfer_distance(samples, _f32(points), norm="l1").mean()


def skeleton_cd_loss(pred: Tensor, gt: Tensor, pred_radii: Tensor | None = None,
                     gt_radii: Tensor | None = None) -> Tensor:
    """Supervised skeleton loss (stage 2): per sample mean_pred |p - nn_gt(p)| + mean_gt |g - nn_pred(g)|.

    Euclidean (unsquared) distances with both directions summed, the form of the published
    supervision loss, but the batch mean (the published sum over the batch grew with the batch
    size). With ``pred_radii`` and ``gt_radii`` (B, S) it adds, as the published code did,
    skeleton_radius_loss.
    """
    _check_points("pred", pred)
    _check_points("gt", gt)
    if (pred_radii is None) != (gt_radii is None):
        raise ValueError("give both pred_radii and gt_radii, or neither")
    with _full_precision(pred):
        loss = 2.0 * ops.chamfer_distance(_f32(pred), _f32(gt), norm="l1").mean()
        if pred_radii is not None:
            loss = loss + skeleton_radius_loss(pred, gt, pred_radii, gt_radii)
        return loss


def skeleton_radius_loss(pred: Tensor, gt: Tensor, pred_radii: Tensor, gt_radii: Tensor,
                         gt_weights: Tensor | None = None) -> Tensor:
    """Per sample mean |r_pred - r_gt| of each skeleton point's nearest counterpart, both directions summed; batch mean.

    ``pred`` (B, S, 3) and ``gt`` (B, T, 3) skeleton centres, ``pred_radii`` (B, S) and ``gt_radii``
    (B, T). The pairing is by the centres and carries no gradient: this trains the radii only. With
    ``gt_weights`` (B, T), positive, each mean is weighted by the true point of its pair (see
    :func:`junction_weights`).
    """
    _check_points("pred", pred)
    _check_points("gt", gt)
    with _full_precision(pred):
        p, g = _f32(pred).detach(), _f32(gt).detach()
        rp = _radii("pred_radii", pred_radii, *pred.shape[:2])
        rg = _radii("gt_radii", gt_radii, *gt.shape[:2])
        w = torch.ones_like(rg) if gt_weights is None else _radii("gt_weights", gt_weights, *gt.shape[:2]).detach()
        _, p_to_g = ops.nearest_neighbour(p, g)
        _, g_to_p = ops.nearest_neighbour(g, p)
        w_p = w.gather(1, p_to_g)
        pred_side = ((rp - rg.gather(1, p_to_g)).abs() * w_p).sum(1) / w_p.sum(1)
        true_side = ((rg - rp.gather(1, g_to_p)).abs() * w).sum(1) / w.sum(1)
        return (pred_side + true_side).mean()


def junction_weights(gt: Tensor, scale_m: Tensor, reach_m: float, extra: float) -> Tensor:
    """Weights (B, T): 1 + extra at the true centres within reach_m (metres, along the axis) of the first, else 1.

    ``gt`` (B, T, 3) true centres in normalised units, ordered from the junction as the dataset
    stores them; ``scale_m`` (B,) the normalisation's scale, so arc length x scale_m is in metres.
    """
    _check_points("gt", gt)
    arc_m = ops.arc_length_from_first(gt) * scale_m.reshape(-1, 1)
    return 1.0 + extra * (arc_m <= reach_m).to(gt.dtype)


def variance_loss(points: Tensor, skeleton: Tensor, skeleton_radii: Tensor | None = None,
                  reach: float | None = None) -> Tensor:
    """L_V: per sample, the variance over points of the distance to the nearest skeleton point; batch mean.

    ``points`` (B, N, 3) predicted, ``skeleton`` (B, S, 3) ground-truth centres. With
    ``skeleton_radii`` None this is the paper's form: points of a cylindrical branch all lie at
    one distance from its axis, so the variance is 0, but a tapered branch has a spread of radii
    and the paper's loss pushes it toward a cylinder. With ``skeleton_radii`` (B, S) it is the
    variance of (distance - radius of that nearest skeleton point), which is ~0 for any branch
    whose surface lies at its local radius (tapered included): a documented improvement. The
    variance is taken per sample (population variance, over the N points) and then averaged over
    the batch; the published code took one variance over the whole batch. Gradients reach the
    points (the ground truth is constant).

    With ``reach`` (radii needed) the variance is over the points near the axis only, of their
    offset from the surface (:func:`training.ops.surface_offsets`): over every point, sub-branch
    points far from the primary skeleton raise the mean distance, so the term pushes the points on
    the branch's own surface outward toward it; near-only, it only draws them into one shell.
    """
    _check_points("points", points)
    _check_points("skeleton", skeleton)
    if reach is not None:
        if skeleton_radii is None:
            raise ValueError("variance_loss: reach needs skeleton_radii")
        with _full_precision(points):
            r = _radii("skeleton_radii", skeleton_radii, *skeleton.shape[:2])
            offset, near = ops.surface_offsets(_f32(points), _f32(skeleton), r, reach)
            mean = _near_mean(offset, near)
            return _near_mean((offset - mean.unsqueeze(1)) ** 2, near).mean()
    with _full_precision(points):
        x, s = _f32(points), _f32(skeleton)
        d, index = ops.nearest_neighbour(x, s.detach())
        if skeleton_radii is not None:
            r = _radii("skeleton_radii", skeleton_radii, *skeleton.shape[:2])
            d = d - r.detach().gather(1, index)
        return ((d - d.mean(1, keepdim=True)) ** 2).mean(1).mean()


def surface_loss(points: Tensor, skeleton: Tensor, skeleton_radii: Tensor, reach: float) -> Tensor:
    """Per sample, mean |distance to the skeleton's axis - its radius| of the points near it; batch mean.

    ``points`` (B, N, 3) predicted, ``skeleton`` (B, S, 3) ground-truth centres, ``skeleton_radii``
    (B, S); which points count (within ``reach`` radii of the axis, not past its ends) is
    :func:`training.ops.surface_offsets`: sub-branches and the junction patch are left to the
    chamfer. The variance loss cannot see a surface shifted inward or outward as a whole (its
    variance is 0); this term is that offset, in the normalised units of the points. A sample
    with no point near its axis adds 0.
    """
    _check_points("points", points)
    _check_points("skeleton", skeleton)
    with _full_precision(points):
        r = _radii("skeleton_radii", skeleton_radii, *skeleton.shape[:2])
        offset, near = ops.surface_offsets(_f32(points), _f32(skeleton), r, reach)
        return _near_mean(offset.abs(), near).mean()


def interior_loss(points: Tensor, skeleton: Tensor, skeleton_radii: Tensor, reach: float, margin: float) -> Tensor:
    """Per sample, mean over the points near the true axis of how far each lies deeper than (1 - margin) radii; batch mean.

    ``points`` (B, N, 3) predicted, ``skeleton`` (B, S, 3) ground-truth centres, ``skeleton_radii``
    (B, S), ``margin`` a fraction of the local radius; near as in
    :func:`training.ops.surface_offsets`. One-sided, unlike :func:`surface_loss`: a point on or
    outside the surface, or less than margin radii inside it, adds 0, so only points filling the
    tube are pushed out. Completions of thick branches put 14-18 % of their points near the base
    inside 0.7 radii (docs/training.md, session 20); the chamfer scores such a point only by its
    distance to the nearest surface point, and a circle fit reads the blob as a thin branch.
    Normalised units; a sample with no point near its axis adds 0.
    """
    _check_points("points", points)
    _check_points("skeleton", skeleton)
    if not 0.0 <= margin < 1.0:
        raise ValueError(f"interior_loss: margin must be in [0, 1), got {margin}")
    with _full_precision(points):
        r = _radii("skeleton_radii", skeleton_radii, *skeleton.shape[:2])
        perp_vector, index, near = ops.axis_offsets(_f32(points), _f32(skeleton), r, reach)
        depth = torch.relu((1.0 - margin) * r.detach().gather(1, index) - _safe_sqrt((perp_vector ** 2).sum(-1)))
        return _near_mean(depth, near).mean()


def balance_loss(points: Tensor, skeleton: Tensor, skeleton_radii: Tensor, reach: float) -> Tensor:
    """Per sample, the RMS over near points of their centre's mean perpendicular offset from the true axis; batch mean.

    ``points`` (B, N, 3) predicted, ``skeleton`` (B, S, 3) ground-truth centres, ``skeleton_radii``
    (B, S); near as in :func:`training.ops.surface_offsets`. The points nearest one centre should
    surround the axis there, so their mean offset is ~0; a completion that covers only the
    scanned side has a mean offset of 2/pi of the radius toward it. Neither the variance nor the
    surface term sees this (a half tube at the right radius scores 0 on both); the chamfer does,
    weakly. Meant for dense clouds: a centre with one point near it pulls that point onto the
    axis. Normalised units; a sample with no point near its axis adds 0.
    """
    _check_points("points", points)
    _check_points("skeleton", skeleton)
    with _full_precision(points):
        r = _radii("skeleton_radii", skeleton_radii, *skeleton.shape[:2])
        offset, index, near = ops.axis_offsets(_f32(points), _f32(skeleton), r, reach)
        weight = near.to(offset.dtype)
        sums = torch.zeros_like(skeleton, dtype=offset.dtype).scatter_add(
            1, index.unsqueeze(-1).expand_as(offset), offset * weight.unsqueeze(-1))
        counts = torch.zeros(skeleton.shape[:2], dtype=offset.dtype, device=offset.device).scatter_add(1, index, weight)
        # sum over centres of n |mean offset|^2 is |summed offset|^2 / n
        square = ((sums ** 2).sum(-1) / counts.clamp_min(1)).sum(1) / counts.sum(1).clamp_min(1)
        return _safe_sqrt(square).mean()


def _near_mean(values: Tensor, near: Tensor) -> Tensor:
    """Per sample, the mean of values (B, N) where near (B, N) holds: (B,), 0 for a sample with none near."""
    values = torch.where(near, values, torch.zeros_like(values))
    return values.sum(1) / near.sum(1).clamp_min(1)
