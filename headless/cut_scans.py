"""A whole-tree scan cut into branch clouds by the QSM a tree object was built from (real2sim.branch_scans).

The tree object keeps its skeletal spheres in their own frame (the QSM's, where it was fitted to
the scan) and the matrix to the world; the scan's world points are cut in that frame, and the
clouds come back to the world labelled as Scan labels its own (headless.scan_stations), so
Complete Branches and Compute Traits read them alike.
"""

from __future__ import annotations

import bpy
import numpy as np

from headless.point_cloud_objects import point_cloud_object, points_world, transformed
from headless.scan_stations import tag_scan_cloud
from real2sim.branch_scans import BranchScan
from real2sim.dataset import sample_id
from real2sim.display_colors import branch_colors
from real2sim.skeleton import SkeletalSpheres


def scan_in_spheres_frame(scans: list[bpy.types.Object], spheres_to_world: np.ndarray) -> np.ndarray:
    """The points (N, 3) of scan objects, together, in a tree object's spheres frame (metres)."""
    return transformed(np.linalg.inv(spheres_to_world), np.concatenate([points_world(obj) for obj in scans]))


def cut_scan_objects(tree_object: bpy.types.Object, spheres: SkeletalSpheres, spheres_to_world: np.ndarray,
                     points_m: np.ndarray, labels: np.ndarray, branches: list[BranchScan], min_points: int,
                     collection: bpy.types.Collection, point_radius_m: float
                     ) -> tuple[list[bpy.types.Object], list[str]]:
    """The trunk's cloud and each branch's of at least min_points (world frame, labelled), and a line per skipped
    branch; points_m and labels are the scan in the spheres frame and its axis labels."""
    to_world = lambda p: transformed(spheres_to_world, p)  # noqa: E731
    trunk_id = spheres.trunk.axis_id
    on_trunk = labels == trunk_id
    pieces = [(f"{spheres.tree_id}_trunk_scan", trunk_id, points_m[on_trunk], labels[on_trunk], None)]
    skipped = []
    for branch in branches:
        if len(branch.points_local_m) < min_points:
            skipped.append(f"branch {branch.branch_id} ({len(branch.points_local_m)} points, under {min_points})")
            continue
        pieces.append((sample_id(spheres.tree_id, branch.branch_id), branch.branch_id,
                       branch.points_local_m + branch.junction_m, branch.axis_ids, to_world(branch.junction_m)))
    made = []
    for name, primary, points, axis_ids, junction in pieces:
        if len(points) == 0:
            continue
        obj = point_cloud_object(name, to_world(points), collection, {"branch_id": axis_ids},
                                 branch_colors(axis_ids, trunk_id), point_radius_m)
        tag_scan_cloud(obj, tree_object, spheres.tree_id, primary, junction)
        made.append(obj)
    return made, skipped
