"""Cutting a whole-tree scan into branch scans by its QSM (real2sim.branch_scans)."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from real2sim.branch_scans import (UNLABELLED, BranchScanConfig, axis_labels, cut_branch_scans, iter_axis_labels,
                                   main)
from real2sim.build_plan import plan_tree
from real2sim.io_points import read_points
from real2sim.polyline import interpolate_at_arc, nearest_on_polyline
from real2sim.qsm_native import write_native_csv
from real2sim.skeleton import Axis, SkeletalSpheres

TRUNK_RADIUS_M = 0.05


def _tree() -> SkeletalSpheres:
    """A trunk, two primary branches (one forked by a sub-branch) and a thin one, metres."""
    z = np.linspace(0.0, 2.0, 9)
    trunk = Axis(0, -1, 0, np.column_stack([np.zeros(9), np.zeros(9), z]), np.full(9, TRUNK_RADIUS_M))
    east = Axis(1, 0, 1, np.array([[0.04, 0, 0.8], [0.3, 0, 0.9], [0.6, 0, 1.0], [0.9, 0, 1.1]]), np.full(4, 0.012))
    west = Axis(2, 0, 1, np.array([[-0.04, 0, 1.4], [-0.4, 0, 1.5], [-0.8, 0, 1.6]]), np.full(3, 0.009))
    fork = Axis(3, 1, 2, np.array([[0.6, 0.01, 1.0], [0.6, 0.3, 1.2], [0.6, 0.5, 1.3]]), np.full(3, 0.005))
    sprig = Axis(4, 0, 1, np.array([[0.0, 0.045, 1.8], [0.0, 0.1, 1.8]]), np.full(2, 0.003))
    return SkeletalSpheres("tree_x", {0: trunk, 1: east, 3: fork, 2: west, 4: sprig})


def _surface_points(tree: SkeletalSpheres, per_metre: int, noise_m: float, seed: int = 0):
    """Points on each axis's tube (the plan's polyline and radii) with range noise, and their axis ids."""
    rng = np.random.default_rng(seed)
    points, owners = [], []
    for axis_id, plan in plan_tree(tree, BranchScanConfig().build).items():
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(plan.points_m, axis=0), axis=1))])
        count = int(per_metre * arc[-1])
        at = rng.uniform(0, arc[-1], count)
        centre = interpolate_at_arc(plan.points_m, plan.points_m, at)
        tangent = interpolate_at_arc(plan.points_m, np.gradient(plan.points_m, arc, axis=0), at)
        tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
        side = np.cross(tangent, rng.normal(size=(count, 3)))
        side /= np.linalg.norm(side, axis=1, keepdims=True)
        radius = interpolate_at_arc(plan.points_m, plan.radii_m, at) + rng.normal(0, noise_m, count)
        points.append(centre + radius[:, None] * side)
        owners.append(np.full(count, axis_id))
    return np.concatenate(points), np.concatenate(owners)


def _brute_force_labels(points, plans, max_surface_distance_m):
    """Every point against every axis, no bounds and no chunks."""
    surface = []
    for plan in plans.values():
        _, arc, distance = nearest_on_polyline(plan.points_m, points)
        surface.append(np.abs(distance - interpolate_at_arc(plan.points_m, plan.radii_m, arc)))
    surface = np.stack(surface)
    labels = np.array(list(plans))[surface.argmin(axis=0)]
    return np.where(surface.min(axis=0) > max_surface_distance_m, UNLABELLED, labels)


def test_axis_labels_match_brute_force_and_give_each_surface_its_axis():
    tree = _tree()
    plans = plan_tree(tree, BranchScanConfig().build)
    points, owners = _surface_points(tree, 4000, 0.001)
    stray = np.random.default_rng(1).uniform([-1, -1, 2.3], [1, 1, 3.0], (200, 3))  # above the crown
    steps = []
    labels = axis_labels(np.vstack([points, stray]), plans, 0.05, chunk=500, on_axis=lambda: steps.append(1))
    assert len(steps) == len(plans)
    np.testing.assert_array_equal(labels, _brute_force_labels(np.vstack([points, stray]), plans, 0.05))
    stepped = list(iter_axis_labels(np.vstack([points, stray]), plans, 0.05))
    assert len(stepped) == len(plans)
    np.testing.assert_array_equal(stepped[-1], labels)
    assert np.all(labels[len(points):] == UNLABELLED)
    # Away from the junctions, where two surfaces meet, every point is its own axis's.
    junctions = np.array([plan.points_m[0] for plan in plans.values() if plan.parent_axis_id >= 0])
    clear = np.linalg.norm(points[:, None] - junctions[None], axis=2).min(axis=1) > 0.08
    assert clear.mean() > 0.8
    np.testing.assert_array_equal(labels[:len(points)][clear], owners[clear])
    # The trunk, alone in the first yield: a branch's points beyond its reach are not labelled yet.
    assert set(np.unique(stepped[0])) == {list(plans)[0], UNLABELLED}
    beyond_the_trunk = np.linalg.norm(points[:, :2], axis=1) > TRUNK_RADIUS_M + 0.05
    assert beyond_the_trunk.mean() > 0.3
    assert np.all(stepped[0][:len(points)][beyond_the_trunk] == UNLABELLED)


def test_each_primary_branch_keeps_its_sub_branches_and_its_junction_patch():
    tree = _tree()
    points, owners = _surface_points(tree, 4000, 0.0005)
    branches, labels = cut_branch_scans(points, tree)
    assert [b.branch_id for b in branches] == [1, 2, 4]
    plans = plan_tree(tree, BranchScanConfig().build)
    for branch in branches:
        world = branch.points_local_m.astype(np.float64) + branch.junction_m
        np.testing.assert_allclose(branch.junction_m, plans[branch.branch_id].junction_m)
        assert branch.crop_radius_m == pytest.approx(2 * TRUNK_RADIUS_M)
        members = {1: {1, 3}, 2: {2}, 4: {4}}[branch.branch_id]
        on_trunk = labels == 0
        near = np.linalg.norm(points - branch.junction_m, axis=1) < branch.crop_radius_m
        expected = np.isin(labels, list(members)) | (on_trunk & near)
        assert len(world) == expected.sum()
        np.testing.assert_allclose(np.sort(world, axis=0), np.sort(points[expected], axis=0), atol=1e-5)
        assert np.bincount(branch.axis_ids + 1).tolist() == np.bincount(labels[expected] + 1).tolist()
    # The fork's points go with the east branch, not the west.
    east = next(b for b in branches if b.branch_id == 1)
    fork_tip = np.sum((owners == 3) & (points[:, 1] > 0.2))
    assert (east.points_local_m[:, 1] + east.junction_m[1] > 0.2).sum() >= 0.9 * fork_tip > 0


def test_a_scan_in_another_frame_is_refused_with_its_name():
    tree = _tree()
    points, _ = _surface_points(tree, 500, 0.001)
    with pytest.raises(ValueError, match=r"shifted\.xyz: 0% of its .* same frame and units"):
        cut_branch_scans(points + [100.0, 0.0, 0.0], tree, source="shifted.xyz")
    with pytest.raises(ValueError, match="same frame and units"):
        cut_branch_scans(points * 1000.0, tree)  # millimetres against a QSM in metres


def test_the_cli_writes_branch_scans_that_the_trait_reader_measures(tmp_path, capsys):
    from real2sim.io_points import write_xyz
    from real2sim.traits import main as traits_main

    tree = _tree()
    points, _ = _surface_points(tree, 30000, 0.0003)
    write_xyz(tmp_path / "scan.xyz", points)
    write_native_csv(tmp_path / "qsm.csv", [tree])
    out = tmp_path / "branches"
    assert main([str(tmp_path / "scan.xyz"), "--qsm", str(tmp_path / "qsm.csv"), "--out", str(out),
                 "--tree-id", "row3_t7", "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "skipped branch 4" not in printed and "3 branch scans of 3 primary branches" in printed
    record = json.loads((out / "branch_scans.json").read_text())
    assert [b["file"] for b in record["branches"]] == ["row3_t7_b001.pcd", "row3_t7_b002.pcd", "row3_t7_b004.pcd"]
    assert record["labelled_points"] == len(points)
    east = read_points(out / "row3_t7_b001.pcd")
    assert len(east) == record["branches"][0]["points"]
    np.testing.assert_allclose(record["branches"][0]["origin_m"], [0.0, 0.0, 0.8], atol=1e-9)
    with (out / "qsm_traits.csv").open() as f:
        qsm = {row["branch_id"]: row for row in csv.DictReader(f)}
    assert float(qsm["1"]["diameter_mm"]) == pytest.approx(24.0, abs=0.01)
    assert float(qsm["2"]["diameter_mm"]) == pytest.approx(18.0, abs=0.01)
    # The trait reader, shifting each scan by its origin, reads the QSM's diameters off the cut scans.
    scans = [str(out / "row3_t7_b001.pcd"), str(out / "row3_t7_b002.pcd")]
    assert traits_main([*scans, "--tree-json", str(out / "branch_scans.json"), "--trunk-spheres",
                        str(tmp_path / "qsm.csv"), "--out", str(tmp_path / "traits.csv")]) == 0
    with (tmp_path / "traits.csv").open() as f:
        read = {row["branch_id"]: float(row["diameter_mm"]) for row in csv.DictReader(f)}
    assert read["1"] == pytest.approx(24.0, abs=1.0) and read["2"] == pytest.approx(18.0, abs=1.0)


def test_the_cli_names_a_bad_file(tmp_path, capsys):
    (tmp_path / "qsm.csv").write_text("not a qsm\n")
    (tmp_path / "scan.xyz").write_text("0 0 0\n")
    assert main([str(tmp_path / "scan.xyz"), "--qsm", str(tmp_path / "qsm.csv"), "--out", str(tmp_path / "o")]) == 1
    assert "qsm.csv" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@pytest.mark.realdata
def test_the_coffee_tree_scan_is_cut_by_its_treeqsm(realdata):
    from real2sim.qsm import read_qsm

    folder = realdata / "rtwig_coffeetree"
    (tree,) = read_qsm(folder / "QSM.csv")
    points = read_points(folder / "cloud.txt")
    branches, labels = cut_branch_scans(points, tree, source="cloud.txt")
    assert len(branches) == 18 and np.mean(labels != UNLABELLED) > 0.99
    counts = {b.branch_id: len(b.points_local_m) for b in branches}
    # TreeQSM fitted its cylinders to this scan, so its largest limbs hold most of the crown's points.
    assert counts[56] > 4000 and sum(c >= BranchScanConfig().min_points for c in counts.values()) == 16
    assert np.abs(np.concatenate([b.points_local_m for b in branches])).max() < 3.0
