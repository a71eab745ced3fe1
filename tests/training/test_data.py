"""training.data.BranchDataset on a tiny synthetic dataset written with real2sim.dataset."""

from __future__ import annotations

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from real2sim.dataset import (DatasetLayout, merge, read_layout, sample_id, write_plan, write_sample,  # noqa: E402
                              write_samples_record)
from real2sim.io_points import read_points  # noqa: E402
from training.data import BranchDataset, collate, resample_indices  # noqa: E402

VIEW_POINTS = (3000, 100)  # view 0 has more than 2048 points, view 1 fewer


def _branch(rng, offset):
    """An asymmetric (in x and y) tapered branch in metres: partial views, complete cloud, skeleton."""
    t = np.linspace(0.0, 1.0, 100)
    axis = np.array([0.6, 0.3, 0.74])
    axis /= np.linalg.norm(axis)
    centers = offset + 0.5 * t[:, None] * axis
    radii = 0.02 - 0.015 * t
    directions = np.tile(axis, (100, 1))

    def surface(n):
        k = rng.integers(0, 100, n)
        u = rng.normal(size=(n, 3))
        u -= (u @ axis)[:, None] * axis
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        return centers[k] + radii[k, None] * u

    complete = surface(16384)
    views = []
    for n in VIEW_POINTS:
        p = surface(4 * n)
        p = p[p[:, 0] > np.median(p[:, 0])][:n]  # one side only: a "partial" view
        labels = {"branch_id": np.zeros(n, np.int32), "station_id": np.zeros(n, np.uint8),
                  "ghost": np.zeros(n, np.uint8)}
        views.append((p, labels))
    return views, complete, centers, radii, directions


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds")
    layout = DatasetLayout(root, "tiny")
    split = {"train": ["tree_000"], "val": ["tree_001"], "test": []}
    write_plan(layout, {"views": 2, "seed": 0, "split": split})
    rng = np.random.default_rng(7)
    for tree, s in (("tree_000", "train"), ("tree_001", "val")):
        ids = []
        for b in range(2):
            sid = sample_id(tree, b)
            write_sample(layout, s, sid, *_branch(rng, np.array([0.1 * b, 0.2, 1.0 + b])))
            ids.append(sid)
        write_samples_record(layout, tree, {"split": s, "samples": ids})
    merge(root)
    return root


def test_shapes_dtypes_and_ids(dataset_root):
    ds = BranchDataset(dataset_root, "train")
    assert len(ds) == 2 and ds.sample_ids == ["tree_000_b000", "tree_000_b001"]
    item = ds[0]
    expected = {"partial": (2048, 3), "complete": (16384, 3), "skeleton": (100, 3), "skeleton_radii": (100,),
                "center": (3,), "scale": ()}
    for key, shape in expected.items():
        assert item[key].shape == shape, key
        assert item[key].dtype == torch.float32, key
    assert item["sample_id"] == "tree_000_b000"
    # normalised: the partial fits the unit sphere exactly
    assert torch.linalg.norm(item["partial"], dim=1).max().item() == pytest.approx(1.0, abs=1e-5)
    batch = collate([ds[0], ds[1]])
    assert batch["partial"].shape == (2, 2048, 3) and batch["scale"].shape == (2,)
    assert batch["sample_id"] == ["tree_000_b000", "tree_000_b001"]
    loader = torch.utils.data.DataLoader(ds, batch_size=2, collate_fn=collate)
    assert next(iter(loader))["skeleton"].shape == (2, 100, 3)


def test_deterministic_per_seed_and_epoch(dataset_root):
    a, b = BranchDataset(dataset_root, "train", seed=3), BranchDataset(dataset_root, "train", seed=3)
    a.set_epoch(5)
    b.set_epoch(5)
    for i in range(len(a)):
        x, y = a[i], b[i]
        for key in ("partial", "complete", "skeleton", "skeleton_radii", "center", "scale", "view"):
            assert torch.equal(x[key], y[key]), key
    # reading the same item twice gives the same result (no hidden state)
    assert torch.equal(a[1]["partial"], a[1]["partial"])


def test_view_changes_across_epochs(dataset_root):
    ds = BranchDataset(dataset_root, "train", seed=0, augment=False)
    views = []
    for epoch in range(12):
        ds.set_epoch(epoch)
        views.append([int(ds[i]["view"]) for i in range(len(ds))])
    views = np.array(views)
    assert set(views.ravel()) == {0, 1}
    for i in range(len(ds)):
        assert len(set(views[:, i])) == 2  # each sample sees both views over 12 epochs
    other = BranchDataset(dataset_root, "train", seed=1, augment=False)
    other_views = []
    for epoch in range(12):
        other.set_epoch(epoch)
        other_views.append([int(other[i]["view"]) for i in range(len(other))])
    assert other_views != views.tolist()  # another seed, another sequence


def _metres(item, key):
    if key == "skeleton_radii":
        return item[key].double() * item["scale"].double()
    return item[key].double() * item["scale"].double() + item["center"].double()


def test_normalisation_inverts_to_metres(dataset_root):
    ds = BranchDataset(dataset_root, "train", augment=False)
    layout = read_layout(dataset_root)
    for epoch in range(4):
        ds.set_epoch(epoch)
        item = ds[1]
        sid, view = item["sample_id"], int(item["view"])
        complete = read_points(layout.complete_path("train", sid))
        np.testing.assert_allclose(_metres(item, "complete").numpy(), complete, atol=1e-5)
        with np.load(layout.skeleton_path("train", sid)) as npz:
            np.testing.assert_allclose(_metres(item, "skeleton").numpy(), npz["centers"], atol=1e-5)
            np.testing.assert_allclose(_metres(item, "skeleton_radii").numpy(), npz["radii"], atol=1e-6)
        partial = read_points(layout.partial_path("train", sid, view))
        back = _metres(item, "partial").numpy()
        # every resampled point is a point of the view (nearest distance ~0)
        d = np.sqrt(((back[:, None, :] - partial[None, :, :]) ** 2).sum(-1)).min(axis=1)
        assert d.max() < 1e-5


def test_more_and_fewer_than_2048_points(dataset_root):
    ds = BranchDataset(dataset_root, "train", augment=False)
    layout = read_layout(dataset_root)
    seen = set()
    for epoch in range(12):
        ds.set_epoch(epoch)
        item = ds[0]
        view = int(item["view"])
        seen.add(view)
        partial = read_points(layout.partial_path("train", item["sample_id"], view))
        back = _metres(item, "partial").numpy()
        d = np.sqrt(((back[:, None, :] - partial[None, :, :]) ** 2).sum(-1))
        nearest = d.argmin(axis=1)
        assert d.min(axis=1).max() < 1e-5
        counts = np.bincount(nearest, minlength=len(partial))
        if len(partial) >= 2048:  # a subset without replacement
            assert counts.max() == 1 and counts.sum() == 2048
        else:  # every point at least once, the rest repeats; no zero padding
            assert len(partial) == 100
            assert counts.min() >= 1 and counts.sum() == 2048
            assert not np.any(np.all(np.abs(back) < 1e-9, axis=1))
    assert seen == {0, 1}


def test_resample_indices_rules():
    rng = np.random.default_rng(0)
    idx = resample_indices(5000, 2048, rng)
    assert idx.shape == (2048,) and len(set(idx.tolist())) == 2048
    idx = resample_indices(3, 2048, rng)
    assert idx.shape == (2048,) and set(idx.tolist()) == {0, 1, 2}
    assert resample_indices(1, 4, rng).tolist() == [0, 0, 0, 0]
    with pytest.raises(ValueError):
        resample_indices(0, 4, rng)


def test_mirror_is_shared_and_never_flips_z(dataset_root):
    plain = BranchDataset(dataset_root, "train", augment=False)
    aug = BranchDataset(dataset_root, "train", augment=True)
    signs_seen = set()
    for epoch in range(16):
        plain.set_epoch(epoch)
        aug.set_epoch(epoch)
        for i in range(len(plain)):
            p, a = plain[i], aug[i]
            assert int(p["view"]) == int(a["view"])  # same view and subset, only the mirror differs
            pm, am = _metres(p, "partial"), _metres(a, "partial")
            sign = torch.sign((am * pm).sum(0))  # per-axis sign of the mirror
            assert sign[2] == 1
            signs_seen.add(tuple(sign.tolist()))
            for key in ("partial", "complete", "skeleton"):
                np.testing.assert_allclose(_metres(a, key).numpy(), (_metres(p, key) * sign).numpy(), atol=1e-5)
            np.testing.assert_allclose(a["skeleton_radii"].numpy() * a["scale"].item(),
                                       p["skeleton_radii"].numpy() * p["scale"].item(), atol=1e-6)
    assert signs_seen == {(1.0, 1.0, 1.0), (-1.0, 1.0, 1.0), (1.0, -1.0, 1.0), (-1.0, -1.0, 1.0)}


def test_rotation_about_z_is_one_turn_shared_by_partial_complete_and_skeleton(dataset_root):
    mirrored = BranchDataset(dataset_root, "train", augment=True)
    turned = BranchDataset(dataset_root, "train", augment=True, rotate_about_z=True)
    angles = []
    for epoch in range(4):
        mirrored.set_epoch(epoch)
        turned.set_epoch(epoch)
        for i in range(len(mirrored)):
            m, t = mirrored[i], turned[i]
            assert int(m["view"]) == int(t["view"])  # the same view, subset and mirror, then turned
            mp, tp = _metres(m, "partial").numpy(), _metres(t, "partial").numpy()
            np.testing.assert_allclose(tp[:, 2], mp[:, 2], atol=1e-5)  # z is up: never turned
            # The turn that takes the mirrored partial's x, y to the turned one's, least squares.
            (c, s), *_ = np.linalg.lstsq(np.column_stack([mp[:, 0], -mp[:, 1]]), tp[:, 0], rcond=None)
            assert math.hypot(c, s) == pytest.approx(1.0, abs=1e-4)
            turn = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
            for key in ("partial", "complete", "skeleton"):
                np.testing.assert_allclose(_metres(t, key).numpy(), _metres(m, key).numpy() @ turn.T, atol=2e-5)
            np.testing.assert_allclose(_metres(t, "skeleton_radii").numpy(), _metres(m, "skeleton_radii").numpy(),
                                       atol=1e-6)
            angles.append(math.degrees(math.atan2(s, c)) % 360.0)
    assert np.ptp(angles) > 90.0  # turns differ between items and epochs
    assert not BranchDataset(dataset_root, "val", rotate_about_z=True).augment  # validation is never turned


def test_augmentation_defaults_to_train_only(dataset_root):
    assert BranchDataset(dataset_root, "train").augment
    val = BranchDataset(dataset_root, "val")
    assert not val.augment and len(val) == 2
    assert BranchDataset(dataset_root, "test").sample_ids == []
    with pytest.raises(ValueError):
        BranchDataset(dataset_root, "training")


def _view_indices(item, partial):
    """The indices into the view's points (N, 3) of an item's resampled partial, each once."""
    back = _metres(item, "partial").numpy()
    d = np.sqrt(((back[:, None, :] - partial[None, :, :]) ** 2).sum(-1))
    assert d.min(axis=1).max() < 1e-5  # every input point is a point of the view
    return np.unique(d.argmin(axis=1))


def test_thinning_keeps_one_point_per_voxel_of_the_view(dataset_root):
    voxel_m = 0.006
    thinned = BranchDataset(dataset_root, "train", augment=True, mirror_prob=0.0, thin_fraction=1.0,
                            thin_voxel_m=(voxel_m, voxel_m))
    plain = BranchDataset(dataset_root, "train", augment=True, mirror_prob=0.0)
    layout = read_layout(dataset_root)
    for epoch in range(3):
        thinned.set_epoch(epoch)
        plain.set_epoch(epoch)
        for i in range(len(thinned)):
            item, reference = thinned[i], plain[i]
            assert int(item["view"]) == int(reference["view"])
            partial = read_points(layout.partial_path("train", item["sample_id"], int(item["view"])))
            kept = _view_indices(item, partial)
            voxel = np.floor((partial - partial.min(axis=0)) / voxel_m).astype(int)
            occupied = {tuple(v) for v in voxel}
            assert len(kept) == len(occupied) < len(partial)  # one point from each occupied voxel
            assert {tuple(v) for v in voxel[kept]} == occupied
            assert item["partial"].shape == (2048, 3)  # resampled with repeats, as the runtime does
            for key in ("complete", "skeleton", "skeleton_radii"):  # the targets are the branch's, unthinned
                np.testing.assert_allclose(_metres(item, key).numpy(), _metres(reference, key).numpy(), atol=2e-5)


def test_thinning_a_share_of_items_leaves_the_others_as_they_were(dataset_root):
    share = BranchDataset(dataset_root, "train", augment=True, thin_fraction=0.5)
    plain = BranchDataset(dataset_root, "train", augment=True)
    thinned_count = 0
    for epoch in range(12):
        share.set_epoch(epoch)
        plain.set_epoch(epoch)
        for i in range(len(share)):
            a, b = share[i], plain[i]
            if torch.equal(a["partial"], b["partial"]):
                assert torch.equal(a["complete"], b["complete"]) and torch.equal(a["center"], b["center"])
            else:
                thinned_count += 1
                assert len(torch.unique(a["partial"], dim=0)) < len(torch.unique(b["partial"], dim=0))
    assert 4 <= thinned_count <= 20  # about half of 24
    never = BranchDataset(dataset_root, "val", thin_fraction=1.0)
    assert torch.equal(never[0]["partial"], BranchDataset(dataset_root, "val")[0]["partial"])
    with pytest.raises(ValueError, match="thin_voxel_m"):
        BranchDataset(dataset_root, "train", thin_fraction=0.5, thin_voxel_m=(0.01, 0.004))


def test_with_scan_an_item_carries_its_views_own_points_augmented_and_normalised_as_the_partial(dataset_root):
    from real2sim.sampling import SCAN_PADDING

    layout = read_layout(dataset_root)
    plain = BranchDataset(dataset_root, "train", augment=True, rotate_about_z=True)
    scanned = BranchDataset(dataset_root, "train", augment=True, rotate_about_z=True, with_scan=True)
    for epoch in range(4):
        plain.set_epoch(epoch)
        scanned.set_epoch(epoch)
        for i in range(len(scanned)):
            item, reference = scanned[i], plain[i]
            assert "scan" not in reference
            for key in ("partial", "complete", "skeleton", "center", "scale"):  # the scan changes no other draw
                assert torch.equal(item[key], reference[key]), key
            view = read_points(layout.partial_path("train", item["sample_id"], int(item["view"])))
            scan, partial = item["scan"].double(), item["partial"].double()
            assert scan.shape == (len(view), 3)  # every point of the view (fewer than MAX_SCAN_POINTS)
            # The same mirror, turn and normalisation: every input point is a scan point, once each.
            assert torch.cdist(partial, scan).min(dim=1).values.max() < 1e-5
            assert len(torch.unique(scan, dim=0)) == len(view)
    thinned = BranchDataset(dataset_root, "train", augment=True, with_scan=True, thin_fraction=1.0,
                            thin_voxel_m=(0.006, 0.006))[0]
    assert len(thinned["scan"]) == len(torch.unique(thinned["partial"], dim=0))  # the thinned view, not the source
    batch = collate([scanned[0], scanned[1]])
    lengths = [len(scanned[0]["scan"]), len(scanned[1]["scan"])]
    assert batch["scan"].shape == (2, max(lengths), 3)
    short = int(np.argmin(lengths))
    assert torch.all(batch["scan"][short, min(lengths):] == SCAN_PADDING)  # weighs 0 in every circle
