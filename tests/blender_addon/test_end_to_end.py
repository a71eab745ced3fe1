"""The whole loop through the add-on's operators on the embedded default tree, in module mode (DESIGN 7).

Build a tree, add stations (one moved, as a user would), scan, export a small dataset, complete
with a tiny random-weight ONNX model, compute traits, apply pruning, render the pruning map;
each step's objects, attributes and values are checked against the library it is a thin layer over.
"""

from __future__ import annotations

import csv
import json
import os
import shutil

import numpy as np
import pytest

from addon_helpers import clean_scene

pytestmark = pytest.mark.blender
bpy = pytest.importorskip("bpy")
SCAN_STEP_DEG = 0.05  # coarse enough for seconds, fine enough for the trait slices of the big branches
DATASET_STEP_DEG = 0.5


def select(objects) -> None:
    from blender_addon.selection import select_only

    select_only(bpy.context, objects)


@pytest.fixture(scope="module")
def loop(addon, tmp_path_factory):
    """Build, stations, scan: the scene every test of this module reads (and the later steps extend)."""
    from real2sim.orchard_generator import generate_tree

    clean_scene()
    settings = bpy.context.scene.real2sim
    assert bpy.ops.real2sim.build_tree() == {"FINISHED"}
    tree = bpy.data.objects["tree_000_tree"]
    select([tree])
    assert bpy.ops.real2sim.add_stations() == {"FINISHED"}
    stations = sorted((o for o in bpy.data.objects if o.get("real2sim_kind") == "station"), key=lambda o: o.name)
    placed = [np.array(s.location) for s in stations]
    stations[1].location.x += 0.5  # the user moves a station in the viewport
    settings.scanner_angular_step_deg = SCAN_STEP_DEG
    select([tree])
    assert bpy.ops.real2sim.scan() == {"FINISHED"}
    yield {"tree": tree, "spheres": generate_tree("tree_000", 0).qsm_spheres, "stations": stations,
           "placed": placed, "tmp": tmp_path_factory.mktemp("loop")}
    clean_scene()


def branch_clouds():
    return sorted((o for o in bpy.data.objects if o.get("real2sim_kind") == "branch_scan"), key=lambda o: o.name)


def biggest_branches(count: int):
    return sorted(branch_clouds(), key=lambda o: -len(o.data.vertices))[:count]


def test_build_makes_the_tree_of_the_generator_with_builder_defaults(loop):
    from headless.tree_objects import face_branch_ids, tree_structure
    from blender_addon.properties import config_from
    from real2sim.config import BuildConfig

    tree, spheres = loop["tree"], loop["spheres"]
    assert config_from(bpy.context.scene.real2sim, BuildConfig, "build_") == BuildConfig()
    assert set(np.unique(face_branch_ids(tree))) == set(spheres.axes)
    structure = tree_structure(tree)
    assert structure["trunk_id"] == spheres.trunk.axis_id
    assert set(structure["junctions_m"]) == {a.axis_id for a in spheres.primary_branches}
    np.testing.assert_allclose(structure["trunk_centers_m"][0], spheres.trunk.centers_m[0], atol=1e-6)
    low, high = spheres.bounds_m()
    matrix = np.array(tree.matrix_world)
    corners = np.array([list(c) for c in tree.bound_box]) @ matrix[:3, :3].T + matrix[:3, 3]
    assert np.all(corners.min(axis=0) > low - 0.1) and np.all(corners.max(axis=0) < high + 0.1)
    assert tree.data.attributes["real2sim_color"].domain == "FACE"


def test_stations_ring_the_trunk_at_the_orchard_row_distance(loop):
    from headless.scan_stations import default_ring

    count, distance, height = default_ring()
    base = loop["spheres"].trunk.centers_m[0]
    assert len(loop["stations"]) == count
    for position in loop["placed"]:
        assert np.hypot(*(position - base)[:2]) == pytest.approx(distance, abs=1e-5)
        assert position[2] - base[2] == pytest.approx(height, abs=1e-5)


def test_scan_gives_labelled_point_clouds_per_branch_on_the_tree_surface(loop):
    from scipy.spatial import cKDTree

    from headless.point_cloud_objects import point_attribute, points_world
    from headless.tree_objects import mesh_world_triangles, tree_structure
    from real2sim.dataset import sample_id
    from real2sim.display_colors import branch_colors

    tree = loop["tree"]
    structure = tree_structure(tree)
    clouds = branch_clouds()
    trunk = bpy.data.objects["tree_000_trunk_scan"]
    assert len(clouds) >= 10
    vertices, _ = mesh_world_triangles(tree)
    surface = cKDTree(vertices)
    stations_seen = set()
    for obj in [*clouds, trunk]:
        n = len(obj.data.vertices)
        branch = point_attribute(obj, "branch_id")
        station = point_attribute(obj, "station_id")
        ghost = point_attribute(obj, "ghost")
        assert len(branch) == len(station) == len(ghost) == n
        primary = int(obj["real2sim_branch_id"])
        assert {structure["primary_of"][int(b)] for b in np.unique(branch)} == {primary}
        if obj is not trunk:
            assert obj.name == sample_id("tree_000", primary)
            np.testing.assert_allclose(obj["real2sim_junction_m"], structure["junctions_m"][primary], atol=1e-9)
        stations_seen |= set(np.unique(station).tolist())
        distance, _ = surface.query(points_world(obj)[~ghost])
        assert np.percentile(distance, 95) < 0.02, obj.name  # ring vertices are <= 7 mm apart, noise 1.5 mm
        colors = np.empty(n * 4, dtype=np.float32)
        obj.data.attributes["real2sim_color"].data.foreach_get("color", colors)
        np.testing.assert_allclose(colors.reshape(-1, 4), branch_colors(branch, structure["trunk_id"]), atol=1e-6)
        modifier = obj.modifiers["Real2Sim points"]
        assert any(node.bl_idname == "GeometryNodeMeshToPoints" for node in modifier.node_group.nodes)
    assert stations_seen == {0, 1}


def test_scan_uses_the_moved_station(loop):
    from headless.point_cloud_objects import point_attribute, points_world

    trunk = bpy.data.objects["tree_000_trunk_scan"]
    points, station = points_world(trunk), point_attribute(trunk, "station_id")
    centres = loop["spheres"].trunk.centers_m
    seen = points[station == 1]
    # A station sees the half of the trunk that faces it: the mean offset of its returns from the
    # trunk axis (at their heights) points to where it stands, the moved position, not the placed one.
    axis = np.column_stack([np.interp(seen[:, 2], centres[:, 2], centres[:, i]) for i in (0, 1)])
    offset = (seen[:, :2] - axis).mean(axis=0)
    azimuth = lambda p: np.degrees(np.arctan2(*(p[:2] - centres[0, :2])[::-1]))  # noqa: E731
    seen_azimuth = np.degrees(np.arctan2(offset[1], offset[0]))
    moved, placed = azimuth(np.array(loop["stations"][1].location)), azimuth(loop["placed"][1])
    assert abs(moved - placed) > 10
    assert abs(seen_azimuth - moved) < abs(seen_azimuth - placed)


def test_cut_branches_by_qsm_labels_a_whole_tree_scan_as_the_scan_does(loop):
    from mathutils import Matrix
    from scipy.spatial import cKDTree

    from blender_addon.operators_traits import branch_inputs
    from headless.point_cloud_objects import point_attribute, point_cloud_object, points_world
    from headless.tree_objects import tree_structure
    from real2sim.traits import measure_branch

    tree, scene = loop["tree"], bpy.context.scene
    simulated = {int(o["real2sim_branch_id"]): o for o in branch_clouds()}
    trunk_scan = bpy.data.objects["tree_000_trunk_scan"]
    before_mm = {b: measure_branch(**branch_inputs(o, scene)).diameter_mm for b, o in simulated.items()}
    stray = np.random.default_rng(2).uniform([-2, -2, 4.5], [2, 2, 6.0], (500, 3))  # birds, not tree
    whole = np.concatenate([*(points_world(o) for o in simulated.values()), points_world(trunk_scan), stray])
    scan = point_cloud_object("whole_scan", whole, scene.collection)
    scan["real2sim_kind"] = "imported"
    bpy.context.view_layer.update()  # a new object's world matrix is set at the next update
    # The user moved the tree and its scan together after building it: the cut follows the tree object.
    moved, unmoved = Matrix.Translation((5.0, -3.0, 0.2)) @ Matrix.Rotation(0.5, 4, "Z"), tree.matrix_world.copy()
    tree.matrix_world, scan.matrix_world = moved @ unmoved, moved @ scan.matrix_world
    bpy.context.view_layer.update()
    to_moved = np.array(moved)
    try:
        select([scan, tree])
        assert bpy.ops.real2sim.cut_branches() == {"FINISHED"}
        made = list(bpy.data.collections["Cut tree_000"].objects)
        cut = {int(o["real2sim_branch_id"]): o for o in made if o.get("real2sim_kind") == "branch_scan"}
        assert set(bpy.context.selected_objects) == set(cut.values())
        assert set(cut) == {b for b, o in simulated.items() if len(o.data.vertices) >= 64}
        junctions = tree_structure(tree)["junctions_m"]
        for branch, obj in cut.items():
            assert obj["real2sim_tree_object"] == tree.name and obj["real2sim_tree_id"] == "tree_000"
            np.testing.assert_allclose(obj["real2sim_junction_m"], junctions[branch], atol=0.01)
            points = points_world(obj)
            labels = point_attribute(obj, "branch_id")
            # The branch's own returns, as the simulation labelled them, are in its cut cloud...
            own = points_world(simulated[branch]) @ to_moved[:3, :3].T + to_moved[:3, 3]
            gap, _ = cKDTree(points).query(own)
            assert np.mean(gap < 1e-4) > 0.95, obj.name
            # ...with the trunk's near the junction only, and no bird.
            on_trunk = labels == tree_structure(tree)["trunk_id"]
            reach = np.linalg.norm(points[on_trunk] - np.asarray(obj["real2sim_junction_m"]), axis=1)
            assert len(reach) == 0 or reach.max() < 0.5
            assert points[:, 2].max() < stray[:, 2].min() + to_moved[2, 3]
        # The cut clouds read the diameters the scan's own clouds read (the trunk, from the moved tree object).
        biggest = max(cut, key=lambda b: len(cut[b].data.vertices))
        after_mm = measure_branch(**branch_inputs(cut[biggest], scene)).diameter_mm
        assert after_mm == pytest.approx(before_mm[biggest], abs=1.0)
        assert bpy.data.objects.get("tree_000_trunk_scan.001") in made
    finally:
        tree.matrix_world = unmoved
        bpy.data.batch_remove([*bpy.data.collections["Cut tree_000"].objects, scan])
        bpy.data.collections.remove(bpy.data.collections["Cut tree_000"])
        bpy.context.view_layer.update()


def test_export_dataset_writes_a_dataset_that_passes_the_check(loop):
    from real2sim.dataset import check_dataset

    settings = bpy.context.scene.real2sim
    out = loop["tmp"] / "apple_branches"
    settings.dataset_out = str(out)
    settings.dataset_views = 1
    step = settings.scanner_angular_step_deg
    settings.scanner_angular_step_deg = DATASET_STEP_DEG
    select([loop["tree"]])
    try:
        assert bpy.ops.real2sim.export_dataset() == {"FINISHED"}
    finally:
        settings.scanner_angular_step_deg = step
    assert check_dataset(out) == []
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["parameters"]["dataset"]["views"] == 1
    assert manifest["parameters"]["dataset"]["profile"]["angular_step_deg"] == DATASET_STEP_DEG
    samples = [p for p in out.glob("*/partial/*/*") if p.is_dir()]
    assert samples and all(p.name.startswith("tree_000_b") for p in samples)


def test_complete_makes_completed_points_and_a_skeleton_curve_with_the_predicted_radii(loop, tiny_models):
    pytest.importorskip("onnxruntime")
    from blender_addon.operators_completion import SCAN_SPACING
    from blender_addon.operators_traits import branch_inputs, completed_skeletons, mirrored_completions
    from headless.point_cloud_objects import curve_points_world, points_world
    from onnx_export.runtime import MIRRORS, BranchCompleter, CompletionReading
    from real2sim.cloud_units import median_point_spacing_m
    from real2sim.polyline import arc_length_m, skeleton_order

    settings = bpy.context.scene.real2sim
    clouds = biggest_branches(2)
    settings.model_source, settings.model_path = "FILE", str(tiny_models["tiny"])
    select(clouds)
    assert bpy.ops.real2sim.complete() == {"FINISHED"}
    completer = BranchCompleter(tiny_models["tiny"])
    for obj in clouds:
        expected = completer.complete(points_world(obj))
        dense = bpy.data.objects[f"{obj.name}_completed"]
        curve = bpy.data.objects[f"{obj.name}_skeleton"]
        assert len(dense.data.vertices) == completer.dense_points
        np.testing.assert_allclose(points_world(dense), expected.dense, atol=1e-5)
        # the other mirrors' completions stay on the cloud, in its frame (CompletionReading's default: all four)
        kept = mirrored_completions(dense)
        assert len(kept) == len(MIRRORS) - 1
        for mirror, points in zip(MIRRORS[1:], kept):
            np.testing.assert_allclose(points, completer.complete(points_world(obj), mirror=mirror).dense, atol=1e-5)
        centers, radii = curve_points_world(curve)
        assert curve.data.splines[0].type == "POLY" and curve.data.bevel_depth == 1.0
        # ... and their skeletons on the curve, in its frame: the first is the curve itself.
        skeletons = completed_skeletons(dense)
        assert len(skeletons) == len(MIRRORS)
        np.testing.assert_allclose(skeletons[0][0], centers)
        np.testing.assert_allclose(skeletons[0][1], radii)
        assert curve["real2sim_radii_from_scan"] == completer.skeleton_radii_from_scan
        for mirror, (kept_centres, kept_radii, _) in zip(MIRRORS[1:], skeletons[1:]):
            mirrored = completer.complete(points_world(obj), mirror=mirror)
            np.testing.assert_allclose(kept_centres, mirrored.skeleton, atol=1e-5)
            np.testing.assert_allclose(kept_radii, mirrored.skeleton_radii, rtol=1e-6, atol=1e-9)
        # The predicted skeleton is a set: the curve orders it from the junction outward.
        junction = np.asarray(obj["real2sim_junction_m"], dtype=np.float64)
        order = skeleton_order(expected.skeleton, expected.skeleton_radii, junction)
        ordered, ordered_radii = expected.skeleton[order], expected.skeleton_radii[order]
        np.testing.assert_allclose(centers, ordered, atol=1e-5)
        np.testing.assert_allclose(radii, np.maximum(ordered_radii, 0), rtol=1e-5, atol=1e-7)
        assert np.linalg.norm(centers[0] - junction) <= np.linalg.norm(centers[-1] - junction)
        assert arc_length_m(centers)[-1] <= arc_length_m(expected.skeleton)[-1] + 1e-9
        assert dense["real2sim_branch_id"] == obj["real2sim_branch_id"]
        # the scan's point spacing, for Compute Traits to tell a completion of a sparse scan once the scan is gone
        assert dense[SCAN_SPACING] == pytest.approx(1000 * median_point_spacing_m(points_world(obj)), rel=1e-9)
        assert dense[SCAN_SPACING] <= CompletionReading().max_scan_spacing_mm
        # the predicted skeleton is measured along only when asked (at `small` it misleads: docs/traits.md)
        assert "skeleton_centres_m" not in branch_inputs(dense, bpy.context.scene)
        inputs = branch_inputs(dense, bpy.context.scene, predicted_skeleton=True)
        np.testing.assert_allclose(inputs["skeleton_centres_m"], ordered, atol=1e-5)
        np.testing.assert_allclose(inputs["junction_m"], obj["real2sim_junction_m"])


def test_scan_first_measures_the_scan_and_takes_from_the_completion_only_its_gaps(loop):
    from blender_addon.operators_completion import MIRRORED_DENSE
    from blender_addon.operators_traits import branch_inputs
    from headless.point_cloud_objects import point_cloud_object, points_world, write_point_vectors
    from onnx_export.runtime import MIRRORS, CompletionReading
    from real2sim.traits import TRAITS, TraitOptions, fill_unmeasured, measure_branch, scan_first

    completed = sorted((o for o in bpy.data.objects if o.get("real2sim_kind") == "completed"), key=lambda o: o.name)
    if not completed:
        pytest.skip("needs the completed clouds of the previous test")
    settings, scene = bpy.context.scene.real2sim, bpy.context.scene
    whole, gappy = completed[0], completed[1]
    scan = bpy.data.objects[whole["real2sim_source_object"]]
    # A scan too sparse to measure anything, with the same labels: everything comes from its completion.
    sparse = point_cloud_object("sparse_scan", points_world(scan)[:3], scene.collection)
    for key in ("real2sim_tree_id", "real2sim_tree_object", "real2sim_branch_id", "real2sim_junction_m"):
        sparse[key] = scan[key]
    gappy["real2sim_source_object"] = sparse.name
    try:
        assert settings.traits_scan_first  # the default
        settings.completion_diameter_from_skeleton = False  # the clouds' readings (the skeletons': a later test)
        # A tiny model's 512 points give no circles without its skeleton; along it they measure something.
        settings.traits_predicted_skeleton = True
        select(completed)
        assert bpy.ops.real2sim.compute_traits() == {"FINISHED"}
        rows = {row.object_name: row for row in settings.trait_rows}
        scan_traits = measure_branch(**branch_inputs(scan, scene), options=TraitOptions())
        assert not scan_traits.unmeasured()  # the biggest branch's scan measures all: its completion gives no gap
        own_whole = measure_branch(**branch_inputs(whole, scene, predicted_skeleton=True), options=TraitOptions())
        expected_whole = scan_first(scan_traits, lambda: own_whole, 0.0)  # one completion: the scan's angle stands
        assert rows[whole.name].notes == expected_whole.row()["notes"]
        for name in TRAITS:
            assert getattr(rows[whole.name], name) == pytest.approx(getattr(expected_whole, name), rel=1e-6)
        own = measure_branch(**branch_inputs(gappy, scene, predicted_skeleton=True), options=TraitOptions())
        expected = fill_unmeasured(measure_branch(**branch_inputs(sparse, scene), options=TraitOptions()), own)
        assert expected.filled_from and rows[gappy.name].notes == expected.row()["notes"]
        assert "from completion (scan: only 3 points" in rows[gappy.name].notes
        assert rows[gappy.name].measured.split(",") == [n for n in TRAITS if getattr(own, n) is not None]
        for name in rows[gappy.name].measured.split(","):
            assert getattr(rows[gappy.name], name) == pytest.approx(getattr(own, name), rel=1e-6)
        # Off: the completion's own traits, its diameter the scan's where it reads one of Scan diameter from (mm)
        # or more (0: never). A tiny model's completions read no diameter, so the completion is a stand-in: the
        # other branch's scan with its labels, whose source is the whole branch's scan.
        settings.traits_scan_first = False
        settings.traits_predicted_skeleton = False
        other = bpy.data.objects[gappy.name.removesuffix("_completed")]
        stand_in = point_cloud_object("stand_in_completed", points_world(other), scene.collection)
        for key in ("real2sim_tree_id", "real2sim_tree_object", "real2sim_branch_id", "real2sim_junction_m"):
            stand_in[key] = other[key]
        stand_in["real2sim_source_object"] = scan.name
        own_stand_in = measure_branch(**branch_inputs(other, scene), options=TraitOptions())
        assert own_stand_in.diameter_mm is not None and own_stand_in.diameter_mm != scan_traits.diameter_mm
        select([stand_in])
        for from_mm, diameter in ((0.0, own_stand_in.diameter_mm), (1e-6, scan_traits.diameter_mm),
                                  (own_stand_in.diameter_mm + 1.0, own_stand_in.diameter_mm)):
            settings.completion_scan_diameter_from_mm = from_mm
            assert bpy.ops.real2sim.compute_traits() == {"FINISHED"}
            row = settings.trait_rows[0]
            assert row.diameter_mm == pytest.approx(diameter, rel=1e-6)
            for name in row.measured.split(",")[1:]:  # the other traits stay the completion's
                assert getattr(row, name) == pytest.approx(getattr(own_stand_in, name), rel=1e-6)
            assert ("diameter_mm: from scan (completion:" in row.notes) == (diameter != own_stand_in.diameter_mm)
        # On again: the scan's traits; its crotch angle meaned with the completion's only where the completion is
        # read over all the mirrors (one completion's angle would make the mean worse).
        settings.traits_scan_first = True
        assert own_stand_in.crotch_angle_deg != pytest.approx(scan_traits.crotch_angle_deg, abs=0.1)
        assert bpy.ops.real2sim.compute_traits() == {"FINISHED"}
        assert settings.trait_rows[0].crotch_angle_deg == pytest.approx(scan_traits.crotch_angle_deg, rel=1e-6)
        for number in range(1, len(MIRRORS)):  # the mirrors' completions, stand-ins too: their median is its own
            write_point_vectors(stand_in, MIRRORED_DENSE.format(number), points_world(other))
        for weight in (CompletionReading().scan_first_angle_weight, 0.0, 1.0):
            settings.completion_scan_first_angle_weight = weight
            assert bpy.ops.real2sim.compute_traits() == {"FINISHED"}
            row = settings.trait_rows[0]
            expected = scan_first(scan_traits, lambda: own_stand_in, weight)
            assert row.crotch_angle_deg == pytest.approx(expected.crotch_angle_deg, rel=1e-6)
            assert row.diameter_mm == pytest.approx(scan_traits.diameter_mm, rel=1e-6)
            assert ("0.5 x scan (" in row.notes) == (weight == 0.5)
        settings.property_unset("completion_scan_first_angle_weight")
        bpy.data.objects.remove(stand_in)
        # With the scan deleted: the completion's own traits.
        settings.traits_scan_first = True
        settings.traits_predicted_skeleton = True
        bpy.data.objects.remove(sparse)
        select([gappy])
        assert bpy.ops.real2sim.compute_traits() == {"FINISHED"}
        assert settings.trait_rows[0].notes == own.row()["notes"]
    finally:
        gappy["real2sim_source_object"] = gappy.name.removesuffix("_completed")
        settings.property_unset("traits_scan_first")
        settings.property_unset("traits_predicted_skeleton")
        settings.property_unset("completion_scan_diameter_from_mm")
        settings.property_unset("completion_diameter_from_skeleton")
        settings.property_unset("completion_scan_first_angle_weight")
        if "sparse_scan" in bpy.data.objects:
            bpy.data.objects.remove(bpy.data.objects["sparse_scan"])


def test_predicted_skeleton_setting_measures_a_completion_along_its_skeleton_curve(loop):
    from blender_addon.operators_traits import branch_inputs, mirrored_completions
    from real2sim.traits import TRAITS, TraitOptions, measure_branch, median_traits

    completed = sorted((o for o in bpy.data.objects if o.get("real2sim_kind") == "completed"), key=lambda o: o.name)
    if not completed:
        pytest.skip("needs the completed clouds of the completion test")
    settings, scene = bpy.context.scene.real2sim, bpy.context.scene

    def measure(obj, predicted_skeleton):
        return measure_branch(**branch_inputs(obj, scene, predicted_skeleton), options=TraitOptions())

    # A tiny model's completion of the biggest branch is too sparse to measure at all; take one that measures.
    obj = next(o for o in completed if len(measure(o, True).unmeasured()) < len(TRAITS))
    along, estimated = measure(obj, True), measure(obj, False)
    assert along.method["skeleton"].startswith("given") and not estimated.method.get("skeleton", "").startswith("given")
    assert along.row() != estimated.row()
    # Without the curve, the cloud is read as the median over its own and its mirrors' completions.
    mirrors = [measure_branch(**{**branch_inputs(obj, scene), "points_m": points}, options=TraitOptions())
               for points in mirrored_completions(obj)]
    median = median_traits([estimated, *mirrors], "mirrored completions")
    assert len(mirrors) == 3 and median.row() != estimated.row()
    try:
        settings.traits_scan_first = False
        settings.completion_diameter_from_skeleton = False  # the clouds' readings (the skeletons': the next test)
        select([obj])
        for on, expected in ((True, along), (False, median)):
            settings.traits_predicted_skeleton = on
            assert bpy.ops.real2sim.compute_traits() == {"FINISHED"}
            row = settings.trait_rows[0]
            measured = [name for name in row.measured.split(",") if name]
            assert measured == [n for n in TRAITS if getattr(expected, n) is not None]
            for name in measured:
                assert getattr(row, name) == pytest.approx(getattr(expected, name), rel=1e-6)
    finally:
        settings.property_unset("traits_scan_first")
        settings.property_unset("traits_predicted_skeleton")
        settings.property_unset("completion_diameter_from_skeleton")


def test_a_completions_diameter_is_the_median_of_its_mirrors_skeletons_beyond_the_trunk(loop):
    from blender_addon.operators_completion import MIRRORED_SKELETON, RADII_FROM_SCAN, SCAN_SPACING
    from blender_addon.operators_traits import branch_inputs, completed_skeletons
    from headless.point_cloud_objects import skeleton_curve_object, write_skeleton_set
    from onnx_export.runtime import CompletionReading
    from real2sim.traits import TraitOptions, measure_branch, skeleton_diameter_mm, trunk_axis_from_centres

    completed = sorted((o for o in bpy.data.objects if o.get("real2sim_kind") == "completed"), key=lambda o: o.name)
    if not completed:
        pytest.skip("needs the completed clouds of the completion test")
    settings, scene = bpy.context.scene.real2sim, bpy.context.scene
    assert settings.completion_diameter_from_skeleton  # the default
    obj, kept = completed[0], completed[0]["real2sim_skeleton"]
    # A tiny model's skeleton is a knot 0.2-0.3 m from the trunk, so a stand-in: four skeletons running level
    # from the trunk's axis at the junction, 12 to 4 mm in radius, each mirror 10 % thicker than the last.
    inputs = branch_inputs(obj, scene)
    trunk = trunk_axis_from_centres(inputs["trunk_axis_m"], inputs["trunk_radii_m"])
    on_axis = trunk.centres_m[np.argmin(np.linalg.norm(trunk.centres_m - inputs["junction_m"], axis=1))]
    centres = on_axis + np.linspace(0.0, 0.3, 100)[:, None] * np.array([0.8, 0.6, 0.0])
    radii = [np.linspace(0.012, 0.004, 100) * 1.1 ** k for k in range(4)]
    # The model's reaches: the centres nearest the trunk fitted by the trained reach, the rest the head's estimates.
    reaches = [np.where(np.arange(100) < 25 + 2 * k, 1, 0) for k in range(4)]
    curve = skeleton_curve_object("stand_in_skeleton", centres, radii[0], scene.collection, reaches[0])
    curve[RADII_FROM_SCAN] = True  # as Complete Branches marks a model's that fits the scan's circles
    for number in range(1, 4):
        write_skeleton_set(curve, MIRRORED_SKELETON.format(number), centres, radii[number], reaches[number])
    obj["real2sim_skeleton"] = curve.name
    window = CompletionReading().skeleton_diameter_window_m
    expected = [skeleton_diameter_mm(centres, r, trunk, window, reach) for r, reach in zip(radii, reaches)]
    assert all(d is not None for d in expected) and len(set(expected)) == 4
    every_radius = [skeleton_diameter_mm(centres, r, trunk, window) for r in radii]
    assert np.median(expected) > 1.05 * np.median(every_radius)  # only the fitted radii count
    try:
        kept_skeletons = completed_skeletons(obj)
        assert len(kept_skeletons) == 4
        for (*_, kept_reach), reach in zip(kept_skeletons, reaches):
            np.testing.assert_array_equal(kept_reach, reach)
        settings.traits_scan_first = False
        settings.completion_scan_diameter_from_mm = 1e-6  # the scan's rule mends the cloud's diameter only
        select([obj])
        assert bpy.ops.real2sim.compute_traits() == {"FINISHED"}
        row = settings.trait_rows[0]
        assert row.diameter_mm == pytest.approx(float(np.median(expected)), rel=1e-5)
        assert "median of 4 mirrored completions" in row.notes and "from scan" not in row.notes
        # Scan first: the same diameter, every other trait the scan's where it measures one.
        settings.traits_scan_first = True
        scan_traits = measure_branch(**branch_inputs(bpy.data.objects[obj["real2sim_source_object"]], scene),
                                     options=TraitOptions())
        assert bpy.ops.real2sim.compute_traits() == {"FINISHED"}
        first = settings.trait_rows[0]
        assert first.diameter_mm == pytest.approx(float(np.median(expected)), rel=1e-5)
        assert "diameter_mm: from completion: 2 x the median skeleton radius" in first.notes
        assert scan_traits.crotch_angle_deg is not None  # the biggest branch's scan measures all (an earlier test)
        assert first.crotch_angle_deg == pytest.approx(scan_traits.crotch_angle_deg, rel=1e-6)
        # A completion of a scan too sparse (as Complete Branches recorded it) gives no diameter: scan first
        # takes the scan's; the completion alone has none, and says why.
        spacing_mm = obj[SCAN_SPACING]
        obj[SCAN_SPACING] = 2 * settings.completion_max_scan_spacing_mm
        assert bpy.ops.real2sim.compute_traits() == {"FINISHED"}
        assert settings.trait_rows[0].diameter_mm == pytest.approx(scan_traits.diameter_mm, rel=1e-6)
        settings.traits_scan_first = False
        assert bpy.ops.real2sim.compute_traits() == {"FINISHED"}
        assert "diameter_mm" not in settings.trait_rows[0].measured.split(",")
        assert "mm apart (median), farther than the" in settings.trait_rows[0].notes
        obj[SCAN_SPACING] = spacing_mm
        cloud_notes = None
        for flag, on in ((True, False), (False, True)):  # the setting off, or radii not the scan's: the cloud's
            curve[RADII_FROM_SCAN], settings.completion_diameter_from_skeleton = flag, on
            assert bpy.ops.real2sim.compute_traits() == {"FINISHED"}
            assert "skeleton radius" not in settings.trait_rows[0].notes
            assert cloud_notes in (None, settings.trait_rows[0].notes)
            cloud_notes = settings.trait_rows[0].notes
    finally:
        obj["real2sim_skeleton"] = kept
        bpy.data.objects.remove(curve)
        for name in ("traits_scan_first", "completion_scan_diameter_from_mm", "completion_diameter_from_skeleton"):
            settings.property_unset(name)


def test_traits_table_is_measure_branch_on_each_cloud_and_exports_as_csv(loop):
    from blender_addon.operators_traits import branch_inputs
    from real2sim.build_plan import plan_tree
    from real2sim.config import BuildConfig
    from real2sim.polyline import arc_length_m
    from real2sim.traits import TraitOptions, measure_branch

    settings = bpy.context.scene.real2sim
    clouds = biggest_branches(4)
    select(clouds)
    assert bpy.ops.real2sim.compute_traits() == {"FINISHED"}
    rows = list(settings.trait_rows)
    assert [r.object_name for r in rows] == sorted(o.name for o in clouds)
    plans = plan_tree(loop["spheres"], BuildConfig())
    measured = 0
    for row in rows:
        obj = bpy.data.objects[row.object_name]
        expected = measure_branch(**branch_inputs(obj, bpy.context.scene), options=TraitOptions()).row()
        assert row.tree_id == "tree_000" and int(row.branch_id) in plans
        assert row.notes == expected["notes"]
        for name in ("diameter_mm", "crotch_angle_deg", "length_cm", "height_cm"):
            if expected[name] is None:
                assert name not in row.measured.split(",")
            else:
                assert getattr(row, name) == pytest.approx(expected[name], rel=1e-6)
        if row.measured.split(",") == ["diameter_mm", "crotch_angle_deg", "length_cm", "height_cm"]:
            measured += 1
            plan = plans[int(row.branch_id)]
            # Two stations see most of a big branch: its traits are those of the built branch, roughly.
            lowest_trunk_z = loop["spheres"].trunk.centers_m[:, 2].min()
            assert row.height_cm == pytest.approx(100 * (plan.junction_m[2] - lowest_trunk_z), abs=3.0)
            assert row.diameter_mm == pytest.approx(2000 * plan.radii_m[0], rel=0.3)
            assert 0.5 < row.length_cm / (100 * arc_length_m(plan.points_m)[-1]) < 1.1
    assert measured >= 3
    path = loop["tmp"] / "traits.csv"
    assert bpy.ops.real2sim.export_traits(filepath=str(path)) == {"FINISHED"}
    with open(path) as f:
        table = list(csv.DictReader(f))
    assert [(t["tree_id"], t["branch_id"]) for t in table] == [(r.tree_id, r.branch_id) for r in rows]
    for t, r in zip(table, rows):
        assert float(t["height_cm"]) == pytest.approx(r.height_cm, abs=1e-3)


def test_pruning_colours_branches_and_marks_cut_points_as_prune_decides(loop):
    from blender_addon.operators_traits import decisions_by_tree
    from headless.point_cloud_objects import points_world
    from headless.tree_objects import face_branch_ids, tree_structure
    from real2sim.display_colors import PRUNING_COLORS
    from real2sim.pruning import PruningRules

    settings = bpy.context.scene.real2sim
    if not settings.trait_rows:
        pytest.skip("needs the traits table of the previous test")
    # Rules under which the thickest measured branch is cut.
    settings.pruning_candidate_diameter_mm = 1.0
    settings.pruning_max_cuts = 1
    settings.pruning_shorten_length_cm = 5.0
    assert bpy.ops.real2sim.apply_pruning() == {"FINISHED"}
    rules = PruningRules(candidate_diameter_mm=1.0, max_cuts=1, stub_cm=10.0, shorten_length_cm=5.0)
    decided = decisions_by_tree(settings.trait_rows, rules)
    actions = [d.action for _, d in decided]
    assert [r.action for r in settings.trait_rows] == actions
    assert actions.count("cut") == 1
    tree = loop["tree"]
    structure = tree_structure(tree)
    primary = np.array([structure["primary_of"][int(b)] for b in face_branch_ids(tree)])
    face_colors = np.empty(len(primary) * 4, dtype=np.float32)
    tree.data.attributes["real2sim_color"].data.foreach_get("color", face_colors)
    face_colors = face_colors.reshape(-1, 4)
    cut_points = []
    for row, decision in decided:
        obj = bpy.data.objects[row.object_name]
        colors = np.empty(len(obj.data.vertices) * 4, dtype=np.float32)
        obj.data.attributes["real2sim_color"].data.foreach_get("color", colors)
        np.testing.assert_allclose(colors.reshape(-1, 4), np.array(PRUNING_COLORS[decision.action])[None].repeat(
            len(obj.data.vertices), 0), atol=1e-6)
        np.testing.assert_allclose(face_colors[primary == int(row.branch_id)], np.array(
            [PRUNING_COLORS[decision.action]] * int((primary == int(row.branch_id)).sum())), atol=1e-6)
        if decision.cut_point_m is not None:
            cut_points.append(decision.cut_point_m)
            # the cut point lies on the branch: within a few cm of its scanned points
            assert np.linalg.norm(points_world(obj) - decision.cut_point_m, axis=1).min() < 0.05
    markers = bpy.data.objects["tree_000_cuts"]
    np.testing.assert_allclose(points_world(markers), np.array(cut_points), atol=1e-5)


def test_preview_render_of_the_pruning_map_is_not_blank(loop):
    from headless.preview_render import image_statistics, render_preview

    objects = [loop["tree"], *[o for o in bpy.data.objects if o.get("real2sim_kind") == "cut_markers"]]
    before = len(bpy.data.objects)
    path = render_preview(objects, loop["tmp"] / "pruning_map.png", resolution=128, samples=4)
    assert len(bpy.data.objects) == before
    assert path.stat().st_size > 1000
    variance, drawn = image_statistics(path)
    assert variance > 1e-5 and drawn > 0.01  # the tree covers a few percent of the frame; a blank one 0
    target = os.environ.get("REAL2SIM_PREVIEW_OUT")  # docs/images/pruning_map_blender.png is made this way
    if target:  # every branch measured, the default rules, a larger render
        settings = bpy.context.scene.real2sim
        for name in ("pruning_candidate_diameter_mm", "pruning_max_cuts", "pruning_shorten_length_cm"):
            settings.property_unset(name)
        select(branch_clouds())
        assert bpy.ops.real2sim.compute_traits() == {"FINISHED"}
        assert bpy.ops.real2sim.apply_pruning() == {"FINISHED"}
        objects = [loop["tree"], *[o for o in bpy.data.objects if o.get("real2sim_kind") == "cut_markers"]]
        shutil.copy(render_preview(objects, loop["tmp"] / "large.png", resolution=640, samples=32,
                                   view_from=(0.45, -1.0, 0.15)), target)
