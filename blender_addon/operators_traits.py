"""Traits and Pruning panel operators: measure the selected branch clouds, export the table, apply the pruning rules."""

from __future__ import annotations

import json
from pathlib import Path

import bpy
import numpy as np
from bpy.props import StringProperty
from bpy_extras.io_utils import ExportHelper

from real2sim.traits import TRAITS

from .long_jobs import JobError, SteppedOperator
from .properties import config_from, settings_of
from .selection import selected_clouds


def branch_inputs(obj: bpy.types.Object, scene: bpy.types.Scene, predicted_skeleton: bool = False) -> dict:
    """measure_branch's keyword arguments for a branch cloud object: its trunk and junction where known, and with
    predicted_skeleton the skeleton curve of a completed cloud."""
    from headless.point_cloud_objects import curve_points_world, points_world
    from headless.tree_objects import is_tree, tree_structure

    inputs = {"points_m": points_world(obj)}
    curve = bpy.data.objects.get(obj.get("real2sim_skeleton", "")) if predicted_skeleton else None
    if curve is not None and curve.type == "CURVE":
        inputs["skeleton_centres_m"], inputs["skeleton_radii_m"] = curve_points_world(curve)
    tree = bpy.data.objects.get(obj.get("real2sim_tree_object", ""))
    if is_tree(tree):
        structure = tree_structure(tree)
        inputs["trunk_axis_m"], inputs["trunk_radii_m"] = structure["trunk_centers_m"], structure["trunk_radii_m"]
    elif "real2sim_tree_id" in obj:
        trunk = scene.objects.get(f"{obj['real2sim_tree_id']}_trunk_scan")
        if trunk is not None:
            inputs["trunk_points_m"] = points_world(trunk)
    if "real2sim_junction_m" in obj:
        inputs["junction_m"] = np.array(obj["real2sim_junction_m"], dtype=np.float64)
    return inputs


def scan_of(obj: bpy.types.Object) -> bpy.types.Object | None:
    """The scanned cloud a completed cloud was made from, while it is still in the file; else None."""
    source = bpy.data.objects.get(obj.get("real2sim_source_object", ""))
    return source if source is not None and source.type == "MESH" else None


def mirrored_completions(obj: bpy.types.Object) -> list[np.ndarray]:
    """The completions of the mirrors of a completed cloud's scan (world metres), as Complete Branches kept them."""
    from headless.point_cloud_objects import point_vectors_world

    from .operators_completion import MIRRORED_DENSE

    found = []
    while (points := point_vectors_world(obj, MIRRORED_DENSE.format(len(found) + 1))) is not None:
        found.append(points)
    return found


def completed_skeletons(obj: bpy.types.Object, radii_from_scan_only: bool = False) -> list[tuple[np.ndarray, ...]]:
    """The skeletons (world centres (S, 3), radii (S,), the radii's reaches (S,) or None where the model gave none) of a
    completed cloud and of its mirrors' completions, as Complete Branches kept them on its skeleton curve; []
    without one, or, with radii_from_scan_only, when the model's radii were not the scan's circles."""
    from headless.point_cloud_objects import curve_points_world, curve_radius_reach, skeleton_set_world

    from .operators_completion import MIRRORED_SKELETON, RADII_FROM_SCAN

    curve = bpy.data.objects.get(obj.get("real2sim_skeleton", ""))
    if curve is None or curve.type != "CURVE" or not curve.data.splines:
        return []
    if radii_from_scan_only and not curve.get(RADII_FROM_SCAN, False):
        return []
    found = [(*curve_points_world(curve), curve_radius_reach(curve))]
    while (skeleton := skeleton_set_world(curve, MIRRORED_SKELETON.format(len(found)))) is not None:
        found.append(skeleton)
    return found


def measure_object(obj: bpy.types.Object, scene: bpy.types.Scene, options, scan_first: bool,
                   predicted_skeleton: bool, reading):
    """BranchTraits of a branch cloud; scan first: a completion's scan, the completion filling what the scan cannot;
    predicted_skeleton: a completed cloud measured along its skeleton curve. A completed cloud without
    predicted_skeleton is read as the median over its mirrors' completions (real2sim.traits.median_traits).
    reading (onnx_export.runtime.CompletionReading): with diameter_from_skeleton, a completed cloud's diameter
    is its skeletons' where their radii are the scan's circles (real2sim.traits.skeleton_diameter_mm), with
    scan first too, whose crotch angle weighs the completion's by scan_first_angle_weight_for its mirrors;
    without scan first, a diameter read from the completed cloud at scan_diameter_from_mm or thicker (0: never)
    is its scan's (scan_diameter_if_thick); none from the completion of a scan too sparse
    (without_diameter_if_sparse, from the scan's spacing that Complete Branches kept on the completed cloud)."""
    from real2sim import traits

    from .operators_completion import SCAN_SPACING

    def mirrors_of(cloud: bpy.types.Object) -> list[np.ndarray]:
        return [] if predicted_skeleton else mirrored_completions(cloud)  # the mirrors have no skeleton curve

    def measure(cloud: bpy.types.Object, mirrored: list[np.ndarray]):
        inputs = branch_inputs(cloud, scene, predicted_skeleton)
        trunk = traits.trunk_axis_of(inputs.pop("trunk_points_m", None), inputs.pop("trunk_axis_m", None),
                                     inputs.pop("trunk_radii_m", None), options)
        skeletons = completed_skeletons(cloud, radii_from_scan_only=True) if reading.diameter_from_skeleton else []
        return traits.measure_completion([inputs.pop("points_m"), *mirrored], skeletons,
                                         reading.skeleton_diameter_window_m, trunk, options=options, **inputs)

    def measure_completed() -> traits.BranchTraits:
        measured = measure(obj, mirrored)
        return reading.without_diameter_if_sparse(measured, obj[SCAN_SPACING]) if SCAN_SPACING in obj else measured

    scan, mirrored = scan_of(obj), mirrors_of(obj)
    if scan is None:
        return measure_completed()
    return traits.scan_and_completion_traits(lambda: measure(scan, mirrors_of(scan)), measure_completed,
                                             scan_first, reading.scan_diameter_from_mm,
                                             reading.scan_first_angle_weight_for(1 + len(mirrored)))


def row_ids(obj: bpy.types.Object) -> tuple[str, str]:
    """(tree_id, branch_id) of a branch cloud: from its labels, else from its name (<tree>_b<NNN>)."""
    from real2sim.traits import ids_from_path

    if "real2sim_branch_id" in obj:
        return str(obj.get("real2sim_tree_id", "")), str(obj["real2sim_branch_id"])
    return ids_from_path(obj.name.removesuffix("_completed"))


def row_values(row) -> dict:
    """A table row as write_traits_csv wants it: None for what was not measured."""
    measured = set(filter(None, row.measured.split(",")))
    return {"tree_id": row.tree_id, "branch_id": row.branch_id, "notes": row.notes,
            **{name: (getattr(row, name) if name in measured else None) for name in TRAITS}}


class REAL2SIM_OT_compute_traits(SteppedOperator, bpy.types.Operator):
    """Measure diameter, crotch angle, length and height of the selected branch clouds (AppleQSM's method)"""

    bl_idname = "real2sim.compute_traits"
    bl_label = "Compute Traits"
    bl_options = {"REGISTER", "UNDO"}

    def steps(self, context):
        from onnx_export.runtime import CompletionReading
        from real2sim.traits import TraitOptions

        settings, scene = settings_of(context), context.scene
        clouds = selected_clouds(context)
        try:
            options = config_from(settings, TraitOptions, "traits_")
            reading = config_from(settings, CompletionReading, "completion_")
        except ValueError as error:
            raise JobError(f"trait options: {error}") from None
        settings.trait_rows.clear()
        for index, obj in enumerate(clouds):
            traits = measure_object(obj, scene, options, settings.traits_scan_first, settings.traits_predicted_skeleton,
                                    reading)
            row = settings.trait_rows.add()
            row.tree_id, row.branch_id = row_ids(obj)
            row.object_name = obj.name
            values = traits.row()
            measured = [name for name in TRAITS if values[name] is not None]
            for name in measured:
                setattr(row, name, float(values[name]))
            row.measured = ",".join(measured)
            row.notes = values["notes"]
            if traits.polyline_m is not None:
                row.polyline_json = json.dumps(np.asarray(traits.polyline_m).tolist())
            yield (index + 1) / len(clouds)
        settings.trait_index = 0
        self.count = len(clouds)

    def finished(self, context):
        self.report({"INFO"}, f"traits of {self.count} branch(es)")


class REAL2SIM_OT_export_traits(bpy.types.Operator, ExportHelper):
    """Write the traits table as CSV (tree_id, branch_id, diameter_mm, crotch_angle_deg, length_cm, height_cm, notes)"""

    bl_idname = "real2sim.export_traits"
    bl_label = "Export Traits CSV"
    filename_ext = ".csv"
    filter_glob: StringProperty(default="*.csv", options={"HIDDEN"})

    def execute(self, context):
        from real2sim.traits import write_traits_csv

        rows = settings_of(context).trait_rows
        if not rows:
            self.report({"ERROR"}, "the traits table is empty: press Compute Traits first")
            return {"CANCELLED"}
        path = Path(bpy.path.abspath(self.filepath))
        try:
            write_traits_csv(path, [row_values(row) for row in rows])
        except OSError as error:
            self.report({"ERROR"}, f"{path}: {error}")
            return {"CANCELLED"}
        self.report({"INFO"}, f"{len(rows)} rows -> {path}")
        return {"FINISHED"}


def decisions_by_tree(rows, rules) -> list[tuple[object, object]]:
    """(row, PruningDecision) for every table row, the rules applied to each tree's branches together."""
    from real2sim.pruning import prune
    from real2sim.traits import BranchTraits

    by_tree: dict[str, list] = {}
    for row in rows:
        by_tree.setdefault(row.tree_id, []).append(row)
    out = []
    for tree_rows in by_tree.values():
        items = []
        for row in tree_rows:
            values = row_values(row)
            polyline = np.array(json.loads(row.polyline_json)) if row.polyline_json else None
            traits = BranchTraits(**{name: values[name] for name in TRAITS}, polyline_m=polyline)
            if values["length_cm"] is None:
                traits.reasons["length_cm"] = "not measured"
            items.append((row.branch_id, traits))
        out += list(zip(tree_rows, prune(items, rules)))
    return out


class REAL2SIM_OT_apply_pruning(bpy.types.Operator):
    """Apply the pruning rules to the traits table: colour branches cut / shorten / keep and mark the cut points"""

    bl_idname = "real2sim.apply_pruning"
    bl_label = "Apply Pruning"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        from headless.pruning_map import color_points, color_tree_faces, cut_marker_object
        from headless.tree_objects import is_tree
        from real2sim.pruning import PruningRules

        settings = settings_of(context)
        if not settings.trait_rows:
            self.report({"ERROR"}, "the traits table is empty: press Compute Traits first")
            return {"CANCELLED"}
        try:
            rules = config_from(settings, PruningRules, "pruning_")
        except ValueError as error:
            self.report({"ERROR"}, f"pruning rules: {error}")
            return {"CANCELLED"}
        decided = decisions_by_tree(settings.trait_rows, rules)
        trees: dict[str, dict] = {}
        cuts: dict[str, list] = {}
        for row, decision in decided:
            row.action, row.notes = decision.action, decision.reason
            obj = bpy.data.objects.get(row.object_name)
            if obj is not None:
                color_points(obj, decision.action)
                tree = bpy.data.objects.get(obj.get("real2sim_tree_object", ""))
                if is_tree(tree) and "real2sim_branch_id" in obj:
                    trees.setdefault(tree.name, {})[int(obj["real2sim_branch_id"])] = decision.action
            if decision.cut_point_m is not None:
                cuts.setdefault(row.tree_id or "branches", []).append((decision.cut_point_m, decision.action))
        for tree_name, actions in trees.items():
            color_tree_faces(bpy.data.objects[tree_name], actions)
        collection = bpy.data.collections.get("Pruning") or bpy.data.collections.new("Pruning")
        if collection.name not in context.scene.collection.children:
            context.scene.collection.children.link(collection)
        for tree_id, marks in cuts.items():
            name = f"{tree_id}_cuts"
            old = bpy.data.objects.get(name)
            if old is not None:  # a re-application replaces the markers
                mesh = old.data
                bpy.data.objects.remove(old)
                bpy.data.meshes.remove(mesh)
            cut_marker_object(name, np.array([p for p, _ in marks]), [a for _, a in marks], collection)
        counts = {a: sum(d.action == a for _, d in decided) for a in ("cut", "shorten", "keep")}
        self.report({"INFO"}, ", ".join(f"{n} {a}" for a, n in counts.items()))
        return {"FINISHED"}


CLASSES = (REAL2SIM_OT_compute_traits, REAL2SIM_OT_export_traits, REAL2SIM_OT_apply_pruning)
