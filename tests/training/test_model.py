"""training.model: output shapes, determinism, the skeleton's convexity, gradients, the denoising mask, paper size."""

from __future__ import annotations

import time

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from training import ops  # noqa: E402
from training.model import (  # noqa: E402
    BranchCompletionModel,
    ModelConfig,
    PointDiscriminator,
    count_parameters,
    onto_scan_circle,
    scan_log_distances,
    scan_log_spread,
)

TINY = ModelConfig.tiny()


def _cloud(batch: int, points: int, seed: int = 0) -> torch.Tensor:
    """Points on a noisy cylinder-like branch inside the unit sphere."""
    g = torch.Generator().manual_seed(seed)
    t = torch.rand(batch, points, 1, generator=g) * 1.6 - 0.8
    angle = torch.rand(batch, points, 1, generator=g) * 6.2832
    radius = 0.1 + 0.02 * torch.randn(batch, points, 1, generator=g)
    return torch.cat([radius * torch.cos(angle), radius * torch.sin(angle), t], dim=-1)


def _model(config: ModelConfig = TINY, seed: int = 0) -> BranchCompletionModel:
    torch.manual_seed(seed)
    return BranchCompletionModel(config)


def _expected_shapes(config: ModelConfig, batch: int) -> dict[str, tuple[int, ...]]:
    return {
        "coarse": (batch, config.queries, 3),
        "dense": (batch, config.dense_points, 3),
        "skeleton": (batch, config.skeleton_points, 3),
        "skeleton_radii": (batch, config.skeleton_points),
        "skeleton_weights": (batch, config.queries, config.skeleton_points),
    }


def test_eval_shapes():
    model = _model().eval()
    with torch.no_grad():
        out = model(_cloud(2, TINY.input_points))
    assert {k: tuple(v.shape) for k, v in out.items()} == _expected_shapes(TINY, 2)
    assert all(torch.isfinite(v).all() for v in out.values())


def test_train_shapes_include_denoising():
    model = _model().train()
    partial = _cloud(2, TINY.input_points)
    out = model(partial)
    expected = _expected_shapes(TINY, 2)
    d, s = TINY.denoise_queries, TINY.dense_per_query
    per_centre = max(1, s * TINY.input_points // TINY.dense_points)
    expected.update(denoise_centres=(2, d, 3), denoise_pred=(2, d * s, 3), denoise_target=(2, d * per_centre, 3))
    assert {k: tuple(v.shape) for k, v in out.items()} == expected
    # With the complete cloud, the target is AdaPoinTr's: S nearest complete points per centre.
    out = model(partial, complete=_cloud(2, TINY.dense_points, seed=1))
    assert out["denoise_target"].shape == (2, d * s, 3)


def test_without_skeleton_branch():
    config = ModelConfig.tiny(skeleton=False)
    model = _model(config).eval()
    with torch.no_grad():
        out = model(_cloud(1, config.input_points))
    assert set(out) == {"coarse", "dense"}
    assert count_parameters(model) < count_parameters(_model())


def test_eval_is_deterministic():
    model = _model().eval()
    partial = _cloud(2, TINY.input_points)
    with torch.no_grad():
        first, second = model(partial), model(partial.clone())
    for key in first:
        assert torch.equal(first[key], second[key]), key


def test_batch_members_are_independent():
    model = _model().eval()
    partial = _cloud(3, TINY.input_points)
    with torch.no_grad():
        together = model(partial)["dense"]
        alone = model(partial[1:2])["dense"]
    torch.testing.assert_close(together[1:2], alone, rtol=1e-4, atol=1e-5)


def test_skeleton_is_convex_combination_of_coarse_points():
    model = _model().eval()
    with torch.no_grad():
        out = model(_cloud(2, TINY.input_points))
    weights = out["skeleton_weights"]
    assert (weights >= 0).all()
    torch.testing.assert_close(weights.sum(dim=1), torch.ones(2, TINY.skeleton_points))
    rebuilt = torch.einsum("bqk,bqc->bkc", weights, out["coarse"])
    torch.testing.assert_close(out["skeleton"], rebuilt, rtol=1e-5, atol=1e-6)
    # Inside the coarse bounding box (a consequence of convexity).
    low, high = out["coarse"].amin(dim=1, keepdim=True), out["coarse"].amax(dim=1, keepdim=True)
    assert ((out["skeleton"] >= low - 1e-6) & (out["skeleton"] <= high + 1e-6)).all()
    assert (out["skeleton_radii"] >= 0).all()


def test_gradients_reach_every_parameter():
    model = _model().train()
    out = model(_cloud(2, TINY.input_points))
    loss = out["dense"].square().mean() + out["skeleton"].square().mean() + out["skeleton_radii"].mean()
    loss.backward()
    missing = [name for name, p in model.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not missing, missing
    assert all(torch.isfinite(p.grad).all() for p in model.parameters())


def test_denoising_queries_do_not_leak_into_normal_outputs():
    model = _model().train()
    partial = _cloud(2, TINY.input_points)
    noisy = partial[:, : TINY.denoise_queries] + 0.01
    first = model(partial, denoise_points=noisy)
    second = model(partial, denoise_points=noisy + torch.randn_like(noisy) * 0.3)
    assert not torch.allclose(first["denoise_pred"], second["denoise_pred"])
    for key in ("coarse", "dense", "skeleton", "skeleton_radii"):
        assert torch.equal(first[key], second[key]), key


def test_discriminator_gives_one_logit_per_cloud():
    torch.manual_seed(0)
    discriminator = PointDiscriminator(TINY)
    clouds = _cloud(3, TINY.dense_points).requires_grad_(True)
    logits = discriminator(clouds)
    assert logits.shape == (3,)
    logits.sum().backward()
    assert clouds.grad is not None and clouds.grad.abs().sum() > 0
    assert all(p.grad is not None for p in discriminator.parameters())


def test_dense_output_can_keep_the_input_and_generate_the_rest():
    config = ModelConfig.tiny(dense_keeps_input=True)
    model = _model(config).eval()
    partial = _cloud(2, config.input_points)
    with torch.no_grad():
        out = model(partial)
    assert {k: tuple(v.shape) for k, v in out.items()} == _expected_shapes(config, 2)
    assert config.dense_per_query * config.queries == config.dense_points - config.input_points
    assert torch.equal(out["dense"][:, -config.input_points:], partial)
    # The generated part is the same head's work, not more copies of the input.
    generated = out["dense"][:, : -config.input_points]
    assert ops.nearest_neighbour(generated, partial)[0].amax() > 1e-3
    with pytest.raises(ValueError, match="minus input_points"):
        ModelConfig.tiny(dense_keeps_input=True, dense_points=ModelConfig.tiny().input_points)


def test_coarse_points_can_start_from_the_encoder_proxies():
    config = ModelConfig.tiny(coarse_from_proxies=True, coarse_points=2 * ModelConfig.tiny().grouper_points[1])
    model = _model(config)
    partial = _cloud(2, config.input_points)
    out = model.eval()(partial)
    assert {k: tuple(v.shape) for k, v in out.items()} == _expected_shapes(config, 2)
    out["dense"].sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in model.coarse_head.parameters())
    # With zero offsets every candidate is a proxy or an FPS seed, so every coarse point is an input point.
    last = model.coarse_head.net[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.zero_()
        proxies, features = model.grouper(partial)
        memory = model.encoder(proxies, features)
        candidates = model.coarse_head(proxies, memory, model.global_feature(memory))
        assert torch.equal(candidates, proxies.repeat_interleave(2, dim=1))
        coarse = model(partial)["coarse"]
    assert ops.nearest_neighbour(coarse, partial)[0].amax() == 0
    with pytest.raises(ValueError, match="multiple of the proxy count"):
        ModelConfig.tiny(coarse_from_proxies=True, coarse_points=ModelConfig.tiny().grouper_points[1] + 1)


def test_sunflower_disk_covers_the_unit_disk_evenly():
    from training.model import sunflower_disk

    disk = sunflower_disk(112)
    radius = disk.norm(dim=1)
    assert disk.shape == (112, 2) and radius.max() < 1
    # Equal areas hold equal counts: a quarter of the points lie within radius 1/2, half within 1/sqrt(2).
    assert abs(int((radius < 0.5).sum()) - 28) <= 1 and abs(int((radius < 0.5 ** 0.5).sum()) - 56) <= 1
    assert torch.cdist(disk, disk).add(torch.eye(112)).min() > 0.5 / 112 ** 0.5


def test_folding_head_places_each_query_patch_by_its_disk():
    config = ModelConfig.tiny(dense_folding=True)
    model = _model(config)
    partial = _cloud(2, config.input_points)
    out = model.eval()(partial)
    assert {k: tuple(v.shape) for k, v in out.items()} == _expected_shapes(config, 2)
    out["dense"].sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in model.dense_head.offsets.parameters())
    patches = out["dense"].detach().reshape(2, config.queries, config.dense_per_query, 3)
    assert patches.std(dim=2).min() > 0
    # The disk enters only through the two seed layers: without them a query's points all coincide.
    with torch.no_grad():
        model.dense_head.offsets.first_seed.weight.zero_()
        model.dense_head.offsets.second_seed.weight.zero_()
        collapsed = model(partial)["dense"].reshape(2, config.queries, config.dense_per_query, 3)
    assert torch.allclose(collapsed, collapsed[:, :, :1].expand_as(collapsed), atol=1e-6)


def _on_the_cloud_axis(model: BranchCompletionModel) -> BranchCompletionModel:
    """model whose skeleton is the axis of _cloud's cylinder (radius 0.1), still in the skeleton head's graph.

    An untrained skeleton head puts all its points within 1e-4 of one place, a tube too short to hold
    any dense point; a trained one follows the branch.
    """
    skeleton_branch = model._skeleton

    def on_axis(*args):
        out = skeleton_branch(*args)
        k = out["skeleton"].shape[1]
        axis = torch.stack([torch.zeros(k), torch.zeros(k), torch.linspace(-0.8, 0.8, k)], -1)
        out["skeleton"] = out["skeleton"] * 0 + axis
        out["skeleton_radii"] = out["skeleton_radii"] * (0.1 / out["skeleton_radii"].detach())
        return out

    model._skeleton = on_axis
    return model


def test_dense_outside_skeleton_leaves_no_generated_point_inside_its_own_tube():
    from training import ops

    config = ModelConfig.tiny(dense_outside_skeleton=True)
    partial = _cloud(2, config.input_points)
    out = _on_the_cloud_axis(_model(config)).eval()(partial)
    assert {k: tuple(v.shape) for k, v in out.items()} == _expected_shapes(config, 2)
    plain = _on_the_cloud_axis(_model(ModelConfig.tiny())).eval()(partial)
    for name in ("coarse", "skeleton", "skeleton_radii"):  # the same weights: only the dense points move
        torch.testing.assert_close(out[name], plain[name])
    depth, near = ops.surface_offsets(out["dense"], out["skeleton"], out["skeleton_radii"], reach=1.0)
    assert near.sum() > 50 and depth[near].min() > -1e-6  # the pushed points lie on the surface
    plain_depth, plain_near = ops.surface_offsets(plain["dense"], plain["skeleton"], plain["skeleton_radii"], reach=1.0)
    inside = plain_near & (plain_depth < -1e-6)
    assert inside.sum() > 50  # the untrained published head does fill the tube
    torch.testing.assert_close(out["dense"][~inside], plain["dense"][~inside])
    torch.testing.assert_close(out["dense"][inside][:, :2].norm(dim=1), torch.full((int(inside.sum()),), 0.1))


def test_dense_outside_skeleton_skipped_for_a_step_is_the_published_head():
    partial = _cloud(2, TINY.input_points)
    model = _on_the_cloud_axis(_model(ModelConfig.tiny(dense_outside_skeleton=True))).eval()
    skipped, pushed = model(partial, push_out_of_tube=False), model(partial)
    plain = _on_the_cloud_axis(_model(TINY)).eval()(partial)
    for name in plain:
        torch.testing.assert_close(skipped[name], plain[name])
    assert (pushed["dense"] - plain["dense"]).abs().amax() > 0.01


def _dense_and_head_gradients(gradient: str | None) -> tuple[torch.Tensor, list[torch.Tensor], list]:
    """(dense, dense head grads, skeleton head grads) of a linear loss on the dense points; gradient None: no push."""
    push = {} if gradient is None else {"dense_outside_skeleton": True, "dense_outside_skeleton_gradient": gradient}
    model = _on_the_cloud_axis(_model(ModelConfig.tiny(**push))).train()
    torch.manual_seed(3)  # the same denoising jitter for every model
    dense = model(_cloud(2, TINY.input_points))["dense"]
    weights = torch.randn(dense.shape, generator=torch.Generator().manual_seed(4))
    (dense * weights).sum().backward()  # its gradient is the same at every place a point may be pushed to
    return (dense.detach(), [p.grad.clone() for p in model.dense_head.parameters()],
            [p.grad for p in model.skeleton_head.parameters()])


def test_dense_outside_skeleton_gradient_modes():
    plain_dense, plain_grads, plain_skeleton_grads = _dense_and_head_gradients(None)
    assert all(g is None or g.abs().sum() == 0 for g in plain_skeleton_grads)
    full_dense, _, full_skeleton_grads = _dense_and_head_gradients("full")
    assert all(g is not None and g.abs().sum() > 0 for g in full_skeleton_grads)  # the chamfer trains the radii
    for mode in ("detached", "straight_through", "straight_through_with_tube"):
        dense, grads, skeleton_grads = _dense_and_head_gradients(mode)
        torch.testing.assert_close(dense, full_dense)  # the same points: only the gradient differs
        if mode == "straight_through_with_tube":  # the tube is trained as under "full"
            for g, f in zip(skeleton_grads, full_skeleton_grads):
                torch.testing.assert_close(g, f)
        else:
            assert all(g is None or g.abs().sum() == 0 for g in skeleton_grads)
        assert all(g.abs().sum() > 0 for g in grads)
        # Straight through, the dense head is trained as if nothing were pushed; detached, a point inside
        # the tube loses its radial gradient, as under "full".
        same_as_plain = all(torch.allclose(g, p, atol=1e-6) for g, p in zip(grads, plain_grads))
        assert same_as_plain == mode.startswith("straight_through")
    assert (full_dense - plain_dense).abs().amax() > 0.01


SCAN_INPUTS = [{}, {"skeleton_radius_scan_neighbours": 8}, {"skeleton_radius_scan_spread": 16}]


def _with_radius_head(seed: int = 0, **scan_input) -> tuple[BranchCompletionModel, BranchCompletionModel]:
    """(tiny model with the radius head and any scan_input options, the same weights without it), in eval mode."""
    plain = _model(TINY, seed).eval()
    headed = _model(ModelConfig.tiny(skeleton_radius_head=True, **scan_input), seed).eval()
    missing = headed.load_state_dict(plain.state_dict(), strict=False).missing_keys
    assert missing and all(k.startswith("skeleton_head.radius_scale.") for k in missing)
    return headed, plain


@pytest.mark.parametrize("scan_input", SCAN_INPUTS)
def test_skeleton_radius_head_starts_as_the_published_radii_and_cannot_overflow(scan_input):
    headed, plain = _with_radius_head(**scan_input)
    partial = _cloud(2, TINY.input_points)
    with torch.no_grad():
        base, out = plain(partial), headed(partial)
        for name in ("dense", "skeleton", "skeleton_radii"):
            torch.testing.assert_close(out[name], base[name])
        last = headed.skeleton_head.radius_scale[-1]
        limit = headed.skeleton_head.RADIUS_SCALE_LOG_LIMIT
        for log_scale in (1.5, -1.5, 1000.0, -1000.0):
            last.bias.fill_(log_scale)
            scaled = headed(partial)
            factor = np.exp(np.clip(log_scale, -limit, limit))
            torch.testing.assert_close(scaled["skeleton_radii"], base["skeleton_radii"] * factor)
            torch.testing.assert_close(scaled["skeleton"], base["skeleton"])


def test_scan_log_distances_match_brute_force():
    centres, scan = _cloud(2, 7, seed=1), _cloud(2, 50, seed=2)
    got = scan_log_distances(centres, scan, 5).numpy()
    c, p = centres.double().numpy(), scan.double().numpy()
    distances = np.sqrt(((c[:, :, None] - p[:, None]) ** 2).sum(-1))
    np.testing.assert_allclose(got, np.log(np.sort(distances, axis=-1)[..., :5]), atol=1e-4)
    on_a_scan_point = scan_log_distances(scan[:, :1], scan, 1)
    assert torch.isfinite(on_a_scan_point).all()  # a centre on a scan point: log of the clamp, not -inf


def test_scan_log_spread_is_the_log_sqrt_of_the_neighbourhood_eigenvalues():
    centres, scan = _cloud(2, 7, seed=1), _cloud(2, 50, seed=2)
    got = scan_log_spread(centres, scan, 12).numpy()
    c, p = centres.double().numpy(), scan.double().numpy()
    for b in range(2):
        for j in range(7):
            near = p[b][np.argsort(((p[b] - c[b, j]) ** 2).sum(-1))[:12]]
            eigenvalues = np.linalg.eigvalsh(np.cov(near.T, bias=True))[::-1]
            np.testing.assert_allclose(got[b, j], 0.5 * np.log(eigenvalues), atol=2e-3)
    flat = scan.clone()
    flat[..., 2] = 0.0  # a plane: its third spread is the floor, not log 0
    assert torch.isfinite(scan_log_spread(centres, flat, 12)).all()


# A window that holds enough of _cloud's points (radius 0.1, 1.6 long, TINY.input_points) for a circle.
SCAN_CIRCLE = {"skeleton_scan_circle": True, "skeleton_scan_circle_reach": 0.2,
               "skeleton_scan_circle_half_length": 0.1}


def _spread_skeleton(model: BranchCompletionModel) -> BranchCompletionModel:
    """The model with peaked skeleton weights: its centres near single coarse points, not all at their mean.

    Random weights put every centre within 1e-4 of the others, where each centre's local axis (toward
    its nearest other centre) is rounding noise.
    """
    with torch.no_grad():
        model.skeleton_head.net[-1].weight.mul_(50.0)
    return model


@pytest.mark.parametrize("scan_input", SCAN_INPUTS + [SCAN_CIRCLE])
def test_skeleton_radius_head_sees_the_scan_only_with_a_scan_input(scan_input):
    partial = _cloud(2, TINY.input_points)
    moved = partial.clone()
    moved[:, :, :2] *= 1.5  # the scanned surface 1.5x further from the branch axis
    headed, _ = _with_radius_head(**scan_input)
    head = headed.skeleton_head
    with torch.no_grad():
        head.radius_scale[-1].weight.normal_(0.0, 0.5, generator=torch.Generator().manual_seed(0))
        global_feature, q = torch.randn(2, TINY.global_dim), torch.randn(2, 24, TINY.encoder_dim)
        xyz = partial[:, :24]
        radii = [head(global_feature, q, xyz, scan)[1] for scan in (partial, moved)]
    assert torch.equal(radii[0], radii[1]) == (not scan_input)


def _half_branch_scan(radius: float, count: int = 3000, seed: int = 0) -> torch.Tensor:
    """(1, count, 3): the scanned half (20-160 degrees) of a branch of this radius along z, 0.4 long, 1 % noise."""
    g = torch.Generator().manual_seed(seed)
    angle = torch.deg2rad(20 + 140 * torch.rand(count, generator=g))
    r = radius * (1 + 0.01 * torch.randn(count, generator=g))
    along = 0.4 * torch.rand(count, generator=g) - 0.2
    return torch.stack([r * torch.cos(angle), r * torch.sin(angle), along], -1)[None]


def test_onto_scan_circle_moves_centres_a_radius_off_a_half_scanned_branch_onto_its_axis():
    # The published centres sit toward the scanned side (convex combinations of coarse points that
    # lean there); the circle of the scan's points around them leads back to the axis.
    for radius in (0.01, 0.03):
        z = torch.linspace(-0.1, 0.1, 21)
        centres = torch.stack([torch.zeros_like(z), torch.full_like(z, radius), z], -1)[None]
        shift, fitted, reach = onto_scan_circle(centres, _half_branch_scan(radius), 0.01, (0.06,), 2)
        assert (reach == 1).all()
        moved = centres + shift
        assert moved[0, :, :2].norm(dim=-1).amax() < 0.05 * radius
        torch.testing.assert_close(fitted, torch.full_like(fitted, radius), rtol=0.03, atol=0.0)
        torch.testing.assert_close(moved[..., 2], centres[..., 2])  # only across the axis


def test_onto_scan_circle_along_the_scans_axes_reads_a_branch_that_the_skeletons_tilted_axes_read_thick():
    # Centres in pairs, each pair's nearest-neighbour axis leaning 35 degrees off the branch: a slab across it
    # cuts an ellipse and reads the radius thick, a slab across the scan's own direction reads it.
    radius = 0.02
    z = torch.linspace(-0.1, 0.1, 11).repeat_interleave(2)
    lean = torch.tensor([0.0, 1.0]).repeat(11) * 0.007
    centres = torch.stack([torch.tan(torch.deg2rad(torch.tensor(35.0))) * lean, torch.zeros_like(z), z + lean], -1)[None]
    scan = _half_branch_scan(radius, count=6000)
    _, tilted, tilted_reach = onto_scan_circle(centres, scan, 0.01, (0.06,), 2)
    _, along_scan, reach = onto_scan_circle(centres, scan, 0.01, (0.06,), 2, axis_radius=0.08)
    assert (reach == 1).all() and (tilted_reach == 1).all()
    assert tilted.mean() > 1.1 * radius
    torch.testing.assert_close(along_scan, torch.full_like(along_scan, radius), rtol=0.03, atol=0.0)


def test_onto_scan_circle_widens_only_for_the_centres_that_no_narrower_reach_fits():
    z = torch.linspace(-0.1, 0.1, 21)
    thick, thin = 0.08, 0.01  # a circle wider than the first reach, and one well inside it
    scan = torch.cat([_half_branch_scan(thick), _half_branch_scan(thin) + torch.tensor([1.0, 0.0, 0.0])], 1)
    centres = torch.cat([torch.stack([torch.zeros_like(z), torch.full_like(z, r), z], -1) + torch.tensor([x, 0, 0])
                         for r, x in ((thick, 0.0), (thin, 1.0))])[None]
    narrow = onto_scan_circle(centres, scan, 0.01, (0.06,), 2)
    widened = onto_scan_circle(centres, scan, 0.01, (0.06, 0.12), 2)
    thick_rows, thin_rows = slice(0, 21), slice(21, 42)
    assert (narrow[2][0, thick_rows] == 0).all() and (narrow[2][0, thin_rows] == 1).all()
    assert (widened[2][0, thick_rows] == 2).all() and (widened[2][0, thin_rows] == 1).all()  # which reach fitted
    torch.testing.assert_close(widened[1][0, thick_rows], torch.full((21,), thick), rtol=0.03, atol=0.0)
    moved = centres + widened[0]
    assert moved[0, thick_rows, :2].norm(dim=-1).amax() < 0.05 * thick
    for narrow_out, widened_out in zip(narrow, widened):  # the thin branch keeps its narrow fit exactly
        assert torch.equal(narrow_out[0, thin_rows], widened_out[0, thin_rows])


def test_the_wider_scan_circle_reaches_are_tried_in_eval_mode_only(monkeypatch):
    import training.model as model_module

    asked = []

    def recording(centres, scan, half_length, reaches, iterations, **options):
        asked.append(tuple(reaches))
        return onto_scan_circle(centres, scan, half_length, reaches, iterations, **options)

    monkeypatch.setattr(model_module, "onto_scan_circle", recording)
    model = _model(ModelConfig.tiny(skeleton_radius_head=True, **SCAN_CIRCLE,
                                    skeleton_scan_circle_wider_reaches=(0.3, 0.4)))
    partial = _cloud(2, TINY.input_points)
    model.train()(partial)
    with torch.no_grad():
        model.eval()(partial)
    assert asked == [(0.2,), (0.2, 0.3, 0.4)]


def test_skeleton_scan_circle_moves_the_centres_without_a_gradient_and_gives_the_radii():
    config = ModelConfig.tiny(skeleton_radius_head=True, **SCAN_CIRCLE)
    headed = _model(config).eval()
    plain = _spread_skeleton(_model(ModelConfig.tiny(skeleton_radius_head=True)).eval())
    weights = plain.state_dict()
    headed.load_state_dict(weights)  # the option adds no weights
    partial = _cloud(2, TINY.input_points)
    out, published = headed(partial), plain(partial)
    moved = (out["skeleton"] - published["skeleton"]).norm(dim=-1)
    assert moved.amax() > 1e-3
    # Scan circles around the published centres moved them toward _cloud's axis (x = y = 0).
    assert out["skeleton"][..., :2].norm(dim=-1).mean() < published["skeleton"][..., :2].norm(dim=-1).mean()
    # Each circle's radius where one fits.
    window = (config.skeleton_scan_circle_half_length, (config.skeleton_scan_circle_reach,),
              config.skeleton_scan_circle_iterations)
    _, circle_radius, reach = onto_scan_circle(published["skeleton"].detach(), partial, *window)
    valid = reach > 0
    assert valid.any()
    torch.testing.assert_close(out["skeleton_radii"][valid], circle_radius[valid])
    assert torch.equal(out["skeleton_radius_reach"], reach)  # the model says which radii are circles'
    assert (out["skeleton_radii"][~valid] != circle_radius[~valid]).all()
    # A slab too thin to hold a circle's points: no centre moves, and the radii are the published ones.
    thin = _model(ModelConfig.tiny(skeleton_radius_head=True, **{**SCAN_CIRCLE,
                                                                 "skeleton_scan_circle_half_length": 1e-5}))
    thin.eval().load_state_dict(weights)
    with torch.no_grad():
        unmoved = thin(partial)
    for name in ("skeleton", "skeleton_radii"):
        torch.testing.assert_close(unmoved[name], published[name])
    grad_moved = torch.autograd.grad(out["skeleton"].sum(), headed.skeleton_head.net[0].weight)[0]
    grad_published = torch.autograd.grad(published["skeleton"].sum(), plain.skeleton_head.net[0].weight)[0]
    torch.testing.assert_close(grad_moved, grad_published)  # the shift adds no gradient


def test_skeleton_scan_circles_are_fitted_to_the_scan_given_else_to_the_partial():
    config = ModelConfig.tiny(skeleton_radius_head=True, **SCAN_CIRCLE)
    model = _spread_skeleton(_model(config)).eval()
    partial = _cloud(2, TINY.input_points)
    scan = _cloud(2, 5 * TINY.input_points, seed=1)  # the same branch shape, sampled five times as densely
    with torch.no_grad():
        alone, on_partial, on_scan = model(partial), model(partial, scan=partial), model(partial, scan=scan)
        model.skeleton_head.scan_circle = False
        published = model(partial)["skeleton"]
    for name in ("skeleton", "skeleton_radii", "skeleton_radius_reach"):
        assert torch.equal(alone[name], on_partial[name])
    window = (config.skeleton_scan_circle_half_length, (config.skeleton_scan_circle_reach,),
              config.skeleton_scan_circle_iterations)
    shift, circle_radius, reach = onto_scan_circle(published, scan, *window)
    assert torch.equal(on_scan["skeleton_radius_reach"], reach) and (reach > 0).any()
    torch.testing.assert_close(on_scan["skeleton"], published + shift)
    torch.testing.assert_close(on_scan["skeleton_radii"][reach > 0], circle_radius[reach > 0])
    torch.testing.assert_close(on_scan["coarse"], alone["coarse"])  # only the circles read the scan


def test_radius_loss_trains_the_radius_head_not_where_the_skeleton_points_sit():
    from training import losses

    headed, _ = _with_radius_head()
    with torch.no_grad():  # a head that has begun to learn, so the gradient reaches its first layers
        headed.skeleton_head.radius_scale[-1].weight.normal_(0.0, 0.1)
    out = headed.train()(_cloud(2, TINY.input_points))
    true_centres, true_radii = _cloud(2, 40, seed=5), torch.full((2, 40), 0.1)
    losses.skeleton_radius_loss(out["skeleton"], true_centres, out["skeleton_radii"], true_radii).backward()
    head = headed.skeleton_head
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in head.radius_scale.parameters())
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in head.net.parameters())


def test_skeleton_centre_offset_starts_as_the_published_centres_and_is_bounded():
    plain = _model(TINY).eval()
    offset = _model(ModelConfig.tiny(skeleton_centre_offset=True)).eval()
    missing = offset.load_state_dict(plain.state_dict(), strict=False).missing_keys
    assert missing and all(k.startswith("skeleton_head.centre_offset.") for k in missing)
    partial = _cloud(2, TINY.input_points)
    with torch.no_grad():
        base, out = plain(partial), offset(partial)
        for name in ("dense", "skeleton", "skeleton_radii"):
            torch.testing.assert_close(out[name], base[name])
        limit = offset.skeleton_head.CENTRE_OFFSET_LIMIT
        offset.skeleton_head.centre_offset[-1].bias.copy_(torch.tensor([1000.0, -1000.0, 0.0]))
        moved = offset(partial)["skeleton"]
    torch.testing.assert_close(moved - base["skeleton"], torch.tensor([limit, -limit, 0.0]).expand_as(moved))


def _fit_skeleton_to_an_axis_outside_the_coarse_hull(centre_offset: bool) -> tuple[float, float]:
    """Fit a tiny SkeletonHead's centres to the z axis from coarse points on a quarter arc of radius 0.05.

    Returns the centres' (smallest, mean) distance from the axis after 300 Adam steps on skeleton_cd_loss.
    """
    from training import losses
    from training.model import SkeletonHead

    torch.manual_seed(0)
    config = ModelConfig.tiny(skeleton_centre_offset=centre_offset)
    head = SkeletonHead(config)
    radius, g = 0.05, torch.Generator().manual_seed(3)
    angle = torch.rand(1, 64, generator=g) * (np.pi / 2)  # only the scanned quarter of the surface
    z = torch.rand(1, 64, generator=g) * 0.6 - 0.3
    coarse = torch.stack([radius * torch.cos(angle), radius * torch.sin(angle), z], dim=-1)
    axis = torch.stack([torch.zeros(50), torch.zeros(50), torch.linspace(-0.3, 0.3, 50)], dim=-1)[None]
    global_feature = torch.randn(1, config.global_dim, generator=g)
    q = torch.randn(1, 64, config.encoder_dim, generator=g)
    optimiser = torch.optim.Adam(head.parameters(), lr=3e-3)
    for _ in range(300):
        optimiser.zero_grad()
        losses.skeleton_cd_loss(head(global_feature, q, coarse, coarse)[0], axis).backward()
        optimiser.step()
    with torch.no_grad():
        off_axis = head(global_feature, q, coarse, coarse)[0][0, :, :2].norm(dim=-1)
    return off_axis.min().item(), off_axis.mean().item()


def test_skeleton_centre_offset_lets_the_skeleton_loss_reach_an_axis_outside_the_coarse_hull():
    # A convex combination of points on a quarter arc lies at least radius / sqrt(2) (the chord's
    # midpoint) from the arc's axis, whatever its weights learn; the offset head can reach the axis.
    radius = 0.05
    nearest, _ = _fit_skeleton_to_an_axis_outside_the_coarse_hull(centre_offset=False)
    assert nearest >= radius / np.sqrt(2) - 1e-6
    _, mean = _fit_skeleton_to_an_axis_outside_the_coarse_hull(centre_offset=True)
    assert mean < 0.1 * radius


def test_config_validation_and_round_trip():
    with pytest.raises(ValueError, match="multiple of queries"):
        ModelConfig.tiny(dense_points=500)
    for option in ("dense_outside_skeleton", "skeleton_radius_head", "skeleton_centre_offset"):
        with pytest.raises(ValueError, match=f"{option} needs the skeleton"):
            ModelConfig.tiny(skeleton=False, **{option: True})
    with pytest.raises(ValueError, match="gradient needs the push"):
        ModelConfig.tiny(dense_outside_skeleton_gradient="detached")
    modes = "full, detached, straight_through, straight_through_with_tube"
    with pytest.raises(ValueError, match=f"'sideways' is not one of {modes}"):
        ModelConfig.tiny(dense_outside_skeleton=True, dense_outside_skeleton_gradient="sideways")
    with pytest.raises(ValueError, match="scan_neighbours needs the radius head"):
        ModelConfig.tiny(skeleton_radius_scan_neighbours=8)
    with pytest.raises(ValueError, match="must be in 0..input_points"):
        ModelConfig.tiny(skeleton_radius_head=True, skeleton_radius_scan_neighbours=-1)
    with pytest.raises(ValueError, match="scan_spread needs the radius head"):
        ModelConfig.tiny(skeleton_radius_scan_spread=16)
    with pytest.raises(ValueError, match="scan_circle needs the radius head"):
        ModelConfig.tiny(skeleton_scan_circle=True)
    with pytest.raises(ValueError, match="reach > 0 and iterations >= 1"):
        ModelConfig.tiny(skeleton_radius_head=True, skeleton_scan_circle=True, skeleton_scan_circle_iterations=0)
    with pytest.raises(ValueError, match="wider than the last"):
        ModelConfig.tiny(skeleton_radius_head=True, skeleton_scan_circle=True,
                         skeleton_scan_circle_wider_reaches=(0.09, 0.09))
    with pytest.raises(ValueError, match="must be 0 or in 3..input_points"):
        ModelConfig.tiny(skeleton_radius_head=True, skeleton_radius_scan_spread=2)
    paper = ModelConfig.paper()
    assert paper.dense_per_query == 32
    as_json_like = {k: list(v) if isinstance(v, tuple) else v for k, v in paper.to_dict().items()}
    assert ModelConfig.from_dict(as_json_like) == paper
    with pytest.raises(ValueError, match="unknown"):
        ModelConfig.from_dict({"bogus": 1})


def test_paper_config_parameter_count():
    paper = BranchCompletionModel(ModelConfig.paper())
    backbone = BranchCompletionModel(ModelConfig(skeleton=False))
    discriminator = PointDiscriminator(ModelConfig.paper())
    total, base, disc = count_parameters(paper), count_parameters(backbone), count_parameters(discriminator)
    print(f"\nparameters: joint model {total:,}, AdaPoinTr backbone only {base:,}, discriminator {disc:,}")
    assert 25e6 < base < 40e6  # AdaPoinTr is about 30 M
    assert 40e6 < total < 70e6  # + skeleton query generator, decoder and head
    assert 0.5e6 < disc < 5e6


def test_paper_forward_on_cpu():
    torch.manual_seed(0)
    model = BranchCompletionModel(ModelConfig.paper()).eval()
    partial = _cloud(1, 2048)
    start = time.perf_counter()
    with torch.no_grad():
        out = model(partial)
    elapsed = time.perf_counter() - start
    print(f"\npaper forward, batch 1, CPU: {elapsed:.2f} s")
    assert out["dense"].shape == (1, 16384, 3)
    assert out["coarse"].shape == (1, 512, 3)
    assert out["skeleton"].shape == (1, 100, 3) and out["skeleton_radii"].shape == (1, 100)
    assert elapsed < 60
