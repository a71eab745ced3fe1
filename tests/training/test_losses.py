"""training.losses: values against brute-force references, batch-size independence and gradients."""

from __future__ import annotations

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from training import losses, ops  # noqa: E402


def _cloud(b, n, seed=0, scale=1.0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, n, 3, generator=g, dtype=torch.float32) * scale


def _nn_dist(a, b):
    """Brute-force (B, N) Euclidean distance of each a point to its nearest b point (float64)."""
    return torch.cdist(a.double(), b.double()).min(-1).values


def _twice(x):
    return torch.cat([x, x], 0)


# --------------------------------------------------------------------------- chamfer, completion, denoise

def test_chamfer_l1_matches_brute_force_and_is_batch_mean():
    a, b = _cloud(3, 50, 1), _cloud(3, 70, 2)
    ref = (_nn_dist(a, b).mean(1) + _nn_dist(b, a).mean(1)) / 2
    torch.testing.assert_close(losses.chamfer_l1_per_sample(a, b).double(), ref, rtol=1e-5, atol=1e-6)
    assert losses.chamfer_l1(a, b).item() == pytest.approx(ref.mean().item(), rel=1e-5)
    ref2 = (_nn_dist(a, b) ** 2).mean(1) + (_nn_dist(b, a) ** 2).mean(1)
    torch.testing.assert_close(losses.chamfer_l2_per_sample(a, b).double(), ref2, rtol=1e-4, atol=1e-6)
    assert losses.chamfer_l1(a, a).item() == 0.0


def test_completion_loss_sums_coarse_and_dense():
    coarse, dense, complete = _cloud(2, 32, 3), _cloud(2, 128, 4), _cloud(2, 256, 5)
    terms = losses.completion_terms(coarse, dense, complete)
    assert set(terms) == {"coarse", "dense", "total"}
    assert terms["coarse"].item() == pytest.approx(losses.chamfer_l1(coarse, complete).item())
    assert terms["dense"].item() == pytest.approx(losses.chamfer_l1(dense, complete).item())
    total = losses.completion_loss(coarse, dense, complete)
    assert total.item() == pytest.approx(terms["coarse"].item() + terms["dense"].item(), rel=1e-6)
    again = losses.completion_loss(_twice(coarse), _twice(dense), _twice(complete))
    assert again.item() == pytest.approx(total.item(), rel=1e-6)


def test_denoise_loss_modes():
    pred, target = _cloud(2, 40, 6), _cloud(2, 40, 7)
    assert losses.denoise_loss(pred, target).item() == pytest.approx(losses.chamfer_l1(pred, target).item())
    pointwise = losses.denoise_loss(pred, target, mode="pointwise")
    assert pointwise.item() == pytest.approx((pred - target).norm(dim=-1).mean().item(), rel=1e-6)
    with pytest.raises(ValueError):
        losses.denoise_loss(pred, target[:, :10], mode="pointwise")
    with pytest.raises(ValueError):
        losses.denoise_loss(pred, target, mode="l3")


# --------------------------------------------------------------------------- repulsion

def _repulsion_reference(x, k, radius, h):
    d = torch.cdist(x.double(), x.double())
    d = d + torch.eye(x.shape[1], dtype=d.dtype) * 1e9  # exclude self
    d = d.topk(k, dim=-1, largest=False).values
    return (torch.relu(radius - d) * torch.exp(-d ** 2 / h ** 2)).mean(dim=(1, 2)).mean()


def test_repulsion_matches_reference_and_ignores_far_points():
    x = _cloud(2, 300, 8, scale=0.1)  # dense enough for neighbours within the radius
    value = losses.repulsion_loss(x, k=8, radius=0.02, h=0.03)
    assert value.item() > 0
    assert value.item() == pytest.approx(_repulsion_reference(x, 8, 0.02, 0.03).item(), rel=1e-4)
    grid = torch.stack(torch.meshgrid(*[torch.arange(6.0)] * 3, indexing="ij"), -1).reshape(1, -1, 3) * 0.01
    assert losses.repulsion_loss(grid, radius=0.007).item() == 0.0  # spacing 0.01 > radius
    assert losses.repulsion_loss(_twice(x), radius=0.02).item() == pytest.approx(
        losses.repulsion_loss(x, radius=0.02).item(), rel=1e-6)


def test_repulsion_pair_excludes_self_and_pushes_apart():
    d0, r, h = 0.004, 0.007, 0.03
    x = torch.tensor([[[0.0, 0.0, 0.0], [d0, 0.0, 0.0]]], requires_grad=True)
    value = losses.repulsion_loss(x, k=1, radius=r, h=h)
    assert value.item() == pytest.approx((r - d0) * math.exp(-d0 ** 2 / h ** 2), rel=1e-5)
    value.backward()
    # descending the gradient moves the two points apart along x
    assert x.grad[0, 0, 0] > 0 and x.grad[0, 1, 0] < 0


def test_repulsion_with_duplicates_is_finite():
    x = torch.zeros(1, 12, 3)
    x[0, 6:] = torch.tensor([0.001, 0.0, 0.0])
    x.requires_grad_(True)
    value = losses.repulsion_loss(x, k=8, radius=0.007)
    value.backward()
    assert torch.isfinite(value) and torch.isfinite(x.grad).all()
    assert value.item() > 0


def test_repulsion_chunked_search_matches_unchunked():
    x = _cloud(2, 500, 9, scale=0.1)
    a = losses.repulsion_loss(x, radius=0.02, chunk=None)
    b = losses.repulsion_loss(x, radius=0.02, chunk=64)
    assert a.item() == pytest.approx(b.item(), rel=1e-6)


# --------------------------------------------------------------------------- LSGAN

class _TinyDiscriminator(torch.nn.Module):
    """A per-point MLP then max over points: one logit per cloud."""

    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.mlp = torch.nn.Sequential(torch.nn.Linear(3, 16), torch.nn.LeakyReLU(0.2), torch.nn.Linear(16, 8))
        self.head = torch.nn.Linear(8, 1)

    def forward(self, x):
        return self.head(self.mlp(x).max(dim=1).values)


def test_lsgan_values():
    fake = torch.tensor([[0.0], [2.0]], requires_grad=True)
    assert losses.lsgan_generator_loss(fake).item() == pytest.approx(1.0)
    real = torch.tensor([[1.0], [0.0]])
    d = losses.lsgan_discriminator_loss(real, fake.detach())
    assert d.item() == pytest.approx(0.5 * (0.5 + 2.0))
    assert losses.lsgan_discriminator_loss(torch.ones(4, 1), torch.zeros(4, 1)).item() == 0.0
    assert losses.lsgan_generator_loss(_twice(fake)).item() == pytest.approx(1.0)


def test_generator_term_reaches_the_fake_points():
    disc = _TinyDiscriminator()
    fake = _cloud(2, 64, 10).requires_grad_(True)
    loss = losses.lsgan_generator_loss(disc(fake))
    loss.backward()
    assert fake.grad is not None and fake.grad.abs().sum().item() > 0


def test_generator_term_refuses_a_detached_output():
    disc = _TinyDiscriminator()
    for p in disc.parameters():
        p.requires_grad_(False)
    fake = _cloud(2, 64, 10).requires_grad_(True)
    with pytest.raises(ValueError, match="undetached"):
        losses.lsgan_generator_loss(disc(fake.detach()))
    with torch.no_grad():  # evaluation-time logging is fine
        losses.lsgan_generator_loss(disc(fake))


# --------------------------------------------------------------------------- skeleton

def test_fibonacci_sphere_is_unit_and_balanced():
    u = losses.fibonacci_sphere(16)
    assert u.shape == (16, 3)
    torch.testing.assert_close(u.norm(dim=1), torch.ones(16))
    assert u.mean(0).abs().max().item() < 0.05
    assert torch.equal(u, losses.fibonacci_sphere(16))


def test_skeleton_sampling_loss_zero_on_its_own_samples_and_gradients():
    centres = _cloud(2, 10, 11)
    radii = torch.full((2, 10), 0.05)
    u = losses.fibonacci_sphere(16)
    points = (centres.unsqueeze(2) + radii[..., None, None] * u).reshape(2, 160, 3)
    assert losses.skeleton_sampling_loss(centres, radii, points).item() < 1e-6
    assert losses.skeleton_sampling_loss(centres, radii.unsqueeze(-1), points).item() < 1e-6  # (B, S, 1) radii
    c = centres.clone().requires_grad_(True)
    r = (radii * 1.5).requires_grad_(True)
    loss = losses.skeleton_sampling_loss(c, r, points)
    assert loss.item() > 0
    loss.backward()
    assert c.grad.abs().sum() > 0 and r.grad.abs().sum() > 0
    assert r.grad.sum() > 0  # radii too large: descending shrinks them


def test_skeleton_sampling_loss_matches_brute_force_and_batch():
    centres, radii, points = _cloud(2, 8, 12), torch.rand(2, 8) * 0.1, _cloud(2, 90, 13)
    samples = (centres.unsqueeze(2) + radii[..., None, None] * losses.fibonacci_sphere(16)).reshape(2, -1, 3)
    ref = (_nn_dist(samples, points).mean(1) + _nn_dist(points, samples).mean(1)).mean()
    value = losses.skeleton_sampling_loss(centres, radii, points)
    assert value.item() == pytest.approx(ref.item(), rel=1e-5)
    assert losses.skeleton_sampling_loss(_twice(centres), _twice(radii), _twice(points)).item() == pytest.approx(
        value.item(), rel=1e-6)


def test_skeleton_cd_loss_value_and_batch_independence():
    t = torch.linspace(0, 1, 100)
    gt = torch.stack([t, torch.zeros(100), torch.zeros(100)], -1).unsqueeze(0)  # spacing 0.0101
    pred = gt + torch.tensor([0.0, 0.003, 0.0])  # every nearest counterpart 0.003 away
    assert losses.skeleton_cd_loss(gt, gt).item() == 0.0
    value = losses.skeleton_cd_loss(pred, gt)
    assert value.item() == pytest.approx(2 * 0.003, rel=1e-4)  # both directions summed
    assert losses.skeleton_cd_loss(_twice(pred), _twice(gt)).item() == pytest.approx(value.item(), rel=1e-6)
    rp, rg = torch.full((1, 100), 0.02), torch.full((1, 100), 0.015)
    with_radii = losses.skeleton_cd_loss(pred, gt, rp, rg)
    assert with_radii.item() == pytest.approx(2 * 0.003 + 2 * 0.005, rel=1e-4)
    with pytest.raises(ValueError):
        losses.skeleton_cd_loss(pred, gt, rp, None)
    p = pred.clone().requires_grad_(True)
    losses.skeleton_cd_loss(p, gt).backward()
    assert p.grad.abs().sum() > 0


def test_skeleton_radius_loss_matches_brute_force_and_trains_the_radii_only():
    rng = np.random.default_rng(3)
    pred, gt = rng.normal(size=(2, 30, 3)), rng.normal(size=(2, 40, 3))
    rp, rg = rng.uniform(0.01, 0.05, (2, 30)), rng.uniform(0.01, 0.05, (2, 40))
    expected = []
    for b in range(2):
        d = ((pred[b][:, None] - gt[b][None]) ** 2).sum(-1)  # (30, 40)
        expected.append(np.abs(rp[b] - rg[b][d.argmin(1)]).mean() + np.abs(rg[b] - rp[b][d.argmin(0)]).mean())
    f = lambda a: torch.tensor(a, dtype=torch.float32)  # noqa: E731
    centres, radii = f(pred).requires_grad_(True), f(rp).requires_grad_(True)
    value = losses.skeleton_radius_loss(centres, f(gt), radii, f(rg))
    assert value.item() == pytest.approx(float(np.mean(expected)), rel=1e-5)
    assert losses.skeleton_radius_loss(_twice(f(pred)), _twice(f(gt)), _twice(f(rp)), _twice(f(rg))).item() == \
        pytest.approx(value.item(), rel=1e-6)
    value.backward()
    assert centres.grad is None  # the pairing is by the centres, and only the radii learn from it
    assert radii.grad.abs().min() > 0  # each predicted radius is some true point's nearest, or has one
    with_radii = losses.skeleton_cd_loss(f(pred), f(gt), f(rp), f(rg))
    assert with_radii.item() == pytest.approx(losses.skeleton_cd_loss(f(pred), f(gt)).item() + value.item(), rel=1e-5)
    with pytest.raises(ValueError, match="pred_radii"):
        losses.skeleton_radius_loss(f(pred), f(gt), f(rp[:, :20]), f(rg))


def test_skeleton_radius_loss_weighted_by_the_true_points_matches_brute_force():
    rng = np.random.default_rng(4)
    pred, gt = rng.normal(size=(2, 30, 3)), rng.normal(size=(2, 40, 3))
    rp, rg = rng.uniform(0.01, 0.05, (2, 30)), rng.uniform(0.01, 0.05, (2, 40))
    weights = rng.uniform(0.5, 5.0, (2, 40))
    expected = []
    for b in range(2):
        d = ((pred[b][:, None] - gt[b][None]) ** 2).sum(-1)
        to_gt, to_pred = d.argmin(1), d.argmin(0)
        pred_side = np.average(np.abs(rp[b] - rg[b][to_gt]), weights=weights[b][to_gt])
        true_side = np.average(np.abs(rg[b] - rp[b][to_pred]), weights=weights[b])
        expected.append(pred_side + true_side)
    f = lambda a: torch.tensor(a, dtype=torch.float32)  # noqa: E731
    value = losses.skeleton_radius_loss(f(pred), f(gt), f(rp), f(rg), f(weights))
    assert value.item() == pytest.approx(float(np.mean(expected)), rel=1e-5)
    unweighted = losses.skeleton_radius_loss(f(pred), f(gt), f(rp), f(rg))
    assert losses.skeleton_radius_loss(f(pred), f(gt), f(rp), f(rg), torch.full((2, 40), 3.0)).item() == \
        pytest.approx(unweighted.item(), rel=1e-6)  # only the ratio of weights counts
    with pytest.raises(ValueError, match="gt_weights"):
        losses.skeleton_radius_loss(f(pred), f(gt), f(rp), f(rg), f(weights[:, :20]))


def test_junction_weights_cover_the_first_reach_in_metres_along_a_bent_axis():
    # 0.01 normalised units between centres, turning by 90 degrees halfway; scale 2 m makes each step 0.02 m.
    half = np.arange(50)[:, None] * np.array([[0.01, 0.0, 0.0]])
    axis = np.concatenate([half, half[-1] + np.arange(1, 51)[:, None] * np.array([[0.0, 0.0, 0.01]])])
    gt = torch.tensor(np.stack([axis, axis[::-1].copy()]), dtype=torch.float32)
    weights = losses.junction_weights(gt, torch.tensor([2.0, 0.2]), reach_m=0.151, extra=4.0)
    assert weights.shape == (2, 100)
    assert torch.equal(weights[0], torch.tensor([5.0] * 8 + [1.0] * 92))  # arcs 0 .. 0.14 m
    # 0.002 m steps: arcs 0 .. 0.15 m, round the bend (by straight distance all 100 centres lie within 0.151 m).
    assert torch.equal(weights[1], torch.tensor([5.0] * 76 + [1.0] * 24))
    from training.config import ConfigError, config_from_dict

    with pytest.raises(ConfigError, match=r"bad.toml: \[loss\]: skeleton_radius_junction_weight must be >= 0"):
        config_from_dict({"loss": {"skeleton_radius_junction_weight": -1.0}}, "bad.toml")
    with pytest.raises(ConfigError, match=r"bad.toml: \[loss\]: skeleton_radius_junction_reach_m must be > 0"):
        config_from_dict({"loss": {"skeleton_radius_junction_reach_m": 0.0}}, "bad.toml")


# --------------------------------------------------------------------------- variance

def _branch(radius_at, count=50, ring=24, noise=0.0, seed=0):
    """Skeleton along a tilted axis and points exactly at radius_at(t) around each skeleton point."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 1.0, count)
    axis = np.array([0.3, 0.2, 0.93])
    axis /= np.linalg.norm(axis)
    e1 = np.cross(axis, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    skeleton = 0.1 + t[:, None] * axis  # (S, 3)
    radii = radius_at(t)
    phi = np.linspace(0.0, 2 * np.pi, ring, endpoint=False)
    ring_dirs = np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2  # (R, 3), perpendicular to the axis
    points = (skeleton[:, None, :] + radii[:, None, None] * ring_dirs[None]).reshape(-1, 3)
    points = points + noise * rng.normal(size=points.shape)
    f = lambda a: torch.tensor(a, dtype=torch.float32).unsqueeze(0)  # noqa: E731
    return f(points), f(skeleton), f(radii)


def test_variance_zero_on_a_cylinder_both_forms():
    points, skeleton, radii = _branch(lambda t: np.full_like(t, 0.05))
    assert losses.variance_loss(points, skeleton).item() < 1e-8
    assert losses.variance_loss(points, skeleton, radii).item() < 1e-8


def test_variance_radii_form_zero_on_a_tapered_cone():
    points, skeleton, radii = _branch(lambda t: 0.06 - 0.04 * t)
    assert losses.variance_loss(points, skeleton, radii).item() < 1e-8
    paper = losses.variance_loss(points, skeleton).item()  # the paper's form penalises the taper
    assert paper == pytest.approx(np.var(0.06 - 0.04 * np.linspace(0, 1, 50)), rel=1e-3)


def test_variance_positive_for_noisy_points_and_batch_independent():
    points, skeleton, radii = _branch(lambda t: 0.06 - 0.04 * t, noise=0.01, seed=1)
    noisy = losses.variance_loss(points, skeleton, radii).item()
    assert noisy > 1e-5
    assert losses.variance_loss(points, skeleton).item() > 1e-5
    two = losses.variance_loss(_twice(points), _twice(skeleton), _twice(radii)).item()
    assert two == pytest.approx(noisy, rel=1e-6)
    # per sample, not over the batch: a cylinder of radius 0.03 beside one of 0.05 gives 0
    a, s, r = _branch(lambda t: np.full_like(t, 0.03))
    b, _, _ = _branch(lambda t: np.full_like(t, 0.05))
    assert losses.variance_loss(torch.cat([a, b]), _twice(s)).item() < 1e-8
    p = points.clone().requires_grad_(True)
    losses.variance_loss(p, skeleton, radii).backward()
    assert p.grad.abs().sum() > 0


def _masked_variance_reference(offsets, near):
    """Brute force: the population variance of the near offsets of each sample, 0 with none; batch mean."""
    values = [np.var(o[m]) if m.any() else 0.0 for o, m in zip(offsets, near)]
    return float(np.mean(values))


def test_variance_near_only_matches_a_masked_numpy_variance():
    from training import ops

    points, skeleton, radii = _branch(lambda t: 0.06 - 0.04 * t, noise=0.01, seed=4)
    far = (skeleton + 1.0).expand(1, -1, -1)
    batch = torch.cat([points, points[:, ::2].repeat(1, 2, 1)]), torch.cat([skeleton, far]), _twice(radii)
    offsets, near = ops.surface_offsets(*batch, 1.5)
    expected = _masked_variance_reference(offsets.numpy(), near.numpy())
    assert near[0].any() and not near[1].any()  # the second sample adds 0, not nan
    assert losses.variance_loss(*batch, reach=1.5).item() == pytest.approx(expected, rel=1e-5)
    with pytest.raises(ValueError, match="skeleton_radii"):
        losses.variance_loss(points, skeleton, reach=1.5)


def test_variance_near_only_ignores_sub_branches_and_draws_a_blob_into_one_shell():
    points, skeleton, radii = _branch(lambda t: np.full_like(t, 0.02))
    axis = (skeleton[0, -1] - skeleton[0, 0]) / torch.linalg.norm(skeleton[0, -1] - skeleton[0, 0])
    side = torch.linalg.cross(axis, torch.tensor([1.0, 0.0, 0.0]))
    side = side / torch.linalg.norm(side)
    sub_branch = (skeleton[0, 10:40, None] + 0.06 * side + 0.01 * torch.randn(30, 8, 3,
                  generator=torch.Generator().manual_seed(5))).reshape(-1, 3)  # 2-4 radii off the axis
    with_sub = torch.cat([points[0], sub_branch]).unsqueeze(0)
    assert losses.variance_loss(with_sub, skeleton, radii, reach=1.5).item() < 1e-10
    assert losses.variance_loss(with_sub, skeleton, radii).item() > 1e-4  # the paper's form counts them
    # Over every point the sub-branch raises the mean distance and pushes the surface outward;
    # near-only gives the surface no push (a shell at one radius is already its minimum).
    p = with_sub.clone().requires_grad_(True)
    losses.variance_loss(p, skeleton, radii).backward()
    foot = skeleton[0].repeat_interleave(24, dim=0)
    outward = points[0] - foot
    assert ((p.grad[0, : len(foot)] * outward).sum(1) < 0).all()
    # A blob: rings alternately at 0.6 and 1.3 radii. Descending moves the inner out, the outer in.
    scale = torch.where(torch.arange(len(foot)) % 2 == 0, 0.6, 1.3).unsqueeze(1)
    blob = (foot + scale * outward).unsqueeze(0).requires_grad_(True)
    value = losses.variance_loss(blob, skeleton, radii, reach=1.5)
    assert value.item() == pytest.approx(np.var([0.6 * 0.02, 1.3 * 0.02]), rel=1e-4)
    value.backward()
    radial = (blob.grad[0] * outward).sum(1)
    assert (radial[scale[:, 0] < 1] < 0).all() and (radial[scale[:, 0] > 1] > 0).all()


def test_variance_near_only_needs_the_radii_form_in_a_config():
    from training.config import ConfigError, config_from_dict

    with pytest.raises(ConfigError, match="variance_near_only"):
        config_from_dict({"loss": {"variance_near_only": True, "variance_uses_radii": False}}, "bad.toml")
    assert config_from_dict({"loss": {"variance_near_only": True}}, "good.toml").loss.variance_near_only


# --------------------------------------------------------------------------- surface

def _between_rings(radius, count=50, ring=24):
    """A cylinder's points on rings a third of a spacing past its skeleton points (the last ring dropped)."""
    points, skeleton, radii = _branch(lambda t: np.full_like(t, radius), count, ring)
    step = (skeleton[0, 1] - skeleton[0, 0]) / 3.0
    return points[:, : -ring] + step, skeleton, radii


def test_surface_zero_on_a_tapered_cone_and_between_its_centres():
    points, skeleton, radii = _branch(lambda t: 0.06 - 0.04 * t)
    assert losses.surface_loss(points, skeleton, radii, 1.5).item() < 1e-6
    # perpendicular to the axis: the distance to the nearest centre, 0.0068 along it, is 1.1 mm more
    points, skeleton, radii = _between_rings(0.02)
    assert losses.surface_loss(points, skeleton, radii, 1.5).item() < 1e-6
    to_centre = np.linalg.norm(points[0].numpy()[:, None] - skeleton[0].numpy()[None], axis=2).min(1)
    assert np.mean(to_centre - 0.02) > 1e-4


def test_surface_measures_a_shrunk_surface_the_variance_misses():
    points, skeleton, radii = _branch(lambda t: 0.06 - 0.04 * t)
    axis_foot = skeleton[0].repeat_interleave(24, dim=0)
    shrunk = (axis_foot + 0.8 * (points[0] - axis_foot)).unsqueeze(0)
    expected = 0.2 * radii[0].numpy().mean()  # every ring 20 % inside its radius
    assert losses.surface_loss(shrunk, skeleton, radii, 1.5).item() == pytest.approx(expected, rel=1e-4)
    cylinder, cylinder_skeleton, cylinder_radii = _branch(lambda t: np.full_like(t, 0.05))
    thin = cylinder_skeleton[0].repeat_interleave(24, dim=0)
    thin = (thin + 0.8 * (cylinder[0] - thin)).unsqueeze(0)  # a cylinder read 20 % thin
    assert losses.variance_loss(thin, cylinder_skeleton, cylinder_radii).item() < 1e-8
    assert losses.surface_loss(thin, cylinder_skeleton, cylinder_radii, 1.5).item() == pytest.approx(0.01, rel=1e-4)
    shuffled = torch.randperm(skeleton.shape[1], generator=torch.Generator().manual_seed(0))
    assert losses.surface_loss(shrunk, skeleton[:, shuffled], radii[:, shuffled], 1.5).item() == pytest.approx(expected, rel=1e-4)
    p = shrunk.clone().requires_grad_(True)
    losses.surface_loss(p, skeleton, radii, 1.5).backward()
    outward = shrunk[0] - axis_foot
    assert ((p.grad[0] * outward).sum(1) < 0).all()  # descending the loss moves every point outward


def test_surface_ignores_points_off_the_branch_and_is_batch_independent():
    points, skeleton, radii = _branch(lambda t: np.full_like(t, 0.02), noise=0.002, seed=3)
    noisy = losses.surface_loss(points, skeleton, radii, 1.5).item()
    assert noisy > 1e-4
    axis = (skeleton[0, -1] - skeleton[0, 0]) / torch.linalg.norm(skeleton[0, -1] - skeleton[0, 0])
    side = torch.linalg.cross(axis, torch.tensor([1.0, 0.0, 0.0]))
    side = side / torch.linalg.norm(side)
    sub_branch = skeleton[0, 20:30] + 0.07 * side  # 3.5 radii off the axis
    past_tip = skeleton[0, -1] + 0.05 * axis + 0.01 * side
    extra = torch.cat([points[0], sub_branch, past_tip[None]]).unsqueeze(0)
    assert losses.surface_loss(extra, skeleton, radii, 1.5).item() == pytest.approx(noisy, rel=1e-5)
    two = losses.surface_loss(_twice(points), _twice(skeleton), _twice(radii), 1.5).item()
    assert two == pytest.approx(noisy, rel=1e-6)
    far = (skeleton + 1.0).expand(1, -1, -1)  # no point near this skeleton: adds 0, not nan
    assert losses.surface_loss(points, far, radii, 1.5).item() == 0.0


def _scaled_rings(points, skeleton, scales):
    """A _branch cloud with each point moved toward its own skeleton point by a factor (N,) of its radius."""
    foot = skeleton[0].repeat_interleave(points.shape[1] // skeleton.shape[1], dim=0)
    return (foot + scales[:, None] * (points[0] - foot)).unsqueeze(0)


def test_interior_is_zero_on_and_outside_the_surface_and_within_the_margin():
    points, skeleton, radii = _branch(lambda t: 0.06 - 0.04 * t)
    assert losses.interior_loss(points, skeleton, radii, 1.5, 0.2).item() < 1e-7
    for scale in (0.85, 1.2, 1.45):  # inside the margin, outside the surface, far outside but near
        moved = _scaled_rings(points, skeleton, torch.full((points.shape[1],), scale))
        assert losses.interior_loss(moved, skeleton, radii, 1.5, 0.2).item() < 1e-7
    assert losses.surface_loss(_scaled_rings(points, skeleton, torch.full((points.shape[1],), 1.2)),
                               skeleton, radii, 1.5).item() > 1e-3  # what the two-sided term sees there


def test_interior_matches_a_brute_force_depth_and_pushes_only_the_filling_points_out():
    points, skeleton, radii = _branch(lambda t: 0.06 - 0.04 * t)
    count = points.shape[1]
    scales = torch.tensor(np.random.default_rng(4).uniform(0.0, 1.3, count), dtype=torch.float32)
    filled = _scaled_rings(points, skeleton, scales)
    own_radius = radii[0].repeat_interleave(count // skeleton.shape[1]).double()
    expected = torch.relu((0.8 - scales.double()) * own_radius).mean().item()  # every point is near its axis
    assert expected > 1e-3
    assert losses.interior_loss(filled, skeleton, radii, 1.5, 0.2).item() == pytest.approx(expected, rel=1e-4)
    shuffled = torch.randperm(skeleton.shape[1], generator=torch.Generator().manual_seed(0))
    assert losses.interior_loss(filled, skeleton[:, shuffled], radii[:, shuffled], 1.5, 0.2).item() == \
        pytest.approx(expected, rel=1e-4)
    two = losses.interior_loss(_twice(filled), _twice(skeleton), _twice(radii), 1.5, 0.2).item()
    assert two == pytest.approx(expected, rel=1e-6)
    p = filled.clone().requires_grad_(True)
    losses.interior_loss(p, skeleton, radii, 1.5, 0.2).backward()
    foot = skeleton[0].repeat_interleave(count // skeleton.shape[1], dim=0)
    outward = filled[0] - foot
    deep, shallow = scales < 0.79, scales > 0.81
    assert ((p.grad[0][deep] * outward[deep]).sum(1) < 0).all()  # descending moves every filling point out
    assert (p.grad[0][shallow] == 0).all()


def test_interior_ignores_points_off_the_branch_and_refuses_a_bad_margin():
    points, skeleton, radii = _branch(lambda t: np.full_like(t, 0.02))
    axis = (skeleton[0, -1] - skeleton[0, 0]) / torch.linalg.norm(skeleton[0, -1] - skeleton[0, 0])
    past_tip = skeleton[0, -1] + 0.05 * axis  # on the axis line, past the end: not near
    extra = torch.cat([points[0], past_tip[None]]).unsqueeze(0)
    assert losses.interior_loss(extra, skeleton, radii, 1.5, 0.2).item() < 1e-7
    far = (skeleton + 1.0).expand(1, -1, -1)
    assert losses.interior_loss(points, far, radii, 1.5, 0.2).item() == 0.0
    with pytest.raises(ValueError, match="margin"):
        losses.interior_loss(points, skeleton, radii, 1.5, 1.0)
    from training.config import ConfigError, config_from_dict

    with pytest.raises(ConfigError, match=r"bad.toml: \[loss\]: interior_margin"):
        config_from_dict({"loss": {"interior_margin": 1.5}}, "bad.toml")


def _half_tube(points, skeleton, side):
    """The points of a _branch cloud on one side (unit vector side (3,)) of its axis."""
    foot = skeleton[0].repeat_interleave(points.shape[1] // skeleton.shape[1], dim=0)
    return points[:, ((points[0] - foot) @ side) > 1e-9]


def test_balance_zero_around_the_axis_and_two_over_pi_radii_for_half_a_tube():
    points, skeleton, radii = _branch(lambda t: 0.06 - 0.04 * t)
    assert losses.balance_loss(points, skeleton, radii, 1.5).item() < 1e-6
    assert losses.variance_loss(points, skeleton, radii).item() < 1e-8
    cylinder, cylinder_skeleton, cylinder_radii = _branch(lambda t: np.full_like(t, 0.05), ring=400)
    axis = cylinder_skeleton[0, 1] - cylinder_skeleton[0, 0]
    side = torch.linalg.cross(axis, torch.tensor([1.0, 0.0, 0.0]))
    side = side / torch.linalg.norm(side)
    half = _half_tube(cylinder, cylinder_skeleton, side)
    # a half tube at the right radius: invisible to the variance and surface terms, 2r/pi to this one
    assert losses.variance_loss(half, cylinder_skeleton, cylinder_radii).item() < 1e-8
    assert losses.surface_loss(half, cylinder_skeleton, cylinder_radii, 1.5).item() < 1e-6
    assert losses.balance_loss(half, cylinder_skeleton, cylinder_radii, 1.5).item() == pytest.approx(0.1 / np.pi, rel=0.01)
    p = half.clone().requires_grad_(True)
    losses.balance_loss(p, cylinder_skeleton, cylinder_radii, 1.5).backward()
    assert ((p.grad[0] @ side) > 0).all()  # descending the loss moves every point toward the empty side


def test_balance_brute_force_ignores_points_off_the_branch_and_is_batch_independent():
    points, skeleton, radii = _branch(lambda t: np.full_like(t, 0.02), noise=0.004, seed=5)
    keep = torch.rand(points.shape[1], generator=torch.Generator().manual_seed(1)) < 0.6
    points = points[:, keep]
    vectors, index, near = (a.numpy() for a in ops.axis_offsets(points, skeleton, radii, 1.5))
    square, count = 0.0, near[0].sum()
    for j in range(skeleton.shape[1]):
        mine = near[0] & (index[0] == j)
        if mine.any():
            square += mine.sum() * np.sum(vectors[0][mine].mean(0) ** 2)
    value = losses.balance_loss(points, skeleton, radii, 1.5).item()
    assert value == pytest.approx(np.sqrt(square / count), rel=1e-4) and value > 1e-4
    axis = (skeleton[0, -1] - skeleton[0, 0]) / torch.linalg.norm(skeleton[0, -1] - skeleton[0, 0])
    side = torch.linalg.cross(axis, torch.tensor([1.0, 0.0, 0.0]))
    sub_branch = skeleton[0, 20:30] + 0.07 * side / torch.linalg.norm(side)  # 3.5 radii off the axis
    extra = torch.cat([points[0], sub_branch]).unsqueeze(0)
    assert losses.balance_loss(extra, skeleton, radii, 1.5).item() == pytest.approx(value, rel=1e-5)
    assert losses.balance_loss(_twice(points), _twice(skeleton), _twice(radii), 1.5).item() == pytest.approx(value, rel=1e-6)
    far = skeleton + 1.0
    assert losses.balance_loss(points, far, radii, 1.5).item() == 0.0


def test_losses_stay_float32_under_autocast():
    a, b = _cloud(2, 64, 14), _cloud(2, 80, 15)
    plain = losses.chamfer_l1(a, b)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        inside = losses.chamfer_l1(a.bfloat16(), b)
        rep = losses.repulsion_loss(a, radius=0.2)
    assert inside.dtype == torch.float32 and rep.dtype == torch.float32
    assert inside.item() == pytest.approx(plain.item(), rel=1e-2)
    assert rep.item() == pytest.approx(losses.repulsion_loss(a, radius=0.2).item(), rel=1e-6)
