"""Scene settings of the sidebar, generated from the config dataclasses the CLI uses (one source of parameters)."""

from __future__ import annotations

import dataclasses

import bpy
import numpy as np
from bpy.props import (BoolProperty, CollectionProperty, EnumProperty, FloatProperty, IntProperty, PointerProperty,
                       StringProperty)

from onnx_export.runtime import CompletionReading
from real2sim.branch_scans import BranchScanConfig
from real2sim.config import BuildConfig
from real2sim.dataset_config import PRESETS, DatasetConfig, preset_config
from real2sim.pruning import PruningRules
from real2sim.radius_rules import RADIUS_RULES
from real2sim.scanner import PROFILES, ScannerProfile
from real2sim.traits import DIAMETER_METHODS, TraitOptions

UNIT_SUFFIXES = {"m": "m", "mm": "mm", "cm": "cm", "deg": "°", "rad": "rad", "m2": "m²"}
ENUMS = {("BuildConfig", "radius_rule"): RADIUS_RULES}
# Options of the trait characterizer shown in the Traits panel (the others keep their defaults).
TRAIT_FIELDS = ("diameter_method", "spacing_m", "min_points")
ENUMS[("TraitOptions", "diameter_method")] = DIAMETER_METHODS
DEFAULT_PRESET = "orchard-tls"
DEFAULT_INSTRUMENT = "riegl-vz400"


def label_of(field_name: str) -> str:
    """'taper_angle_deg' -> 'Taper angle (°)': the field's words, its unit in brackets."""
    words = field_name.split("_")
    unit = UNIT_SUFFIXES.get(words[-1]) if len(words) > 1 else None
    text = " ".join(words[:-1] if unit else words)
    return text[:1].upper() + text[1:] + (f" ({unit})" if unit else "")


def _description(cls, field_name: str) -> str:
    return f"{cls.__name__}.{field_name}"


def dataclass_properties(cls, prefix: str, defaults=None, only=None, exclude=()) -> dict:
    """Blender property annotations {prefix + field: property} for the scalar fields of a config dataclass.

    Defaults come from defaults (an instance) or the class; ints and floats of a field that the
    dataclass wants positive get min 0. Tuples, nested configs and Optional fields are skipped.
    """
    defaults = defaults if defaults is not None else cls()
    annotations = {}
    for f in dataclasses.fields(cls):
        if (only is not None and f.name not in only) or f.name in exclude:
            continue
        value = getattr(defaults, f.name)
        common = {"name": label_of(f.name), "description": _description(cls, f.name)}
        choices = ENUMS.get((cls.__name__, f.name))
        if choices:
            prop = EnumProperty(items=[(c, c, "") for c in choices], default=value, **common)
        elif isinstance(value, bool):
            prop = BoolProperty(default=value, **common)
        elif isinstance(value, int):
            prop = IntProperty(default=value, min=0, **common)
        elif isinstance(value, float):
            prop = FloatProperty(default=value, min=0.0, precision=_precision(value), step=_step(value), **common)
        elif isinstance(value, str):
            prop = StringProperty(default=value, **common)
        else:
            continue
        annotations[prefix + f.name] = prop
    return annotations


def _precision(value: float) -> int:
    if value == 0 or abs(value) >= 1:
        return 3
    return min(6, max(3, 1 - int(f"{abs(value):e}".split("e")[1]) + 1))


def _step(value: float) -> float:
    # Blender's step is in hundredths: a tenth of the default per click
    return max(abs(value) * 10.0, 1e-3) if value else 1.0


def config_from(settings, cls, prefix: str, base=None, **extra):
    """The config dataclass cls filled from the settings' prefixed properties (others from base or defaults)."""
    base = base if base is not None else cls()
    values = {f.name: _exact(getattr(settings, prefix + f.name)) for f in dataclasses.fields(cls)
              if hasattr(settings, prefix + f.name)}
    return dataclasses.replace(base, **values, **extra)


def _exact(value):
    """A float property's value as the decimal it was typed as (Blender keeps float32: 0.04 reads 0.0399999991)."""
    if isinstance(value, float):
        return float(np.format_float_positional(np.float32(value), unique=True, trim="0"))
    return value


def scanner_profile(settings) -> ScannerProfile:
    """The scanner profile of the Scanner panel: the preset's instrument and its artefact parameters as edited."""
    base = preset_config(settings.preset, instrument=settings.instrument).profile
    return config_from(settings, ScannerProfile, "scanner_", base)


def load_preset(settings) -> None:
    """Set the artefact parameters to those of the chosen preset and instrument."""
    profile = preset_config(settings.preset, instrument=settings.instrument).profile
    for f in dataclasses.fields(ScannerProfile):
        if hasattr(settings, "scanner_" + f.name):
            setattr(settings, "scanner_" + f.name, getattr(profile, f.name))


class Real2SimTraitRow(bpy.types.PropertyGroup):
    """One branch of the traits table (the pruning rules read it)."""

    tree_id: StringProperty(name="Tree")
    branch_id: StringProperty(name="Branch")
    object_name: StringProperty(name="Object")
    diameter_mm: FloatProperty(name="Diameter (mm)")
    crotch_angle_deg: FloatProperty(name="Crotch angle (°)")
    length_cm: FloatProperty(name="Length (cm)")
    height_cm: FloatProperty(name="Height (cm)")
    measured: StringProperty(name="Measured", description="the traits measured, comma-separated")
    notes: StringProperty(name="Notes")
    polyline_json: StringProperty(name="Polyline", description="the branch polyline from the junction, world metres")
    action: StringProperty(name="Pruning", description="cut, shorten or keep, after Apply Pruning")


def _settings_class() -> type:
    default_dataset = DatasetConfig()
    default_profile = preset_config(DEFAULT_PRESET, instrument=DEFAULT_INSTRUMENT).profile
    from headless.scan_stations import default_ring

    ring_count, ring_distance, ring_height = default_ring()
    annotations = {
        # Tree
        "tree_source": EnumProperty(name="Source", items=[
            ("GENERATOR", "Embedded generator", "a seeded tall-spindle apple tree"),
            ("FILE", "QSM file", "native CSV, rTwig CSV, TreeQSM TXT/MAT or AppleQSM MAT")], default="GENERATOR"),
        "qsm_path": StringProperty(name="QSM file", subtype="FILE_PATH"),
        "generator_seed": IntProperty(name="Seed", default=0, min=0),
        "generator_tree_id": StringProperty(name="Tree id", default="tree_000"),
        **dataclass_properties(BuildConfig, "build_"),
        # Scanner
        "station_count": IntProperty(name="Stations", default=ring_count, min=1, max=32),
        "station_distance_m": FloatProperty(name="Distance (m)", default=ring_distance, min=0.1),
        "station_height_m": FloatProperty(name="Height (m)", default=ring_height),
        # No update callbacks here: bpy 4.2's module crashes at exit once one was registered (tests/blender_addon).
        "preset": EnumProperty(name="Preset", items=[(p, p, "") for p in PRESETS], default=DEFAULT_PRESET),
        "instrument": EnumProperty(name="Instrument", items=[(p, p, "") for p in sorted(PROFILES)],
                                   default=DEFAULT_INSTRUMENT),
        **dataclass_properties(ScannerProfile, "scanner_", default_profile, exclude=("name",)),
        "scan_seed": IntProperty(name="Seed", default=0, min=0),
        "point_radius_m": FloatProperty(name="Point radius (m)", default=0.002, min=0.0, precision=4, step=0.01),
        "engine": EnumProperty(name="Ray caster", items=[("auto", "auto", "embree when installed, else BVHTree"),
                                                          ("embree", "embree", ""), ("bvhtree", "bvhtree", "")]),
        # Dataset
        "dataset_out": StringProperty(name="Output folder", subtype="DIR_PATH"),
        "dataset_views": IntProperty(name="Views", default=default_dataset.views, min=1),
        "dataset_seed": IntProperty(name="Seed", default=0, min=0),
        "dataset_name": StringProperty(name="Name", description="PCN index name (default: the folder name)"),
        # Completion
        **dataclass_properties(BranchScanConfig, "cut_", only=("max_surface_distance_m",)),
        "model_source": EnumProperty(name="Model", items=[
            ("DEFAULT", "Default", "the model of the add-on preferences, else the bundled one"),
            ("FILE", "File", "any .onnx exported by onnx_export.export")], default="DEFAULT"),
        "model_path": StringProperty(name="ONNX model", subtype="FILE_PATH"),
        **dataclass_properties(CompletionReading, "completion_"),
        # Traits and pruning
        **dataclass_properties(TraitOptions, "traits_", only=TRAIT_FIELDS),
        # Both defaults are the better reading of a `small` model's completions (docs/traits.md).
        "traits_scan_first": BoolProperty(
            name="Scan first", default=True,
            description="for a completed cloud: measure its scan, and take from the completion only the traits "
                        "the scan cannot measure (the notes say which)"),
        "traits_predicted_skeleton": BoolProperty(
            name="Predicted skeleton", default=False,
            description="for a completed cloud: measure it along the model's predicted skeleton curve instead of "
                        "a skeleton estimated from its points"),
        "trait_rows": CollectionProperty(type=Real2SimTraitRow),
        "trait_index": IntProperty(name="Branch", default=0),
        "traits_csv": StringProperty(name="CSV", subtype="FILE_PATH"),
        **dataclass_properties(PruningRules, "pruning_"),
    }
    return type("Real2SimSettings", (bpy.types.PropertyGroup,), {"__annotations__": annotations,
                                                                   "__doc__": "The Real2Sim sidebar's settings."})


Real2SimSettings = _settings_class()
CLASSES = (Real2SimTraitRow, Real2SimSettings)


def register() -> None:
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Scene.real2sim = PointerProperty(type=Real2SimSettings)


def unregister() -> None:
    del bpy.types.Scene.real2sim
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)


def settings_of(context) -> "Real2SimSettings":
    return context.scene.real2sim

