"""Completion panel operators: import real scans, cut them into branches by a QSM, complete branch clouds with an
ONNX model."""

from __future__ import annotations

from pathlib import Path

import bpy
import numpy as np
from bpy.props import EnumProperty, FloatProperty, StringProperty
from bpy_extras.io_utils import ImportHelper

from .long_jobs import JobError, SteppedOperator
from .preferences import bundled_model_path, preferences
from .properties import config_from, settings_of
from .selection import KIND, select_only, selected_clouds

POINT_SUFFIXES = (".ply", ".pcd", ".las", ".laz", ".xyz", ".txt", ".csv")
PASSED_ON = ("real2sim_tree_id", "real2sim_tree_object", "real2sim_branch_id", "real2sim_junction_m")
# The completed cloud's points are the unmirrored completion; mirror k of onnx_export.runtime.MIRRORS is kept
# in this point attribute, so Compute Traits can take the median over them (CompletionReading).
MIRRORED_DENSE = "real2sim_mirror_{}"
# ... and its skeleton on the skeleton curve, for the diameter from the mirrors' skeletons.
MIRRORED_SKELETON = "real2sim_mirror_{}_skeleton"
# Whether the skeleton's radii are the scan's circles (BranchCompleter.skeleton_radii_from_scan): then they read
# the diameter (CompletionReading.diameter_from_skeleton).
RADII_FROM_SCAN = "real2sim_radii_from_scan"
# The scan's median point spacing (mm), kept so that Compute Traits can tell a completion of a sparse scan
# (CompletionReading.without_diameter_if_sparse) after the scan itself is gone.
SCAN_SPACING = "real2sim_scan_spacing_mm"


class REAL2SIM_OT_import_points(bpy.types.Operator, ImportHelper):
    """Import a real scan (PLY, PCD, LAS/LAZ, XYZ/TXT) as a point cloud object"""

    bl_idname = "real2sim.import_points"
    bl_label = "Import Point Cloud"
    bl_options = {"REGISTER", "UNDO"}

    filter_glob: StringProperty(default=";".join(f"*{s}" for s in POINT_SUFFIXES), options={"HIDDEN"})
    unit: EnumProperty(name="Unit", items=[("m", "Metres", ""), ("cm", "Centimetres", ""), ("mm", "Millimetres", "")],
                       description="the unit of the file's coordinates; the scene is in metres")
    point_radius_m: FloatProperty(name="Point radius (m)", default=0.002, min=0.0, precision=4)

    def execute(self, context):
        from headless.point_cloud_objects import point_cloud_object
        from real2sim.cloud_units import UNIT_SCALES_TO_M
        from real2sim.io_points import PointCloudFormatError, read_points

        path = Path(bpy.path.abspath(self.filepath))
        try:
            points = read_points(path) * UNIT_SCALES_TO_M[self.unit]
        except (PointCloudFormatError, OSError, ValueError) as error:
            self.report({"ERROR"}, str(error) if str(path) in str(error) else f"{path}: {error}")
            return {"CANCELLED"}
        if len(points) == 0:
            self.report({"ERROR"}, f"{path}: the file holds no points")
            return {"CANCELLED"}
        obj = point_cloud_object(path.stem, points, context.scene.collection, point_radius_m=self.point_radius_m,
                                 colors=np.tile([0.6, 0.6, 0.6, 1.0], (len(points), 1)))
        obj[KIND] = "imported"
        obj["real2sim_source"] = str(path)
        select_only(context, [obj])
        self.report({"INFO"}, f"imported {len(points)} points from {path.name}")
        return {"FINISHED"}


class REAL2SIM_OT_cut_branches(SteppedOperator, bpy.types.Operator):
    """Cut the selected whole-tree scan into branch scans by the selected tree, built from the QSM fitted to that
    scan: a <tree>_b<NNN> cloud per primary branch (and the trunk's points), labelled as Scan labels its clouds"""

    bl_idname = "real2sim.cut_branches"
    bl_label = "Cut Branches by QSM"
    bl_options = {"REGISTER", "UNDO"}

    def steps(self, context):
        from headless.cut_scans import cut_scan_objects, scan_in_spheres_frame
        from headless.tree_objects import qsm_to_world, tree_spheres
        from real2sim.branch_scans import BranchScanConfig, branch_scans_from_labels, iter_axis_labels
        from real2sim.build_plan import plan_tree

        settings, scene = settings_of(context), context.scene
        tree_object = self.tree_of(context)
        scans = selected_clouds(context)
        try:
            config = config_from(settings, BranchScanConfig, "cut_")
            spheres_to_world = qsm_to_world(tree_object)
            spheres = tree_spheres(tree_object)
        except ValueError as error:
            raise JobError(f"{tree_object.name}: {error}") from None
        # Cut where the QSM was fitted, its spheres' frame: the tree object may have been moved since.
        points = scan_in_spheres_frame(scans, spheres_to_world)
        plans = plan_tree(spheres, config.build)
        for done, labels in enumerate(iter_axis_labels(points, plans, config.max_surface_distance_m), start=1):
            yield 0.95 * done / len(plans)
        try:
            branches = branch_scans_from_labels(points, labels, spheres, plans, config,
                                                " + ".join(obj.name for obj in scans))
        except ValueError as error:
            raise JobError(str(error)) from None
        collection = bpy.data.collections.new(f"Cut {spheres.tree_id}")
        scene.collection.children.link(collection)
        self.made, self.skipped = cut_scan_objects(tree_object, spheres, spheres_to_world, points, labels, branches,
                                                   config.min_points, collection, settings.point_radius_m)
        self.labelled, self.total = int(np.sum(labels >= 0)), len(points)

    def tree_of(self, context) -> bpy.types.Object:
        from headless.tree_objects import is_tree

        trees = [obj for obj in context.selected_objects if is_tree(obj)]
        if len(trees) != 1:
            raise JobError("select the whole-tree scan and the one tree built (Build Tree) from its QSM")
        return trees[0]

    def finished(self, context):
        from headless.scan_stations import BRANCH_SCAN

        branches = [obj for obj in self.made if obj.get(KIND) == BRANCH_SCAN]
        select_only(context, branches)
        skipped = f"; skipped {', '.join(self.skipped)}" if self.skipped else ""
        self.report({"INFO"}, f"cut {len(branches)} branch scan(s) from the {self.labelled} of {self.total} points "
                              f"near the QSM{skipped}")


def model_path(settings, context) -> Path:
    """The .onnx the Completion panel names; JobError says what is missing."""
    if settings.model_source == "FILE":
        if not settings.model_path:
            raise JobError("choose an .onnx model file first")
        path = Path(bpy.path.abspath(settings.model_path))
    else:
        default = preferences(context)["default_model_path"]
        path = Path(bpy.path.abspath(default)) if default else bundled_model_path()
        if not default and not path.is_file():
            raise JobError(f"the bundled model is not installed ({path}); choose an .onnx file (Model: File)")
    if not path.is_file():
        raise JobError(f"{path}: no such ONNX model")
    return path


def load_completer(path: Path, threads: int | None):
    """onnx_export.runtime.BranchCompleter of path; JobError with the reason it cannot be used."""
    try:
        from onnx_export.runtime import BranchCompleter, ModelCompatibilityError
    except ImportError as error:
        raise JobError(f"onnxruntime is not available ({error}); install the extension with its wheels") from None
    try:
        return BranchCompleter(path, threads=threads)
    except (ModelCompatibilityError, FileNotFoundError, ValueError) as error:
        raise JobError(str(error)) from None


class REAL2SIM_OT_complete(SteppedOperator, bpy.types.Operator):
    """Complete the selected branch clouds: <name>_completed points (with its mirrors' completions), a <name>_skeleton
    curve with the predicted radii"""

    bl_idname = "real2sim.complete"
    bl_label = "Complete Branches"
    bl_options = {"REGISTER", "UNDO"}

    def steps(self, context):
        from headless.point_cloud_objects import (point_cloud_object, points_world, skeleton_curve_object,
                                                  write_point_vectors, write_skeleton_set)
        from onnx_export.runtime import CompletionReading, InvalidPointsError
        from real2sim.cloud_units import branch_units_problem, median_point_spacing_m
        from real2sim.polyline import skeleton_order

        settings, scene = settings_of(context), context.scene
        clouds = selected_clouds(context)
        try:
            reading = config_from(settings, CompletionReading, "completion_")
        except ValueError as error:
            raise JobError(f"completion: {error}") from None
        completer = load_completer(model_path(settings, context), preferences(context)["threads"])
        points = {obj.name: points_world(obj) for obj in clouds}
        for obj in clouds:  # refuse bad input before anything is made
            problem = branch_units_problem(points[obj.name])
            if problem:
                raise JobError(f"{obj.name}: {problem}")
            try:
                completer.prepare(points[obj.name])
            except InvalidPointsError as error:
                raise JobError(f"{obj.name}: {error}") from None
        collection = bpy.data.collections.get("Completion") or bpy.data.collections.new("Completion")
        if collection.name not in scene.collection.children:
            scene.collection.children.link(collection)
        self.made = []
        for index, obj in enumerate(clouds):
            result, *mirrored = completer.complete_mirrored(points[obj.name], mirrors=reading.mirrors)
            dense = point_cloud_object(f"{obj.name}_completed", result.dense, collection,
                                       colors=np.tile([0.15, 0.45, 0.85, 1.0], (len(result.dense), 1)),
                                       point_radius_m=settings.point_radius_m)
            for number, completion in enumerate(mirrored, start=1):
                write_point_vectors(dense, MIRRORED_DENSE.format(number), completion.dense)
            dense[KIND] = "completed"
            dense["real2sim_source_object"] = obj.name
            dense[SCAN_SPACING] = 1000.0 * median_point_spacing_m(points[obj.name])
            for key in PASSED_ON:
                if key in obj:
                    dense[key] = obj[key]
            self.made.append(dense)
            if result.skeleton is not None:
                junction = np.asarray(obj["real2sim_junction_m"], dtype=np.float64) if "real2sim_junction_m" in obj else None
                order = skeleton_order(result.skeleton, result.skeleton_radii, junction)
                reach = None if result.skeleton_radius_reach is None else result.skeleton_radius_reach[order]
                curve = skeleton_curve_object(f"{obj.name}_skeleton", result.skeleton[order],
                                              result.skeleton_radii[order], collection, reach)
                curve[KIND] = "skeleton"
                curve[RADII_FROM_SCAN] = completer.skeleton_radii_from_scan
                for number, completion in enumerate(mirrored, start=1):
                    write_skeleton_set(curve, MIRRORED_SKELETON.format(number), completion.skeleton,
                                       completion.skeleton_radii, completion.skeleton_radius_reach)
                dense["real2sim_skeleton"] = curve.name
                self.made.append(curve)
            yield (index + 1) / len(clouds)
        self.model = completer

    def finished(self, context):
        self.report({"INFO"}, f"completed {sum(o.type == 'MESH' for o in self.made)} branch(es) with "
                              f"{self.model.path.name} ({self.model.variant})")


CLASSES = (REAL2SIM_OT_import_points, REAL2SIM_OT_cut_branches, REAL2SIM_OT_complete)
