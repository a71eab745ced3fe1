"""The Real2Sim tab of the 3D View sidebar: Tree, Scanner, Dataset, Completion, Traits and Pruning panels."""

from __future__ import annotations

import dataclasses

import bpy

from real2sim.traits import TRAITS

from .properties import TRAIT_FIELDS, settings_of


def _field_names(cls, exclude=()) -> list[str]:
    return [f.name for f in dataclasses.fields(cls) if f.name not in exclude]


def _props(layout, settings, prefix: str, names) -> None:
    for name in names:
        if hasattr(settings, prefix + name):
            layout.prop(settings, prefix + name)


class _Real2SimPanel:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Real2Sim"


class REAL2SIM_PT_tree(_Real2SimPanel, bpy.types.Panel):
    bl_idname = "REAL2SIM_PT_tree"
    bl_label = "Tree"

    def draw(self, context):
        from real2sim.config import BuildConfig

        layout, settings = self.layout, settings_of(context)
        layout.prop(settings, "tree_source", expand=True)
        if settings.tree_source == "FILE":
            layout.prop(settings, "qsm_path")
        else:
            row = layout.row(align=True)
            row.prop(settings, "generator_tree_id")
            row.prop(settings, "generator_seed")
        box = layout.box()
        box.label(text="Builder")
        _props(box, settings, "build_", _field_names(BuildConfig))
        layout.operator("real2sim.build_tree", icon="OUTLINER_OB_CURVE")


class REAL2SIM_PT_scanner(_Real2SimPanel, bpy.types.Panel):
    bl_idname = "REAL2SIM_PT_scanner"
    bl_label = "Scanner"

    def draw(self, context):
        from real2sim.scanner import ScannerProfile

        layout, settings = self.layout, settings_of(context)
        column = layout.column(align=True)
        column.prop(settings, "station_count")
        column.prop(settings, "station_distance_m")
        column.prop(settings, "station_height_m")
        layout.operator("real2sim.add_stations", icon="EMPTY_SINGLE_ARROW")
        row = layout.row(align=True)
        row.prop(settings, "preset", text="")
        row.prop(settings, "instrument", text="")
        row.operator("real2sim.load_scanner_preset", text="", icon="FILE_REFRESH")
        box = layout.box()
        box.label(text="Instrument and artefacts")
        _props(box, settings, "scanner_", _field_names(ScannerProfile, exclude=("name",)))
        row = layout.row(align=True)
        row.prop(settings, "scan_seed")
        row.prop(settings, "engine", text="")
        layout.prop(settings, "point_radius_m")
        layout.operator("real2sim.scan", icon="LIGHT_SPOT")


class REAL2SIM_PT_dataset(_Real2SimPanel, bpy.types.Panel):
    bl_idname = "REAL2SIM_PT_dataset"
    bl_label = "Dataset"

    def draw(self, context):
        layout, settings = self.layout, settings_of(context)
        layout.prop(settings, "dataset_out")
        layout.prop(settings, "dataset_name")
        row = layout.row(align=True)
        row.prop(settings, "dataset_views")
        row.prop(settings, "dataset_seed")
        layout.label(text=f"Preset {settings.preset}, {settings.instrument}, "
                          f"step {settings.scanner_angular_step_deg:g}°")
        layout.operator("real2sim.export_dataset", icon="EXPORT")


class REAL2SIM_PT_completion(_Real2SimPanel, bpy.types.Panel):
    bl_idname = "REAL2SIM_PT_completion"
    bl_label = "Completion"

    def draw(self, context):
        layout, settings = self.layout, settings_of(context)
        layout.operator("real2sim.import_points", icon="IMPORT")
        layout.prop(settings, "cut_max_surface_distance_m")
        layout.operator("real2sim.cut_branches", icon="MOD_EXPLODE")
        from .preferences import bundled_model_path, preferences

        layout.prop(settings, "model_source", expand=True)
        if settings.model_source == "FILE":
            layout.prop(settings, "model_path")
        elif not preferences(context)["default_model_path"] and not bundled_model_path().is_file():
            layout.label(text="No bundled model installed: choose an .onnx File", icon="ERROR")
        layout.prop(settings, "completion_mirrors")
        layout.prop(settings, "point_radius_m")
        layout.operator("real2sim.complete", icon="MOD_REMESH")


class REAL2SIM_UL_traits(bpy.types.UIList):
    """One branch per line: ids, the four traits (– where not measured) and the pruning action."""

    bl_idname = "REAL2SIM_UL_traits"

    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index=0, flt_flag=0):
        measured = set(filter(None, item.measured.split(",")))
        row = layout.row(align=True)
        row.label(text=f"{item.tree_id} {item.branch_id}")
        for name, unit in zip(TRAITS, ("mm", "°", "cm", "cm")):
            row.label(text=f"{getattr(item, name):.1f} {unit}" if name in measured else "–")
        if item.action:
            row.label(text=item.action)


class REAL2SIM_PT_traits(_Real2SimPanel, bpy.types.Panel):
    bl_idname = "REAL2SIM_PT_traits"
    bl_label = "Traits"

    def draw(self, context):
        layout, settings = self.layout, settings_of(context)
        _props(layout, settings, "traits_", TRAIT_FIELDS)
        layout.prop(settings, "traits_scan_first")
        row = layout.row()
        row.active = not settings.traits_scan_first  # scan first reads the scan's diameter wherever it measures one
        row.prop(settings, "completion_scan_diameter_from_mm")
        row = layout.row()
        row.active = settings.traits_scan_first
        row.prop(settings, "completion_scan_first_angle_weight")
        layout.prop(settings, "completion_diameter_from_skeleton")
        layout.prop(settings, "completion_max_scan_spacing_mm")
        layout.prop(settings, "traits_predicted_skeleton")
        layout.operator("real2sim.compute_traits", icon="DRIVER_DISTANCE")
        layout.template_list("REAL2SIM_UL_traits", "", settings, "trait_rows", settings, "trait_index", rows=5)
        if 0 <= settings.trait_index < len(settings.trait_rows):
            notes = settings.trait_rows[settings.trait_index].notes
            if notes:
                layout.label(text=notes)
        layout.operator("real2sim.export_traits", icon="FILE_TICK")


class REAL2SIM_PT_pruning(_Real2SimPanel, bpy.types.Panel):
    bl_idname = "REAL2SIM_PT_pruning"
    bl_label = "Pruning"

    def draw(self, context):
        from real2sim.pruning import PruningRules

        layout, settings = self.layout, settings_of(context)
        _props(layout, settings, "pruning_", _field_names(PruningRules))
        layout.operator("real2sim.apply_pruning", icon="MOD_BOOLEAN")
        actions = [row.action for row in settings.trait_rows if row.action]
        if actions:
            layout.label(text=", ".join(f"{actions.count(a)} {a}" for a in ("cut", "shorten", "keep")))


PANELS = (REAL2SIM_PT_tree, REAL2SIM_PT_scanner, REAL2SIM_PT_dataset, REAL2SIM_PT_completion, REAL2SIM_PT_traits,
          REAL2SIM_PT_pruning)
CLASSES = (REAL2SIM_UL_traits, *PANELS)
