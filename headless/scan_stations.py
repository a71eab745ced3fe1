"""Scan a tree object from stations the user placed: real2sim.scanner.scan_view per station, then one cloud per branch.

The tree is scanned as it stands in the scene (its world mesh, no neighbours and no wind
sway: the dataset export adds those); every station sweeps the window that covers the tree.
The returns are split by primary branch (each with its sub-branches) into labelled point
cloud objects, plus one for the trunk.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import bpy
import numpy as np

from headless.point_cloud_objects import point_cloud_object
from headless.ray_engines import make_caster
from headless.tree_objects import KIND, face_branch_ids, mesh_world_triangles, tree_structure
from real2sim.dataset import sample_id
from real2sim.display_colors import branch_colors
from real2sim.orchard_scene import TARGET_TREE, OrchardRowConfig
from real2sim.scanner import LabelledScan, ScannerProfile, Station, scan_view, window_around

BRANCH_SCAN = "branch_scan"


def ring_positions(trunk_base_m: np.ndarray, count: int, distance_m: float, height_m: float,
                   first_azimuth_deg: float = 90.0) -> np.ndarray:
    """count positions (count, 3) metres evenly around a trunk base, distance_m away, height_m above it."""
    if count < 1:
        raise ValueError(f"station count must be at least 1, got {count}")
    azimuth = np.radians(first_azimuth_deg) + 2.0 * math.pi * np.arange(count) / count
    offsets = np.column_stack([distance_m * np.cos(azimuth), distance_m * np.sin(azimuth), np.full(count, height_m)])
    return np.asarray(trunk_base_m, dtype=np.float64) + offsets


def default_ring() -> tuple[int, float, float]:
    """Station count, distance and height (metres) of the orchard row: one station in each alley at mid height."""
    row = OrchardRowConfig()
    return 2, row.row_spacing_m / 2, float(np.mean(row.station_height_m))


@dataclass
class ScanTarget:
    """A tree object ready to scan: world mesh, labels per face, the caster, its bounds and structure."""

    vertices_m: np.ndarray
    triangles: np.ndarray
    face_branch: np.ndarray
    caster: object
    structure: dict

    @property
    def bounds_m(self) -> tuple[np.ndarray, np.ndarray]:
        return self.vertices_m.min(axis=0), self.vertices_m.max(axis=0)


def scan_target(tree_object: bpy.types.Object, engine: str = "auto") -> ScanTarget:
    """The tree object's world mesh with its face labels and a ray caster (embree, else BVHTree)."""
    vertices, triangles = mesh_world_triangles(tree_object)
    return ScanTarget(vertices, triangles, face_branch_ids(tree_object), make_caster(vertices, triangles, engine),
                      tree_structure(tree_object))


def station_at(station_id: int, position_m: np.ndarray, target: ScanTarget, margin_deg: float) -> Station:
    """A station at position_m (3,) whose window covers the target's bounding box."""
    azimuth, elevation = window_around(np.asarray(position_m, dtype=np.float64), *target.bounds_m, margin_deg)
    return Station(station_id, tuple(float(x) for x in position_m), azimuth, elevation)


def scan_one_station(target: ScanTarget, station: Station, profile: ScannerProfile,
                     rng: np.random.Generator) -> LabelledScan:
    """Every return of one station against the target, with its registration error and artefacts."""
    face_tree = np.full(len(target.triangles), TARGET_TREE, dtype=np.int32)
    return scan_view([station], profile, target.vertices_m, target.triangles, face_tree, target.face_branch, [],
                     lambda vertices, triangles: target.caster, rng)


def concatenate_scans(scans: list[LabelledScan]) -> LabelledScan:
    """One scan of all stations' returns."""
    return LabelledScan(*(np.concatenate(column) for column in zip(*scans)))


def split_by_primary(scan: LabelledScan, primary_of: dict[int, int]) -> dict[int, np.ndarray]:
    """Point indices of each primary branch (and the trunk), keyed by its axis id; off-tree returns are left out."""
    lookup = np.array([primary_of.get(int(b), -1) for b in range(int(scan.branch_id.max(initial=-1)) + 1)],
                      dtype=np.int64)
    owner = np.where(scan.branch_id >= 0, lookup[np.clip(scan.branch_id, 0, None)], -1) if len(lookup) else \
        np.full(len(scan.branch_id), -1)
    return {int(p): np.flatnonzero(owner == p) for p in np.unique(owner) if p >= 0}


def scan_objects(tree_object: bpy.types.Object, target: ScanTarget, scan: LabelledScan,
                 collection: bpy.types.Collection, point_radius_m: float) -> list[bpy.types.Object]:
    """Labelled point cloud objects of a scan: <tree>_trunk_scan and <tree>_b<NNN> per primary branch."""
    structure = target.structure
    tree_id, trunk_id = structure["tree_id"], structure["trunk_id"]
    objects = []
    for primary, rows in sorted(split_by_primary(scan, structure["primary_of"]).items()):
        name = f"{tree_id}_trunk_scan" if primary == trunk_id else sample_id(tree_id, primary)
        attributes = {"branch_id": scan.branch_id[rows], "station_id": scan.station_id[rows].astype(np.int32),
                      "ghost": scan.ghost[rows]}
        obj = point_cloud_object(name, scan.points_m[rows], collection, attributes,
                                 branch_colors(scan.branch_id[rows], trunk_id), point_radius_m)
        tag_scan_cloud(obj, tree_object, tree_id, primary, structure["junctions_m"].get(primary))
        objects.append(obj)
    return objects


def tag_scan_cloud(obj: bpy.types.Object, tree_object: bpy.types.Object, tree_id: str, primary: int,
                   junction_m: np.ndarray | None) -> None:
    """Label a scan cloud for the later steps: a branch's (with its junction, world metres) or, without one, the
    trunk's; its tree object and ids."""
    obj[KIND] = "trunk_scan" if junction_m is None else BRANCH_SCAN
    obj["real2sim_tree_id"] = tree_id
    obj["real2sim_tree_object"] = tree_object.name
    obj["real2sim_branch_id"] = int(primary)
    if junction_m is not None:
        obj["real2sim_junction_m"] = [float(x) for x in junction_m]
