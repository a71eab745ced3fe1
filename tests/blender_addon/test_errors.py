"""Bad input through the operators: each reports its reason (bpy.ops raises it) and leaves the file unchanged."""

from __future__ import annotations

import numpy as np
import pytest

from addon_helpers import data_counts

pytestmark = pytest.mark.blender
bpy = pytest.importorskip("bpy")


def select(objects) -> None:
    from blender_addon.selection import select_only

    select_only(bpy.context, objects)


def refused(operator, match: str, **arguments) -> None:
    """Run an operator that must fail with a reason matching match, and change no data-block count."""
    before = data_counts()
    with pytest.raises(RuntimeError, match=match):
        operator(**arguments)
    assert data_counts() == before


def cloud(name: str, points: np.ndarray):
    from headless.point_cloud_objects import point_cloud_object

    return point_cloud_object(name, points, bpy.context.scene.collection)


def branch_points(scale: float = 1.0) -> np.ndarray:
    rng = np.random.default_rng(0)
    t = rng.uniform(0, 0.4, 600)
    angle = rng.uniform(-np.pi / 2, np.pi / 2, 600)
    return np.column_stack([t * 0.8, 0.01 * np.cos(angle), 1.0 + t * 0.6 + 0.01 * np.sin(angle)]) * scale


def test_a_bad_qsm_file_names_the_file_row_and_problem(scene, tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("tree_id,axis_id,parent_axis_id,order,index,x,y,z,radius\n"
                   "t,0,-1,0,0,0,0,0,0.05\nt,0,-1,0,1,0,0,1,-0.01\n")
    scene.real2sim.tree_source, scene.real2sim.qsm_path = "FILE", str(bad)
    refused(bpy.ops.real2sim.build_tree, r"bad\.csv.*radius")


def test_a_qsm_file_that_is_not_there_and_a_builder_parameter_out_of_range(scene, tmp_path):
    scene.real2sim.tree_source, scene.real2sim.qsm_path = "FILE", str(tmp_path / "missing.csv")
    refused(bpy.ops.real2sim.build_tree, "missing.csv: no such file")
    scene.real2sim.tree_source = "GENERATOR"
    scene.real2sim.build_min_radius_m = 0.0
    refused(bpy.ops.real2sim.build_tree, "min_radius_m must be positive")


def test_a_bad_point_file_is_refused_with_its_name(scene, tmp_path):
    bad = tmp_path / "scan.ply"
    bad.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\n1\n")
    refused(bpy.ops.real2sim.import_points, "scan.ply", filepath=str(bad))


def test_an_empty_selection_is_refused_by_every_operator_that_needs_one(scene):
    select([])
    refused(bpy.ops.real2sim.add_stations, "select a tree")
    refused(bpy.ops.real2sim.scan, "select a tree")
    refused(bpy.ops.real2sim.export_dataset, "select a tree")
    refused(bpy.ops.real2sim.complete, "select one or more point cloud")
    refused(bpy.ops.real2sim.compute_traits, "select one or more point cloud")
    refused(bpy.ops.real2sim.apply_pruning, "traits table is empty")
    refused(bpy.ops.real2sim.export_traits, "traits table is empty", filepath="/tmp/never.csv")


def test_a_tree_without_stations_is_not_scanned(scene):
    assert bpy.ops.real2sim.build_tree() == {"FINISHED"}
    select([bpy.data.objects["tree_000_tree"]])
    refused(bpy.ops.real2sim.scan, "no stations")


def test_cut_branches_needs_one_tree_and_a_scan_in_its_frame(scene):
    import json

    from headless.tree_objects import TREE_RECORD

    assert bpy.ops.real2sim.build_tree() == {"FINISHED"}
    tree = bpy.data.objects["tree_000_tree"]
    select([tree])
    refused(bpy.ops.real2sim.cut_branches, "select one or more point cloud")
    far = cloud("far_scan", branch_points() + [100.0, 0.0, 0.0])
    select([far])
    refused(bpy.ops.real2sim.cut_branches, "select the whole-tree scan and the one tree built")
    select([far, tree])
    refused(bpy.ops.real2sim.cut_branches, r"far_scan: 0% of its 600 points lie within 0.05 m .* same frame and units")
    record = json.loads(tree[TREE_RECORD])
    del record["origin_m"]
    tree[TREE_RECORD] = json.dumps(record)
    refused(bpy.ops.real2sim.cut_branches, "tree_000_tree was built by an older Real2Sim.*build it again")


def test_a_mismatched_model_is_refused_with_the_reason(scene, tiny_models):
    pytest.importorskip("onnxruntime")
    select([cloud("branch", branch_points())])
    scene.real2sim.model_source, scene.real2sim.model_path = "FILE", str(tiny_models["mismatched"])
    refused(bpy.ops.real2sim.complete, "format version 99 is not supported")


def test_a_mirror_count_out_of_range_is_refused(scene, tiny_models):
    pytest.importorskip("onnxruntime")
    select([cloud("branch", branch_points())])
    scene.real2sim.model_source, scene.real2sim.model_path = "FILE", str(tiny_models["tiny"])
    try:
        for count in (0, 5):
            scene.real2sim.completion_mirrors = count
            refused(bpy.ops.real2sim.complete, f"completion: mirrors must be 1 to 4, got {count}")
    finally:
        scene.real2sim.property_unset("completion_mirrors")


def test_a_cloud_in_millimetres_and_a_missing_model_are_refused(scene, tiny_models, tmp_path):
    pytest.importorskip("onnxruntime")
    select([cloud("branch_mm", branch_points(1000.0))])
    scene.real2sim.model_source, scene.real2sim.model_path = "FILE", str(tiny_models["tiny"])
    refused(bpy.ops.real2sim.complete, "millimetres")
    scene.real2sim.model_path = str(tmp_path / "none.onnx")
    refused(bpy.ops.real2sim.complete, "no such ONNX model")


def test_the_default_model_is_the_bundled_one_or_the_add_on_asks_for_an_onnx_file(scene):
    from blender_addon.preferences import bundled_model_path

    select([cloud("branch", branch_points())])
    scene.real2sim.model_source = "DEFAULT"
    if not bundled_model_path().is_file():
        refused(bpy.ops.real2sim.complete, "bundled model is not installed.*choose an .onnx")
        return
    pytest.importorskip("onnxruntime")
    assert bpy.ops.real2sim.complete() == {"FINISHED"}
    assert "branch_completed" in bpy.data.objects


def test_every_operator_that_changes_the_scene_can_be_undone():
    """Background bpy has no undo stack to drive, so this checks the contract Blender's undo relies on."""
    from blender_addon import classes

    operators = [c for c in classes() if issubclass(c, bpy.types.Operator)]
    scene_changing = [c for c in operators if c.bl_idname not in ("real2sim.export_dataset", "real2sim.export_traits")]
    assert len(scene_changing) == 9
    assert all({"REGISTER", "UNDO"} <= c.bl_options for c in scene_changing)


def test_default_means_the_preferences_model_else_the_bundled_one(scene, tiny_models, monkeypatch, tmp_path):
    pytest.importorskip("onnxruntime")
    import blender_addon.operators_completion as completion

    monkeypatch.setattr(completion, "bundled_model_path", lambda: tiny_models["tiny"])
    select([cloud("branch", branch_points())])
    scene.real2sim.model_source = "DEFAULT"
    assert bpy.ops.real2sim.complete() == {"FINISHED"}
    assert len(bpy.data.objects["branch_completed"].data.vertices) == 512
    prefs = bpy.context.preferences.addons["blender_addon"].preferences
    prefs.default_model_path = str(tiny_models["mismatched"])  # the preferences' model wins over the bundled one
    try:
        select([bpy.data.objects["branch"]])
        refused(bpy.ops.real2sim.complete, "format version 99")
    finally:
        prefs.default_model_path = ""
